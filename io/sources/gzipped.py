"""A gzip file as a :class:`~haarvol.volume.paged.PositionalFile` of its inflated bytes, in
bounded memory and never past the size its reader declares.

gzip has no random access. :class:`GzipFile` inflates the whole stream once when opened,
in pieces of at most :data:`OUTPUT_STEP` bytes, keeping nothing of the output but a seek
index: every ``interval`` inflated bytes, a copy of the inflater's state (its 32 KiB
window and bit buffer, about 45 KiB) and the compressed offset to go on from. A read then
inflates from the nearest index point at or before it, or goes on from where the last read
stopped (so reading in order inflates the stream once more, not once per read). The
interval is chosen so that the index stays within ``index_budget`` bytes: a read costs at
most ``interval`` bytes of inflation beyond what it returns. A stream whose declared size
fits ``keep_budget`` is instead kept whole by that pass, and reads copy from it.

The pass that builds the index also checks the stream: it is refused, with a
:class:`FormatError` naming the file, as soon as it inflates past ``declared`` bytes (a
gzip bomb: the error says the declared size and the compressed offset where the excess
began), when it is corrupt (zlib's error, a bad CRC or length in a member's trailer) and
when it ends before its end-of-stream marker. Before any of that, a ``declared`` size that
the compressed bytes cannot inflate to (deflate's limit is :data:`MAX_RATIO` to 1) is
refused without inflating anything. Concatenated members are one stream (as
:mod:`gzip` reads them), and zero bytes after a member are padding, as :mod:`gzip` skips them.
"""

from __future__ import annotations

import bisect
import os
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from haarvol.errors import FormatError, InvalidInputError

__all__ = ["GzipFile", "read_gzip_prefix", "MAX_RATIO", "OUTPUT_STEP", "POINT_BYTES"]

MAX_RATIO = 1032            # deflate's largest inflation: 258 bytes per 2 bits, rounded up
OUTPUT_STEP = 1 << 20       # the most one inflate call returns
INPUT_STEP = 256 << 10      # compressed bytes read at once
POINT_BYTES = 64 << 10      # what one index point is counted as (an inflater copy is ~45 KiB)
_MIN_INTERVAL = 1 << 20
_GZIP_WINDOW = 31           # zlib's wbits for a gzip member (header, deflate, CRC-32 and length trailer)
_MAGIC = b"\x1f\x8b"


@dataclass
class _State:
    """Where an inflation stands: ``out`` bytes inflated so far, the compressed offset
    ``pos`` of the next byte to feed, ``pending`` compressed bytes already read from the
    file but not yet fed, and the inflater (None at the start of a member)."""

    out: int
    pos: int
    inflater: Any = None
    pending: bytes = b""

    def copy(self) -> _State:
        """A copy that rereads its pending bytes from the file (an index point holds only the
        inflater)."""
        return _State(self.out, self.pos - len(self.pending), None if self.inflater is None else self.inflater.copy())


class GzipFile:
    """The inflated bytes of the gzip file ``path``, which must be at most ``declared``
    bytes; the seek index is kept within ``index_budget`` bytes (see the module docs)."""

    writable = False

    def __init__(self, path: str | Path, declared: int, index_budget: int, keep_budget: int = 0) -> None:
        self.name = str(path)
        # a stream that inflates to at most ``keep_budget`` bytes is kept whole by the pass
        # that checks it, so that no read inflates it again (a .nii.gz is read at least twice
        # by an encode: its value range, then its bricks); grown as it inflates, so a header
        # that declares more than its stream holds never allocates the declared size
        self._kept: bytearray | None = bytearray() if 0 < declared <= keep_budget else None
        if declared < 0 or index_budget < POINT_BYTES:
            raise InvalidInputError(f"{self.name}: declared size {declared} must be >= 0 and the index budget "
                                    f"{index_budget} at least {POINT_BYTES} bytes")
        self.declared = declared
        try:
            self._fd = os.open(self.name, os.O_RDONLY | getattr(os, "O_BINARY", 0))
        except OSError as exc:
            raise FormatError(f"{self.name}: cannot open ({exc.strerror})") from exc
        try:
            self.compressed_size = os.fstat(self._fd).st_size
            limit = self.compressed_size * MAX_RATIO
            if declared > limit:
                raise FormatError(
                    f"{self.name}: the header declares {declared} bytes, but {self.compressed_size} gzip bytes "
                    f"inflate to at most {limit} (deflate's limit is {MAX_RATIO}:1): a truncated file or a "
                    "header whose sizes are wrong")
            self.interval = max(_MIN_INTERVAL, -(-declared // max(1, index_budget // POINT_BYTES)))
            self._lock = threading.Lock()
            self._points: list[_State] = []
            self._starts: list[int] = []  # each point's ``out``, for bisect
            self._size = self._index()
            self._cursor: _State | None = None
        except BaseException:
            self.close()
            raise

    @property
    def index_points(self) -> int:
        return len(self._points)

    def size(self) -> int:
        return self._size

    def read_at(self, offset: int, length: int) -> bytes:
        buffer = bytearray(max(0, min(length, self._size - offset)))
        count = self.read_into(offset, memoryview(buffer))
        return bytes(buffer[:count])

    def read_into(self, offset: int, buffer: memoryview) -> int:
        """Inflate ``len(buffer)`` bytes from ``offset`` into ``buffer`` (fewer at the end of
        the stream); the count written."""
        wanted = max(0, min(len(buffer), self._size - offset))
        if offset < 0 or wanted == 0:
            return 0
        if self._kept is not None:
            buffer[:wanted] = memoryview(self._kept)[offset : offset + wanted]
            return wanted
        with self._lock:
            cursor, self._cursor = self._cursor, None  # put back only after a read that succeeds
            at = bisect.bisect_right(self._starts, offset) - 1
            if cursor is None or not self._starts[at] <= cursor.out <= offset:
                cursor = self._points[at].copy()
            done = 0
            while done < wanted:
                start = cursor.out
                # stop where the read ends, so that the next read in order goes on from here
                piece = self._step(cursor, min(OUTPUT_STEP, offset + wanted - start))
                if piece is None:
                    raise FormatError(f"{self.name}: the gzip stream changed since it was opened: it ends at "
                                      f"{cursor.out} bytes, not {self._size}")
                skip = max(0, offset + done - start)
                usable = piece[skip : skip + wanted - done]
                buffer[done : done + len(usable)] = usable
                done += len(usable)
            self._cursor = cursor
        return done

    def write_at(self, offset: int, data: bytes | bytearray | memoryview) -> None:
        raise InvalidInputError(f"{self.name}: a gzip file is read-only")

    def close(self) -> None:
        if getattr(self, "_fd", -1) >= 0:
            os.close(self._fd)
            self._fd = -1
        self._points, self._starts = [], []
        self._cursor = None
        self._kept = None

    def _index(self) -> int:
        """One pass over the stream: the index points and the inflated size (see the module docs)."""
        state = _State(0, 0)
        while True:
            if not self._points or (self._kept is None and state.out >= self._starts[-1] + self.interval):
                self._points.append(state.copy())
                self._starts.append(state.out)
            before = state.pos - len(state.pending)
            # never more than one byte past the declared size
            piece = self._step(state, min(OUTPUT_STEP, self.declared + 1 - state.out))
            if piece is None:
                return state.out
            if self._kept is not None and state.out <= self.declared:
                self._kept += piece
            if state.out > self.declared:
                raise FormatError(
                    f"{self.name}: the gzip stream inflates past the {self.declared} bytes its header declares: "
                    f"inflated byte {self.declared} comes from the compressed bytes at offset {before} or later "
                    "(a gzip bomb, or a header that declares too little)")

    def _step(self, state: _State, most: int) -> bytes | None:
        """Inflate up to ``most`` more bytes from ``state`` (moving it on); None at the end of
        the stream. Raises FormatError for a corrupt or truncated stream."""
        while True:
            if state.inflater is None:  # between members: zero padding, then a member or the end
                while not self._more(state).lstrip(b"\x00"):
                    if not state.pending:
                        return None
                    state.pending = b""
                state.pending = state.pending.lstrip(b"\x00")
                if len(state.pending) < len(_MAGIC):
                    state.pending += self._read(state)
                if not state.pending.startswith(_MAGIC):
                    raise FormatError(f"{self.name}: offset {state.pos - len(state.pending)}: bytes after a gzip "
                                      "member that are neither a gzip member nor zero padding")
                state.inflater = zlib.decompressobj(_GZIP_WINDOW)
            data = self._more(state)
            if not data:
                raise FormatError(f"{self.name}: the gzip stream ends at offset {state.pos} before its "
                                  "end-of-stream marker (is the file truncated?)")
            try:
                piece: bytes = state.inflater.decompress(data, most)
            except zlib.error as exc:
                raise FormatError(f"{self.name}: corrupt gzip stream near compressed offset "
                                  f"{state.pos - len(data)}: {exc}") from exc
            if state.inflater.eof:
                state.pending = state.inflater.unused_data
                state.inflater = None
            else:
                state.pending = state.inflater.unconsumed_tail
            state.out += len(piece)
            if piece:
                return piece

    def _more(self, state: _State) -> bytes:
        """The pending compressed bytes of ``state``, read from the file if there are none."""
        if not state.pending:
            state.pending = self._read(state)
        return state.pending

    def _read(self, state: _State) -> bytes:
        data = os.pread(self._fd, INPUT_STEP, state.pos)
        state.pos += len(data)
        return data


def read_gzip_prefix(path: Path, length: int) -> bytes:
    """The first ``length`` inflated bytes of the gzip file ``path`` (fewer if the stream is
    shorter), inflating no more than that; a corrupt start raises FormatError."""
    inflater = zlib.decompressobj(_GZIP_WINDOW)
    out = b""
    try:
        with path.open("rb") as handle:
            while len(out) < length and not inflater.eof:
                data = inflater.unconsumed_tail or handle.read(INPUT_STEP)
                if not data:
                    break
                out += inflater.decompress(data, length - len(out))
    except zlib.error as exc:
        raise FormatError(f"{path}: corrupt gzip stream: {exc}") from exc
    return out

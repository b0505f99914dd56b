"""Deflated DICOM (transfer syntax 1.2.840.10008.1.2.1.99: the dataset after the file
meta, deflated whole), inflated in bounded pieces.

pydicom inflates such a file in one ``zlib.decompress`` when it reads even the header, so
a small file can take any amount of memory; haarvol inflates it itself, 64 KiB of input at
a time: first until the header before the pixel data is whole (at most an eighth of the
memory budget, as parsing it holds it about four times), then only as far as that header
declares (Rows x Columns x SamplesPerPixel x BitsAllocated x NumberOfFrames, plus
:data:`TRAILER_BYTES` for elements after the pixel data) and never past the budget: a
stream that inflates further is refused. The whole dataset is inflated to decode any
frame of it (the deflate stream has no random access), so a deflated file larger than the
budget is refused.
"""

from __future__ import annotations

import io
import zlib
from pathlib import Path
from typing import Any, BinaryIO

from haarvol.errors import FormatError

__all__ = ["DEFLATED", "TRAILER_BYTES", "is_deflated", "read_deflated"]

DEFLATED = "1.2.840.10008.1.2.1.99"
TRAILER_BYTES = 64 << 10  # inflated bytes allowed after the pixel data (padding, signatures)
_PIXEL_DATA = (0x7FE00008, 0x7FE00009, 0x7FE00010)  # Float, Double Float and Pixel Data
_PIECE = 1 << 16  # compressed bytes read at a time
_STEP = 1 << 20  # the most inflated bytes asked of zlib at a time


def is_deflated(header: Any) -> bool:
    """Whether a dataset's (or its file meta's) transfer syntax is the deflated one."""
    meta = getattr(header, "file_meta", header)
    return str(meta.get("TransferSyntaxUID", "")) == DEFLATED


def read_deflated(path: Path, label: str, budget: int, pydicom: Any, *, pixels: bool) -> Any:
    """The dataset of the deflated DICOM file ``path`` (its ``file_meta`` set), inflated
    within ``budget`` bytes: the header only (``pixels=False``), or all of it."""
    with open(path, "rb") as handle:
        try:
            pydicom.filereader.read_preamble(handle, False)
            meta = pydicom.filereader._read_file_meta_info(handle)  # noqa: SLF001 - no public reader gives the offset
        except Exception as exc:  # pydicom reports a corrupt file meta with many exception types
            raise FormatError(f"{label}: unreadable DICOM file meta: {exc}") from exc
        # parsing a prefix holds it about four times (the inflated bytes, growing; their copy to
        # parse; the values parsed): an eighth keeps the whole within half the budget
        stream = _Inflater(handle, label, budget // 8)
        stream.limit_reason = (f"an eighth of the memory budget ({budget // 8} bytes) before its pixel data "
                               f"ends its header")
        header, offset = _header(stream, label, pydicom)
        if pixels:
            declared = _declared_pixel_bytes(header, label)
            stream.limit = min(budget, offset + 12 + declared + TRAILER_BYTES)
            stream.limit_reason = (f"the {offset + 12 + declared} bytes its header declares (pixel data of "
                                   f"{declared} bytes at offset {offset}) and {TRAILER_BYTES} more")
            stream.fill(None)
            try:
                header = pydicom.filereader.read_dataset(io.BytesIO(bytes(stream.out)), False, True)
            except Exception as exc:
                raise FormatError(f"{label}: unreadable deflated DICOM dataset: {exc}") from exc
    header.file_meta = meta
    return header


class _Inflater:
    """A raw deflate stream inflated on demand into ``out``, refused past ``limit`` bytes."""

    def __init__(self, handle: BinaryIO, label: str, budget: int) -> None:
        self.handle, self.label = handle, label
        self.limit, self.limit_reason = budget, f"the memory budget of {budget} bytes"
        self.out = bytearray()
        self.eof = False
        self._inflate = zlib.decompressobj(-zlib.MAX_WBITS)
        self._pending = b""

    def fill(self, size: int | None) -> None:
        """Inflate until ``out`` holds ``size`` bytes (None: the whole stream) or the stream
        ends, at most :data:`_STEP` bytes per call into zlib (a piece of input of zeros
        inflates a thousandfold)."""
        while not self.eof and (size is None or len(self.out) < size):
            if len(self.out) > self.limit:  # before zlib is asked for room + 1 <= 0 bytes (0: unlimited)
                raise self._refused()
            if not self._pending:
                self._pending = self.handle.read(_PIECE)
            try:
                if not self._pending:  # the file ends: what zlib still holds (at most its window)
                    self.out += self._inflate.flush()
                    if not self._inflate.eof:
                        raise FormatError(f"{self.label}: the deflated dataset ends early (truncated after "
                                          f"{len(self.out)} inflated bytes)")
                else:
                    room = self.limit + 1 - len(self.out)
                    wanted = room if size is None else min(room, size - len(self.out))
                    self.out += self._inflate.decompress(self._pending, min(wanted, _STEP))
                    self._pending = self._inflate.unconsumed_tail
            except zlib.error as exc:
                raise FormatError(f"{self.label}: the deflated dataset is corrupt after {len(self.out)} inflated "
                                  f"bytes: {exc}") from None
            self.eof = self._inflate.eof
        if len(self.out) > self.limit:
            raise self._refused()

    def _refused(self) -> FormatError:
        return FormatError(f"{self.label}: the deflated dataset inflates past {self.limit_reason} (a deflate "
                           "bomb, or a header that declares too little)")


def _header(stream: _Inflater, label: str, pydicom: Any) -> tuple[Any, int]:
    """The dataset up to its pixel data and the offset of the pixel data element: parsed
    from a prefix of the inflated stream that grows (doubling) until it holds the header."""
    found: list[int] = []

    def at_pixels(tag: Any, vr: Any, length: int) -> bool:
        if int(tag) in _PIXEL_DATA:
            found.append(int(tag))
            return True
        return False

    size = _PIECE
    while True:
        stream.fill(size)
        found.clear()
        prefix = io.BytesIO(bytes(stream.out))
        try:
            header = pydicom.filereader.read_dataset(prefix, False, True, stop_when=at_pixels)
            header.walk(lambda dataset, element: None)  # pydicom converts values on access: here, caught
        except Exception as exc:
            if stream.eof:
                reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]  # no traceback pydicom added
                raise FormatError(f"{label}: unreadable deflated DICOM header: {reason}") from exc
            header = None  # cut inside an element: inflate more
        if header is not None and (found or stream.eof):
            # read_dataset stops with the file at the pixel data element's tag
            return header, (prefix.tell() if found else len(stream.out))
        size *= 2


def _declared_pixel_bytes(header: Any, label: str) -> int:
    """Rows x Columns x SamplesPerPixel x BitsAllocated / 8 x NumberOfFrames, each checked."""
    values = {}
    for keyword, default in (("Rows", None), ("Columns", None), ("SamplesPerPixel", 1), ("BitsAllocated", None),
                             ("NumberOfFrames", 1)):
        value = header.get(keyword, default)
        try:
            number = int(value)
        except (TypeError, ValueError):
            raise FormatError(f"{label}: {keyword} {value!r}: expected a number >= 1") from None
        if number < 1:
            raise FormatError(f"{label}: {keyword} {number}: expected a number >= 1")
        values[keyword] = number
    return -(-values["Rows"] * values["Columns"] * values["SamplesPerPixel"] * values["BitsAllocated"] // 8) \
        * values["NumberOfFrames"]

"""``haarvol verify``: check a store end to end and say what is damaged.

The root's checksum is checked when it is parsed; every array's ``zarr.json`` is checked
against the group metadata and, in a sealed store, against the root's hash of it; every
chunk is fetched, checked against its array's manifest, checksummed and decoded (through
the reader's own decoding, one chunk at a time, so memory stays at one chunk whatever the
store's size), and ``level_info`` is
checked against the plan and against the bytes actually stored per level.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

from haarvol.errors import FormatError, HaarvolError
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import ChunkReader, read_group_meta
from haarvol.store.exceptions import EXCEPTIONS_PATH, read_exceptions
from haarvol.store.manifest import chunk_key, grid_of
from haarvol.store.meta import StoreMeta, array_path
from haarvol.transform.plan import subband_keys

NOT_CHECKABLE = "not checkable for identity (written before manifests: swapped or replaced chunks go unseen)"

__all__ = ["Problem", "VerifyReport", "verify"]


@dataclass(frozen=True)
class Problem:
    """One defect: the key (``zarr.json``, ``levels/2/dad/c/0/0/0``, ...) and what is wrong."""

    key: str
    what: str


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify` found. ``status``: ``ok``, ``damaged`` (any problem) or
    ``incomplete`` (no problem, but the store says its encode did not finish).
    ``identity``: ``checked`` (a sealed store: every chunk against its manifest),
    :data:`NOT_CHECKABLE` (a complete store without manifests) or ``unsealed`` (incomplete)."""

    url: str
    complete: bool
    problems: tuple[Problem, ...]
    arrays_checked: int = 0
    chunks_expected: int = 0
    chunks_checked: int = 0   # present, checksum and decoded size verified
    chunks_missing: int = 0   # damage in a complete store, expected in an incomplete one
    bytes_checked: int = 0
    identity: str = "unsealed"

    @property
    def ok(self) -> bool:
        return self.complete and not self.problems

    @property
    def status(self) -> str:
        return "damaged" if self.problems else ("ok" if self.complete else "incomplete")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["problems"] = [asdict(p) for p in self.problems]
        out.update(ok=self.ok, status=self.status)
        return out


def verify(url: str, *, retries: int = 3, timeout: float = 10.0) -> VerifyReport:
    """Check the store at ``url`` (a folder or a URL); never raises for a damaged store."""
    try:
        store = open_byte_store(url, retries=retries, timeout=timeout)
    except HaarvolError as exc:
        return VerifyReport(str(url), False, (Problem("", str(exc)),))
    try:
        meta = read_group_meta(store)
    except HaarvolError as exc:
        return VerifyReport(store.url, False, (Problem("zarr.json", str(exc)),))
    reader = ChunkReader(store, meta, cache_bytes=0)
    problems: list[Problem] = []
    counts = {"arrays_checked": 0, "chunks_expected": 0, "chunks_checked": 0, "chunks_missing": 0,
              "bytes_checked": 0}
    # stored chunk bytes per level_info level; None where damage (already reported) hides the count
    level_bytes: dict[int, int | None] = {}
    arrays = [(meta.levels, None)] + [(k, key) for k in range(meta.levels, 0, -1) for key in subband_keys(3)]
    for level, key in arrays:
        info_level = level if key is None else level - 1  # level_info counts level k+1's subbands at k
        stored = _check_array(reader, meta, level, key, problems, counts)
        before = level_bytes.get(info_level, 0)
        level_bytes[info_level] = None if stored is None or before is None else before + stored
    if meta.complete:
        _check_level_info(meta, level_bytes, problems)
        _check_exceptions(reader, meta, problems, counts)
    identity = "checked" if meta.generation is not None else NOT_CHECKABLE if meta.complete else "unsealed"
    return VerifyReport(store.url, meta.complete, tuple(problems), **counts, identity=identity)


def _check_array(reader: ChunkReader, meta: StoreMeta, level: int, key: str | None, problems: list[Problem],
                 counts: dict[str, int]) -> int | None:
    """Check one array's metadata and chunks; the bytes its chunks hold, None if damaged."""
    path = array_path(level, key)
    try:
        info = reader.array_meta(path)  # parsed, checked, compared with the group's chunks, shape, dtype
        _check_codecs(reader, meta, key, path, info.codecs)
        reader.manifest(path)  # in a sealed store: the zarr.json is the one the root records
    except HaarvolError as exc:
        problems.append(Problem(f"{path}/zarr.json", str(exc)))
        return None
    counts["arrays_checked"] += 1
    stored: int | None = 0
    grid = [range(n) for n in grid_of(info)]
    for index in itertools.product(*grid):
        key_name = chunk_key(path, index)
        counts["chunks_expected"] += 1
        try:
            found = reader.read_chunk(path, index)
        except HaarvolError as exc:
            problems.append(Problem(key_name, str(exc)))
            stored = None
            continue
        if found is None:
            counts["chunks_missing"] += 1
            if meta.complete:
                where = f"{reader.store.url}/{key_name}"
                problems.append(Problem(key_name, f"{where}: chunk missing from a complete store"))
                stored = None
            continue
        counts["chunks_checked"] += 1
        counts["bytes_checked"] += len(found[0])
        stored = None if stored is None else stored + len(found[0])
    return stored


def _check_codecs(reader: ChunkReader, meta: StoreMeta, key: str | None, path: str,
                  codecs: Sequence[dict[str, Any]]) -> None:
    """The array's codecs (as its zarr.json lists them) are those the group's codec writes
    (shape, data type and zigzag flag are checked by the reader itself). The ``bytes``
    serializer is left to the reader ("auto"; zarr writes it without ``endian`` for
    one-byte types)."""
    serializer = meta.codec.zarr_serializer()
    expected = [c.to_dict() for c in meta.codec.zarr_compressors(meta.stored_dtype(key).itemsize)]
    found = list(codecs[1:])
    if serializer != "auto":
        expected, found = [serializer.to_dict()] + expected, list(codecs)
    if found != expected:
        raise FormatError(f"{reader.store.url}/{path}/zarr.json: field codecs: the group's codec writes "
                          f"{expected!r}, found {found!r}")


def _check_exceptions(reader: ChunkReader, meta: StoreMeta, problems: list[Problem], counts: dict[str, int]) -> None:
    """A lossy store's exactly stored voxels: present, checksummed, decodable, in order
    (the reader's own checks, :func:`haarvol.store.exceptions.read_exceptions`)."""
    count = 0 if meta.quantizer is None else meta.quantizer.exceptions
    if not count:
        return
    before = reader.stats.chunks_read
    try:
        read_exceptions(reader, count)
    except HaarvolError as exc:
        problems.append(Problem(EXCEPTIONS_PATH, str(exc)))
        return
    counts["chunks_checked"] += reader.stats.chunks_read - before


def _check_level_info(meta: StoreMeta, level_bytes: dict[int, int | None], problems: list[Problem]) -> None:
    # the order L..0 is checked when the metadata is parsed; shapes and bytes here
    for info in meta.level_info:
        field = f"field level_info: level {info.level}"
        if tuple(info.shape) != tuple(meta.plan.approx_shape(info.level)):
            problems.append(Problem("zarr.json", f"{field}: shape {list(info.shape)}, the plan gives "
                                                 f"{list(meta.plan.approx_shape(info.level))}"))
        if level_bytes.get(info.level) is not None and info.stored_bytes != level_bytes[info.level]:
            problems.append(Problem("zarr.json", f"{field}: stored_bytes {info.stored_bytes}, the store holds "
                                                 f"{level_bytes[info.level]} bytes of chunks"))

"""Neuroglancer precomputed volumes: an ``info`` JSON and unsharded raw chunks, local or over HTTP.

The source is the finest scale (the smallest voxel; the first of equals). Its chunks are the
files ``x0-x1_y0-y1_z0-z1`` under the scale's ``key``, in voxels counted from the scale's
``voxel_offset`` on a grid of its first ``chunk_sizes`` entry, clipped at the volume's end;
each holds ``(x1 - x0) (y1 - y0) (z1 - z0)`` voxels of every channel, x fastest, then y,
z and the channel (Fortran order ``x, y, z, c``), little-endian. A chunk is read as it is
stored or gzip-compressed (as CloudVolume writes files, also under the name plus ``.gz``);
a box reads only the chunks it covers, through an LRU cache of decoded chunks within the
memory budget. A missing chunk is an error, not zeros: an incomplete copy must not read as
an empty region. Other encodings (jpeg, compressed_segmentation...) and sharded scales are
refused, naming the field.

The world frame: ``resolution`` is in nanometres, converted to mm; neuroglancer puts voxel
``i`` between ``voxel_offset + i`` and ``voxel_offset + i + 1`` (a voxel's corner), so the
centre of voxel 0, haarvol's origin, is ``(voxel_offset + 1/2) * resolution``. Precomputed
names no anatomy: the frame is ``unknown`` (docs/FORMATS.md, "Neuroglancer precomputed").

A local volume is the folder holding ``info`` (or that file); a remote one is
``precomputed://`` and its URL, neuroglancer's spelling, since a bare URL names a haarvol store.
"""

from __future__ import annotations

import json
import math
import numbers
import threading
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.base import Format, checked_spacing
from haarvol.volume.geometry import Geometry
from haarvol.volume.paged import default_budget

if TYPE_CHECKING:  # imported on opening only: a volume file's info loads none of the store's stack
    from haarvol.store.bytes import ByteStore

__all__ = ["PrecomputedSource", "PrecomputedScale", "open_precomputed", "is_precomputed", "PREFIX", "DATA_TYPES",
           "FORMAT"]

# neuroglancer's name for a precomputed source; haarvol.store.bytes.is_store knows it is no store
PREFIX = "precomputed://"
DATA_TYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64", "float32", "float64")
NM_PER_MM = 1e6  # divided by, so that 40 nm is exactly the double nearest 4e-5 mm
_GZIP_MAGIC = b"\x1f\x8b"


def is_precomputed(path: Path) -> bool:
    """Whether ``path`` is ``precomputed://...``, or a folder (or its ``info`` file) whose
    ``info`` is a JSON object with ``scales``."""
    if str(path).startswith(PREFIX.rstrip("/")):  # a Path collapses the prefix's "//"
        return True
    info = path if path.name == "info" else path / "info"
    try:
        document = json.loads(info.read_bytes())
    except (OSError, ValueError):
        return False
    return isinstance(document, dict) and "scales" in document


@dataclass(frozen=True)
class PrecomputedScale:
    """One scale of an ``info``, in neuroglancer's ``(x, y, z)`` order."""

    key: str
    size: tuple[int, int, int]
    chunk: tuple[int, int, int]
    voxel_offset: tuple[int, int, int]
    resolution: tuple[float, float, float]   # nm

    def chunk_name(self, index: tuple[int, int, int]) -> str:
        """The file of the chunk at grid ``index``: ``x0-x1_y0-y1_z0-z1`` in absolute voxels."""
        lo = [i * c for i, c in zip(index, self.chunk)]
        hi = [min(a + c, n) for a, c, n in zip(lo, self.chunk, self.size)]
        return "_".join(f"{a + o}-{b + o}" for a, b, o in zip(lo, hi, self.voxel_offset))


class PrecomputedSource:
    """The finest scale of a precomputed volume, read chunk by chunk from a :class:`ByteStore`."""

    format = "precomputed"

    def __init__(self, location: str, files: ByteStore, scale: PrecomputedScale, dtype: np.dtype[Any], channels: int,
                 budget: int | None) -> None:
        self.name = location
        self.scale = scale
        self.dtype = dtype
        self.channels = channels
        x, y, z = scale.size
        self.shape: tuple[int, ...] = (z, y, x) + ((channels,) if channels > 1 else ())
        rx, ry, rz = (r / NM_PER_MM for r in scale.resolution)
        self.spacing = (rz, ry, rx)
        ox, oy, oz = ((o + 0.5) * r / NM_PER_MM for o, r in zip(scale.voxel_offset, scale.resolution))
        self.geometry = Geometry(((0.0, 0.0, rx, ox), (0.0, ry, 0.0, oy), (rz, 0.0, 0.0, oz), (0.0, 0.0, 0.0, 1.0)),
                                 "unknown", "Neuroglancer precomputed (resolution in nm from voxel_offset, "
                                 "voxel corners; no anatomical frame)")
        self._files: ByteStore | None = files
        self._budget = default_budget() if budget is None else budget
        self._cache: OrderedDict[tuple[int, int, int], NDArray[Any]] = OrderedDict()
        self._cached_bytes = 0
        self._lock = threading.Lock()

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        files = self._files
        if files is None:
            raise InvalidInputError(f"{self.name}: the precomputed source is closed")
        lo = (int(start[2]), int(start[1]), int(start[0]))     # x, y, z
        hi = (int(stop[2]), int(stop[1]), int(stop[0]))
        out = np.empty((hi[2] - lo[2], hi[1] - lo[1], hi[0] - lo[0], self.channels), self.dtype)
        grid = [range(a // c, -(-b // c)) for a, b, c in zip(lo, hi, self.scale.chunk)]
        for index in ((i, j, k) for k in grid[2] for j in grid[1] for i in grid[0]):
            chunk = self._chunk(files, index)                            # (c, z, y, x)
            first = [i * c for i, c in zip(index, self.scale.chunk)]
            a = [max(l, f) for l, f in zip(lo, first)]                   # the overlap, x y z, absolute
            b = [min(h, f + n) for h, f, n in zip(hi, first, chunk.shape[:0:-1])]
            part = chunk[:, a[2] - first[2]:b[2] - first[2], a[1] - first[1]:b[1] - first[1],
                         a[0] - first[0]:b[0] - first[0]]
            out[a[2] - lo[2]:b[2] - lo[2], a[1] - lo[1]:b[1] - lo[1], a[0] - lo[0]:b[0] - lo[0]] = \
                part.transpose(1, 2, 3, 0)
        return out if self.channels > 1 else out[..., 0]

    def _chunk(self, files: ByteStore, index: tuple[int, int, int]) -> NDArray[Any]:
        """The chunk at grid ``index`` as ``(channels, z, y, x)``, from the cache or the files."""
        with self._lock:
            found = self._cache.get(index)
            if found is not None:
                self._cache.move_to_end(index)
                return found
        chunk = self._fetch(files, index)
        with self._lock:
            if index not in self._cache:
                self._cache[index] = chunk
                self._cached_bytes += chunk.nbytes
            while self._cached_bytes > self._budget and len(self._cache) > 1:  # keep the newest, whatever its size
                self._cached_bytes -= self._cache.popitem(last=False)[1].nbytes
        return chunk

    def _fetch(self, files: ByteStore, index: tuple[int, int, int]) -> NDArray[Any]:
        name = self.scale.chunk_name(index)
        key = f"{self.scale.key}/{name}"
        extent = [min(c, n - i * c) for i, c, n in zip(index, self.scale.chunk, self.scale.size)]
        expected = math.prod(extent) * self.channels * self.dtype.itemsize
        for stored in (key, key + ".gz"):  # CloudVolume names the gzipped files of a folder so
            raw = files.get(stored)
            if raw is not None:
                break
        where = f"{self.name}/{stored}"
        if raw is None:
            raise FormatError(f"{self.name}/{key}: missing chunk (voxels {name} of scale {self.scale.key!r}); "
                              "expected a file of the chunk, raw or gzipped")
        if len(raw) != expected and raw.startswith(_GZIP_MAGIC):
            raw = _gunzip(where, raw, expected)
        if len(raw) != expected:
            raise FormatError(f"{where}: {len(raw)} bytes, expected {expected} ({'x'.join(map(str, extent))} voxels "
                              f"x {self.channels} channel(s) x {self.dtype.itemsize} bytes; is it truncated?)")
        cx, cy, cz = extent
        voxels = np.frombuffer(raw, self.dtype.newbyteorder("<")).reshape(self.channels, cz, cy, cx)
        return voxels.astype(self.dtype)  # native order, and writable

    def close(self) -> None:
        self._files = None
        with self._lock:
            self._cache.clear()
            self._cached_bytes = 0


def _gunzip(where: str, raw: bytes, expected: int) -> bytes:
    """A gzip stream inflated, never past ``expected`` bytes (a bomb is refused, not inflated)."""
    inflater = zlib.decompressobj(wbits=31)
    try:
        out = inflater.decompress(raw, expected + 1)
    except zlib.error as exc:
        raise FormatError(f"{where}: corrupt gzip data ({exc})") from None
    if len(out) > expected:
        raise FormatError(f"{where}: the gzipped chunk inflates past the {expected} bytes of its voxels")
    if not inflater.eof:
        raise FormatError(f"{where}: the gzip stream ends early after {len(out)} of {expected} bytes "
                          "(is it truncated?)")
    return out


def open_precomputed(source: str | Path, budget: int | None = None) -> PrecomputedSource:
    """Open the finest scale of a precomputed volume: its folder or ``info`` file, or
    ``precomputed://`` and a URL or a folder."""
    from haarvol.store.bytes import ByteStore  # the store's byte layer: local folders and HTTP alike

    location = str(source).removeprefix(PREFIX)
    if "://" not in location and Path(location).name == "info":
        location = str(Path(location).parent)
    files = ByteStore(location)
    raw = files.get("info")
    if raw is None:
        raise FormatError(f"{location}/info: no such file: a precomputed volume starts from its info JSON")
    try:
        info = json.loads(raw)
    except ValueError as exc:
        raise FormatError(f"{location}/info: not JSON ({exc})") from None
    if not isinstance(info, dict):
        raise FormatError(f"{location}/info: expected a JSON object, found {type(info).__name__}")
    where = f"{location}/info"
    if info.get("type") not in ("image", "segmentation"):
        raise FormatError(f"{where}: type: expected 'image' (or 'segmentation'), found {info.get('type')!r}")
    data_type = info.get("data_type")
    if data_type not in DATA_TYPES:
        raise FormatError(f"{where}: data_type: expected one of {', '.join(DATA_TYPES)}, found {data_type!r}")
    channels = info.get("num_channels")
    if isinstance(channels, bool) or not isinstance(channels, int) or channels < 1:
        raise FormatError(f"{where}: num_channels: expected an integer >= 1, found {channels!r}")
    scales = info.get("scales")
    if not isinstance(scales, list) or not scales:
        raise FormatError(f"{where}: scales: expected a non-empty list, found {scales!r}")
    read = [_scale(f"{where}: scales[{n}]", s) for n, s in enumerate(scales)]
    finest = min(read, key=lambda s: math.prod(s.resolution))
    return PrecomputedSource(location, files, finest, np.dtype(str(data_type)), channels, budget)


def _scale(where: str, scale: object) -> PrecomputedScale:
    if not isinstance(scale, dict):
        raise FormatError(f"{where}: expected an object, found {scale!r}")
    if scale.get("sharding") is not None:
        raise FormatError(f"{where}.sharding: sharded scales are not read (found {scale['sharding']!r}); "
                          "haarvol reads unsharded chunk files")
    encoding = scale.get("encoding")
    if encoding != "raw":
        raise FormatError(f"{where}.encoding: expected 'raw' (stored as is or gzipped), found {encoding!r}")
    key = scale.get("key")
    if not isinstance(key, str) or not key:
        raise FormatError(f"{where}.key: expected the scale's folder name, found {key!r}")
    chunk_sizes = scale.get("chunk_sizes")
    if not isinstance(chunk_sizes, list) or not chunk_sizes:
        raise FormatError(f"{where}.chunk_sizes: expected a non-empty list of [x, y, z], found {chunk_sizes!r}")
    dx, dy, dz = checked_spacing(scale.get("resolution"), f"{where}.resolution (nm, x y z)")
    return PrecomputedScale(key, _integers(f"{where}.size", scale.get("size"), 1),
                            _integers(f"{where}.chunk_sizes[0]", chunk_sizes[0], 1),
                            _integers(f"{where}.voxel_offset", scale.get("voxel_offset", [0, 0, 0]), None),
                            (dx, dy, dz))


def _integers(where: str, values: object, least: int | None) -> tuple[int, int, int]:
    items = values if isinstance(values, list) else []
    found = [int(v) for v in items if isinstance(v, numbers.Integral) and not isinstance(v, bool)]
    if len(found) != 3 or len(items) != 3 or (least is not None and min(found) < least):
        bound = f" >= {least}" if least is not None else ""
        raise FormatError(f"{where}: expected three integers{bound} (x, y, z), found {values!r}")
    x, y, z = found
    return x, y, z


FORMAT: Format = Format(
    name="precomputed", description=f"Neuroglancer precomputed (raw, unsharded): a folder with info, or {PREFIX} "
    "and its URL", suffixes=(), detect=is_precomputed, keeps=("spacing", "frame"), open=open_precomputed,
)

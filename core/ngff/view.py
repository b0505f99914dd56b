"""A store's levels as a read-only OME-Zarr 0.5 multiscale image on Zarr v3 (``docs/FORMAT.md``,
"The OME-Zarr view"), as keys and their bytes, computed on demand.

- ``zarr.json``: the group; ``attributes.ome`` holds ``multiscales`` (axes ``c`` when the store
  has channels, then ``z, y, x``; one dataset per level with the scale and translation the
  store's metadata derives from its world frame, :meth:`StoreMeta._level_transforms`) and an
  ``omero`` window: the ``auto`` window of ``--window auto``
  (:func:`haarvol.io.exports.window.auto_window`), from the recorded value statistics.
- ``k/zarr.json``: level ``k``'s array, shape the level's (channels first), a regular grid of
  :data:`CHUNK`-voxel cubes (one channel each), ``bytes`` then ``blosc`` (lz4, byte shuffle):
  codecs that zarr-python, ome-zarr-py, ngff-zarr and Neuroglancer's zarr3 driver all decode.
- ``k/c/[ch/]i/j/l``: a chunk, exactly what :meth:`HaarStore.read` gives for its box at level
  ``k`` (the Haar approximation, ``haarvol.inverse(..., level=k)``), which reads only the
  store's chunks that box needs; an edge chunk is padded with the fill value 0. Encoded chunks
  are kept in a least-recently-used cache bounded in bytes; concurrent requests of one chunk
  compute it once.
"""

from __future__ import annotations

import json
import math
import re
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from pathlib import PurePosixPath
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from haarvol._version import __version__
from haarvol.codecs.blosc import StoreCodec
from haarvol.errors import FormatError, InvalidInputError
from haarvol.store.meta import StoreMeta

__all__ = ["CHUNK", "CACHE_BYTES", "LevelSource", "NgffView", "ChunkCache"]

CHUNK = 64  # voxels per axis of a view chunk: 512 KiB of uint16, what viewers fetch comfortably
CACHE_BYTES = 64 << 20  # encoded view chunks kept
# lz4 encodes several times faster than zstd (each chunk is encoded on request); every client decodes it
_CODEC = StoreCodec(cname="lz4", clevel=5, shuffle="shuffle", zigzag=False)
_INDEX = re.compile(r"0|[1-9][0-9]{0,17}")  # a chunk key's index: canonical decimal, as zarr writes it
_COLOURS = ("FFFFFF", "FF0000", "00FF00", "0000FF", "FFFF00", "FF00FF", "00FFFF")
# where the source gave no frame at all the spacing's unit is unknown: the axes carry none
_UNITLESS_SOURCES = ("none", "(not given)")


class LevelSource(Protocol):
    """What the view reads: an opened store (:class:`haarvol.stream.refine.HaarStore`)."""

    meta: StoreMeta

    def level_shape(self, level: int) -> tuple[int, ...]: ...

    def read(self, level: int | None = 0, *, roi: Sequence[Sequence[int]] | None = None,
             channels: Sequence[int] | None = None) -> NDArray[Any]: ...


class ChunkCache:
    """Encoded chunks by key, least recently used dropped first beyond ``capacity`` bytes; a
    key being computed is computed once, its other requesters waiting for it."""

    def __init__(self, capacity: int) -> None:
        if capacity < 0:
            raise InvalidInputError(f"view cache: expected a non-negative number of bytes, found {capacity}")
        self.capacity = capacity
        self.size = 0
        self.hits = 0
        self.misses = 0
        self._entries: OrderedDict[str, bytes] = OrderedDict()
        self._lock = threading.Lock()
        self._computing: dict[str, threading.Lock] = {}

    def get(self, key: str, compute: Callable[[], bytes]) -> bytes:
        """The bytes of ``key``, computed by ``compute()`` when not kept."""
        with self._lock:
            found = self._hit(key)
            if found is not None:
                return found
            busy = self._computing.setdefault(key, threading.Lock())
        with busy:  # the first requester computes; the others find its result below
            with self._lock:
                found = self._hit(key)
                if found is not None:
                    return found
                self.misses += 1
            try:
                value = compute()
            except BaseException:
                with self._lock:
                    self._computing.pop(key, None)
                raise
            with self._lock:  # kept before the key is free again: a later requester finds it
                self._keep(key, value)
                self._computing.pop(key, None)
            return value

    def _hit(self, key: str) -> bytes | None:
        value = self._entries.get(key)
        if value is not None:
            self._entries.move_to_end(key)
            self.hits += 1
        return value

    def _keep(self, key: str, value: bytes) -> None:
        if len(value) > self.capacity or key in self._entries:
            return
        self._entries[key] = value
        self.size += len(value)
        while self.size > self.capacity:
            _, dropped = self._entries.popitem(last=False)
            self.size -= len(dropped)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self.size = 0


class NgffView:
    """The OME-Zarr view of ``source`` (see the module): :meth:`get` of a key gives its bytes."""

    def __init__(self, source: LevelSource, *, chunk: int = CHUNK, cache_bytes: int = CACHE_BYTES,
                 name: str | None = None) -> None:
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise InvalidInputError(f"view chunk: expected a positive number of voxels, found {chunk!r}")
        self.source = source
        self.meta = source.meta
        self.chunk = chunk
        self.cache = ChunkCache(cache_bytes)
        self.name = name if name is not None else (PurePosixPath(self.meta.source).name or "haarvol")
        self._documents: dict[str, bytes] = {}
        self._lock = threading.Lock()

    @property
    def channels(self) -> int:
        return self.meta.channels

    @property
    def dtype(self) -> np.dtype[Any]:
        """Every level's values: the store's dtype (lossless), float64 means (average mode)."""
        return (self.meta.dtype if self.meta.mode == "lossless" else np.dtype(np.float64)).newbyteorder("<")

    def shape(self, level: int) -> tuple[int, ...]:
        """Level ``level``'s array shape: ``(c,) z, y, x``."""
        z, y, x = self.source.level_shape(level)[:3]
        return ((self.channels,) if self.channels > 1 else ()) + (z, y, x)

    def chunk_shape(self, level: int) -> tuple[int, ...]:
        """Level ``level``'s chunk shape: one channel, the cube cut to the level's extent."""
        spatial = tuple(min(self.chunk, n) for n in self.source.level_shape(level)[:3])
        return ((1,) if self.channels > 1 else ()) + spatial

    def grid(self, level: int) -> tuple[int, ...]:
        """Chunks along each array axis of level ``level``."""
        return tuple(-(-n // c) for n, c in zip(self.shape(level), self.chunk_shape(level)))

    # --- metadata ---------------------------------------------------------------------------

    def axes(self) -> list[dict[str, str]]:
        """``c`` (a channel axis, first as OME-NGFF orders them) when there are channels, then z, y, x."""
        geometry = self.meta.geometry
        unit = {} if geometry.frame == "unknown" and geometry.source_frame in _UNITLESS_SOURCES else {
            "unit": "millimeter"}
        space = [{"name": name, "type": "space", **unit} for name in ("z", "y", "x")]
        return ([{"name": "c", "type": "channel"}] if self.channels > 1 else []) + space

    def transforms(self, level: int) -> list[dict[str, Any]]:
        """Level ``level``'s scale (and translation, for an axis-aligned frame) in the view's
        axis order: the store's own, its channel entry moved first."""
        found: list[dict[str, Any]] = self.meta._level_transforms(level)["coordinateTransformations"]
        out = []
        for transform in found:
            kind = transform["type"]
            values = list(transform[kind])
            if self.channels > 1:
                values = values[3:] + values[:3]
            out.append({"type": kind, kind: values})
        return out

    def omero(self) -> dict[str, Any] | None:
        """The display window of every channel: the ``auto`` window; None where the values have no finite one."""
        from haarvol.io.exports.window import auto_window

        stats = self.meta.values
        # a store written before value statistics were recorded: those of its coarsest level
        data = self.source.read(self.meta.levels) if stats is None else np.empty(0)
        try:
            low, high = auto_window(stats, self.meta.modality, data)
        except InvalidInputError:
            return None
        least = low if stats is None or stats.minimum is None else min(low, stats.minimum)
        most = high if stats is None or stats.maximum is None else max(high, stats.maximum)
        window = {"min": least, "max": most, "start": low, "end": high}
        if not all(math.isfinite(v) for v in window.values()):
            return None
        channels = [{"active": True, "color": _COLOURS[c % len(_COLOURS)], "label": f"channel {c}",
                     "window": dict(window), "coefficient": 1.0, "family": "linear", "inverted": False}
                    for c in range(self.channels)]
        return {"channels": channels, "rdefs": {"model": "greyscale" if self.channels == 1 else "color"}}

    def group_document(self) -> dict[str, Any]:
        """The group's ``zarr.json``."""
        datasets = [{"path": str(k), "coordinateTransformations": self.transforms(k)}
                    for k in range(self.meta.levels + 1)]
        geometry = self.meta.geometry
        multiscale = {
            "name": self.name,
            "type": "haarvol Haar approximation (docs/TRANSFORM.md)",
            "axes": self.axes(),
            "datasets": datasets,
            "metadata": {"method": "haarvol.inverse(..., level=k)", "version": __version__,
                         "frame": geometry.frame, "source_frame": geometry.source_frame,
                         "oblique": geometry.oblique, "affine": [list(row) for row in geometry.affine]},
        }
        ome: dict[str, Any] = {"version": "0.5", "multiscales": [multiscale]}
        omero = self.omero()
        if omero is not None:
            ome["omero"] = omero
        return {"zarr_format": 3, "node_type": "group", "attributes": {"ome": ome}}

    def array_document(self, level: int) -> dict[str, Any]:
        """Level ``level``'s ``zarr.json``."""
        dtype = self.dtype
        blosc = {"cname": _CODEC.cname, "clevel": _CODEC.clevel, "shuffle": _CODEC.shuffle,
                 "typesize": dtype.itemsize, "blocksize": 0}
        names = (["c"] if self.channels > 1 else []) + ["z", "y", "x"]
        return {
            "zarr_format": 3,
            "node_type": "array",
            "shape": list(self.shape(level)),
            "data_type": dtype.name,
            "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(self.chunk_shape(level))}},
            "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
            "fill_value": 0.0 if dtype.kind == "f" else 0,
            "codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                       {"name": "blosc", "configuration": blosc}],
            "attributes": {},
            "dimension_names": names,
            "storage_transformers": [],
        }

    # --- keys -------------------------------------------------------------------------------

    def metadata_keys(self) -> list[str]:
        return ["zarr.json", *(f"{k}/zarr.json" for k in range(self.meta.levels + 1))]

    def keys(self) -> Iterator[str]:
        """Every key: the documents, then each level's chunks in C order."""
        yield from self.metadata_keys()
        for level in range(self.meta.levels + 1):
            for index in np.ndindex(*self.grid(level)):
                yield f"{level}/c/" + "/".join(str(i) for i in index)

    def exists(self, key: str) -> bool:
        return key in self.metadata_keys() or self._chunk_of(key) is not None

    def get(self, key: str) -> bytes | None:
        """The bytes of ``key``; None for a key the view does not have."""
        if key in self.metadata_keys():
            with self._lock:  # computed once (the window may read a level)
                if key not in self._documents:
                    level = None if key == "zarr.json" else int(key.split("/")[0])
                    document = self.group_document() if level is None else self.array_document(level)
                    self._documents[key] = json.dumps(document, indent=1).encode()
                return self._documents[key]
        found = self._chunk_of(key)
        if found is None:
            return None
        return self.cache.get(key, lambda: self.encode_chunk(*found))

    def _chunk_of(self, key: str) -> tuple[int, tuple[int, ...]] | None:
        """``(level, index)`` of a chunk key inside a level's grid; None for anything else."""
        parts = key.split("/")
        if len(parts) < 3 or parts[1] != "c" or not all(_INDEX.fullmatch(p) for p in parts[:1] + parts[2:]):
            return None
        level = int(parts[0])
        if level > self.meta.levels:
            return None
        index = tuple(int(p) for p in parts[2:])
        grid = self.grid(level)
        if len(index) != len(grid) or any(i >= n for i, n in zip(index, grid)):
            return None
        return level, index

    # --- chunks -----------------------------------------------------------------------------

    def chunk_box(self, level: int, index: Sequence[int]) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """The level-``level`` voxels ``[lo, hi)`` (z, y, x) of chunk ``index``."""
        spatial = index[1:] if self.channels > 1 else index
        size = self.chunk_shape(level)[-3:]
        extent = self.source.level_shape(level)[:3]
        lo = tuple(i * c for i, c in zip(spatial, size))
        hi = tuple(min(a + c, n) for a, c, n in zip(lo, size, extent))
        return (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2])

    def chunk_values(self, level: int, index: Sequence[int]) -> NDArray[Any]:
        """Chunk ``index`` of level ``level``, padded with 0 to the full chunk shape."""
        lo, hi = self.chunk_box(level, index)
        scale = 1 << level
        full = self.meta.spatial_shape
        roi = [(a * scale, min(b * scale, n)) for a, b, n in zip(lo, hi, full)]  # the full-resolution voxels
        channels = [index[0]] if self.channels > 1 else None
        block = self.source.read(level, roi=roi, channels=channels)
        expected = tuple(b - a for a, b in zip(lo, hi)) + ((1,) if channels else ())
        if block.shape != expected or block.dtype.newbyteorder("<") != self.dtype:
            raise FormatError(f"{self.name}: level {level} box {list(lo)}..{list(hi)}: the store read "
                              f"{block.shape} {block.dtype}, expected {expected} {self.dtype}")
        if channels:
            block = np.moveaxis(block, -1, 0)
        out = np.zeros(self.chunk_shape(level), self.dtype)
        out[tuple(slice(0, n) for n in block.shape)] = block
        return out

    def encode_chunk(self, level: int, index: Sequence[int]) -> bytes:
        """Chunk ``index`` of level ``level`` as its codecs (``bytes``, ``blosc``) store it."""
        return _CODEC.encode_chunk(self.chunk_values(level, index))

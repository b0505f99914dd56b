"""A lossy store's exceptions (``docs/FORMAT.md``, "Error-bounded lossy stores"): the
voxels its value transform cannot bring within the bound, stored exactly in the array
:data:`EXCEPTIONS_PATH` as ``(flat position in the volume, value bits)`` columns; where
the encoder puts them and how the reader gets them back."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError
from haarvol.store.chunks import ChunkReader
from haarvol.store.manifest import EXCEPTIONS_PATH

__all__ = ["EXCEPTIONS_PATH", "EXCEPTION_CHUNK", "apply_exceptions", "read_exceptions", "volume_positions"]


EXCEPTION_CHUNK = 1 << 16  # exceptions per chunk of the exceptions array


def volume_positions(positions: NDArray[Any], brick_shape: Sequence[int], lo: Sequence[int],
                     shape: Sequence[int]) -> NDArray[Any]:
    """Flat positions in a brick at ``lo`` -> flat C-order positions in the volume ``shape``."""
    coords = np.unravel_index(positions, tuple(brick_shape))
    offsets = tuple(lo) + (0,) * (len(shape) - 3)
    return np.ravel_multi_index(tuple(c + o for c, o in zip(coords, offsets)), tuple(shape)).astype(np.uint64)


def read_exceptions(reader: ChunkReader, count: int) -> tuple[NDArray[Any], NDArray[Any]]:
    """``(flat positions, bits)`` of a store's ``count`` exceptions, through a
    :class:`ChunkReader`'s byte store (verified, counted in its stats)."""
    if count == 0:
        return np.empty(0, np.uint64), np.empty(0, np.uint64)
    store = reader.store
    where = f"{store.url}/{EXCEPTIONS_PATH}/zarr.json"
    info = reader.array_meta(EXCEPTIONS_PATH)
    if info.shape != (2, count) or info.dtype != np.dtype("<u8") or info.chunks[0] != 2:
        raise FormatError(f"{where}: expected a uint64 array of shape [2, {count}] in chunks of two rows, found "
                          f"{info.dtype} {list(info.shape)} chunks {list(info.chunks)}")
    out = np.empty((2, count), np.uint64)
    width = info.chunks[1]
    for i in range(-(-count // width)):
        body, decoded = reader.require_chunk(EXCEPTIONS_PATH, (0, i))
        out[:, i * width : (i + 1) * width] = decoded[:, : min(width, count - i * width)]
        reader.stats.chunks_read += 1
        reader.stats.bytes_fetched += len(body)
    voxels = math.prod(reader.meta.shape)
    if count and (int(out[0].max()) >= voxels or np.any(np.diff(out[0].astype(np.int64)) <= 0)):
        raise FormatError(f"{store.url}/{EXCEPTIONS_PATH}: positions must rise strictly within the volume's "
                          f"{voxels} voxels")
    return out[0], out[1]


def apply_exceptions(block: NDArray[Any], flat: NDArray[Any], bits: NDArray[Any], shape: Sequence[int],
                     lo: Sequence[int], channels: Sequence[int] | None) -> None:
    """Write the exceptions that fall in ``block`` (full-resolution voxels from ``lo``, the
    volume ``shape``; ``channels`` the volume channels of the block's last axis)."""
    if not flat.size:
        return
    coords = np.unravel_index(flat.astype(np.int64), tuple(shape))
    inside = np.ones(flat.shape, bool)
    for axis in range(3):
        inside &= (coords[axis] >= lo[axis]) & (coords[axis] < lo[axis] + block.shape[axis])
    target = [coords[axis][inside] - lo[axis] for axis in range(3)]
    values = bits[inside].astype(f"u{block.dtype.itemsize}").view(block.dtype)
    if len(shape) == 4:
        lookup = np.full(shape[3], -1, np.int64)
        lookup[list(channels if channels is not None else range(shape[3]))] = np.arange(block.shape[3])
        column = lookup[coords[3][inside]]
        keep = column >= 0
        target, values = [t[keep] for t in target] + [column[keep]], values[keep]
    block[tuple(target)] = values

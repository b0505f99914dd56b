"""Volume sources and the lazy array proxy over them.

A source knows its shape, dtype, channels and spacing and can read one axis-aligned
box of voxels. :class:`VolumeProxy` (in the spirit of nibabel's ``ArrayProxy``) adds
numpy basic indexing on top and reads only the box the index needs. Everything is in
haarvol's axis order: ``(z, y, x)``, plus a trailing channel axis for multi-channel
sources; spacing is ``(dz, dy, dx)``.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import DTypeLike, NDArray

from haarvol.errors import FormatError, InvalidInputError
from haarvol.volume.paged import PagedFile, c_order

__all__ = ["VolumeSource", "VolumeProxy", "RawVolume", "RawLayout", "ArraySource", "iter_slabs"]


@runtime_checkable
class VolumeSource(Protocol):
    """What every reader provides; ``read_box`` takes spatial ``(z, y, x)`` bounds.

    A reader whose format has a world frame also has a read-only ``geometry`` (a
    :class:`~haarvol.volume.geometry.Geometry`); ``geometry_of(source)`` gives it, or the
    unknown frame of the spacing for a source without one. A reader whose format says
    what was scanned also has ``modality_hint`` (``str | None``, read with
    ``getattr(source, "modality_hint", None)``; :func:`haarvol.volume.stats.guess_modality`)."""

    # read-only: a reader may hold these as attributes or compute them as properties
    @property
    def shape(self) -> tuple[int, ...]: ...

    @property
    def dtype(self) -> np.dtype[Any]: ...

    @property
    def spacing(self) -> tuple[float, float, float]: ...

    @property
    def channels(self) -> int: ...

    @property
    def format(self) -> str: ...

    @property
    def name(self) -> str: ...

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]: ...

    def close(self) -> None: ...


class VolumeProxy:
    """A lazy ``(z, y, x[, c])`` array over a :class:`VolumeSource`.

    Supports integers, slices (any step) and ``...``; fancy (array/list/bool) indexing
    is refused. ``np.asarray(proxy)`` reads everything.
    """

    def __init__(self, source: VolumeSource) -> None:
        self.source = source

    @property
    def shape(self) -> tuple[int, ...]:
        return self.source.shape

    @property
    def dtype(self) -> np.dtype[Any]:
        return self.source.dtype

    @property
    def spacing(self) -> tuple[float, float, float]:
        return self.source.spacing

    @property
    def channels(self) -> int:
        return self.source.channels

    @property
    def ndim(self) -> int:
        return len(self.source.shape)

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"VolumeProxy({self.source.format} {self.source.name!r}, shape={self.shape}, dtype={self.dtype})"

    def __array__(self, dtype: DTypeLike = None, copy: bool | None = None) -> NDArray[Any]:
        data = self[...]
        return data if dtype is None else data.astype(dtype, copy=False)

    def __getitem__(self, key: Any) -> NDArray[Any]:
        index = _normalise_index(key, self.shape)
        spatial = 3
        start: list[int] = []
        stop: list[int] = []
        local: list[int | slice] = []
        for axis, item in enumerate(index):
            if axis >= spatial:  # channels: read_box returns them all, so select absolutely
                lo, hi, step = (item, item + 1, 1) if isinstance(item, int) else item
                local.append(item if isinstance(item, int) else slice(lo, hi if hi >= 0 else None, step))
                continue
            sel: int | slice
            if isinstance(item, int):
                lo, hi, sel = item, item + 1, 0
            else:
                lo, hi, step = item
                count = len(range(lo, hi, step))
                if count == 0:
                    lo = hi = 0
                    sel = slice(0, 0)
                elif step > 0:
                    last = lo + (count - 1) * step
                    sel = slice(0, last - lo + 1, step)
                    hi = last + 1
                else:
                    last = lo + (count - 1) * step
                    sel = slice(lo - last, None, step)  # lo - last is a multiple of -step
                    lo, hi = last, lo + 1
            start.append(lo)
            stop.append(hi)
            local.append(sel)
        if any(hi <= lo for lo, hi in zip(start, stop)):
            box = np.empty(tuple(max(0, h - l) for l, h in zip(start, stop)) + self.shape[spatial:], self.dtype)
        else:
            box = self.source.read_box(tuple(start), tuple(stop))
        selected = box[tuple(local)]
        # a C-order copy, so no view keeps the whole box alive; all-integer indices give a scalar
        return c_order(selected) if isinstance(selected, np.ndarray) else selected


def _normalise_index(key: Any, shape: tuple[int, ...]) -> list[int | tuple[int, int, int]]:
    items = key if isinstance(key, tuple) else (key,)
    if sum(item is Ellipsis for item in items) > 1:
        raise InvalidInputError("an index can only have a single ellipsis ('...')")
    if Ellipsis in [i for i in items if i is Ellipsis]:
        at = next(n for n, i in enumerate(items) if i is Ellipsis)
        fill = len(shape) - (len(items) - 1)
        items = items[:at] + (slice(None),) * fill + items[at + 1 :]
    if len(items) > len(shape):
        raise InvalidInputError(f"too many indices: {len(items)} for a {len(shape)}-dimensional volume")
    items = tuple(items) + (slice(None),) * (len(shape) - len(items))
    result: list[int | tuple[int, int, int]] = []
    for axis, (item, n) in enumerate(zip(items, shape)):
        if isinstance(item, slice):
            result.append(item.indices(n))
            continue
        if isinstance(item, (bool, np.bool_)) or item is None:
            raise InvalidInputError(f"axis {axis}: {item!r} indexing is not supported; use integers and slices")
        try:
            position = operator.index(item)
        except TypeError:
            raise InvalidInputError(
                f"axis {axis}: fancy indexing with {type(item).__name__} is not supported; "
                "use integers and slices (read a box, then index the numpy array)"
            ) from None
        if not -n <= position < n:
            raise IndexError(f"index {position} is out of bounds for axis {axis} with size {n}")
        result.append(position % n)
    return result


@dataclass(frozen=True)
class RawLayout:
    """Where voxels lie in a file: a C-ordered array at ``offset``.

    ``file_shape`` is the spatial shape in file order (slowest first) and ``axes[i]``
    the file axis holding haarvol axis ``i`` (z, y, x); ``dtype`` is one sample, with
    ``samples`` per voxel stored adjacently.
    """

    offset: int
    file_shape: tuple[int, int, int]
    axes: tuple[int, int, int]
    dtype: np.dtype[Any]
    samples: int = 1

    @property
    def voxel_bytes(self) -> int:
        return self.dtype.itemsize * self.samples

    @property
    def payload_bytes(self) -> int:
        return math.prod(self.file_shape) * self.voxel_bytes

    @property
    def shape(self) -> tuple[int, int, int]:
        z, y, x = self.axes
        return self.file_shape[z], self.file_shape[y], self.file_shape[x]

    def check_fits(self, name: str, file_size: int, *, exact: bool) -> None:
        """Refuse a payload that the file cannot hold (before anything is allocated)."""
        if any(n <= 0 for n in self.file_shape):
            raise FormatError(f"{name}: dimensions {self.file_shape} must all be positive")
        available = file_size - self.offset
        if available < self.payload_bytes:
            raise FormatError(
                f"{name}: truncated payload at offset {self.offset}: expected {self.payload_bytes} bytes "
                f"for dimensions {self.file_shape} x {self.voxel_bytes} bytes, found {max(available, 0)}"
            )
        if exact and available != self.payload_bytes:
            raise FormatError(
                f"{name}: {available - self.payload_bytes} bytes after the payload "
                f"(expected exactly {self.payload_bytes} bytes from offset {self.offset})"
            )


class RawVolume:
    """Voxels of a :class:`RawLayout` read through a :class:`PagedFile`.

    ``decode`` turns a box of raw samples (file order, shape ``(..., samples)``) into
    output samples; ``encode`` is its inverse for writing.
    """

    def __init__(
        self,
        paged: PagedFile,
        layout: RawLayout,
        *,
        dtype: np.dtype[Any],
        channels: int,
        spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
        format: str = "raw",
        decode: Callable[[NDArray[Any]], NDArray[Any]] | None = None,
        encode: Callable[[NDArray[Any]], NDArray[Any]] | None = None,
    ) -> None:
        self.paged = paged
        self.layout = layout
        self.dtype = np.dtype(dtype)
        self.channels = channels
        self.spacing = spacing
        self.format = format
        self.name = paged.file.name
        self._decode = decode
        self._encode = encode
        self.shape = layout.shape + ((channels,) if channels > 1 else ())
        # the haarvol axis stored slowest in the file: slabs along it are contiguous
        self.slab_axis = layout.axes.index(0)

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        lay = self.layout
        fstart = [0, 0, 0]
        fstop = [0, 0, 0]
        for axis in range(3):
            fstart[lay.axes[axis]], fstop[lay.axes[axis]] = start[axis], stop[axis]
        raw = self._read_file_box(fstart, fstop)
        if self._decode is not None:
            raw = self._decode(raw)
        elif raw.dtype != self.dtype:
            raw = raw.astype(self.dtype)
        # file order -> (z, y, x); the sample axis stays last
        order = list(lay.axes) + [3]
        out = raw.transpose(order)
        return out if self.channels > 1 else out[..., 0]

    def read_box_into(self, start: Sequence[int], stop: Sequence[int], out: NDArray[Any]) -> NDArray[Any]:
        """:meth:`read_box` into ``out`` where the file holds the box as it is returned
        ((z, y, x) order, the source's dtype, nothing to decode), else a new array."""
        lay = self.layout
        if lay.axes != (0, 1, 2) or self._decode is not None or lay.dtype != self.dtype:
            return self.read_box(start, stop)
        counts = [b - a for a, b in zip(start, stop)]
        self._read_file_box(list(start[:3]), list(stop[:3]), out.reshape(counts + [lay.samples]))
        return out

    def _read_file_box(self, start: list[int], stop: list[int], out: NDArray[Any] | None = None) -> NDArray[Any]:
        lay = self.layout
        _, s1, s2 = lay.file_shape
        vb = lay.voxel_bytes
        counts = [stop[i] - start[i] for i in range(3)]
        if out is None:
            out = np.empty(counts + [lay.samples], lay.dtype)
        offset = lay.offset + ((start[0] * s1 + start[1]) * s2 + start[2]) * vb
        self.paged.gather(offset, (counts[0], counts[1], counts[2] * vb), (s1 * s2 * vb, s2 * vb), out)
        return out

    def write_box(self, start: Sequence[int], data: NDArray[Any]) -> None:
        """Write ``data`` (haarvol order, this source's dtype) with its corner at ``start``."""
        lay = self.layout
        data = np.asarray(data)
        if self.channels == 1:
            data = data[..., None]
        if data.shape[3] != self.channels or data.ndim != 4:
            raise InvalidInputError(f"data of shape {data.shape} does not match {self.channels} channels")
        stop = [start[a] + data.shape[a] for a in range(3)]
        if any(s < 0 or e > n for s, e, n in zip(start, stop, self.shape[:3])):
            raise InvalidInputError(f"box {tuple(start)}..{tuple(stop)} is outside the volume {self.shape[:3]}")
        inverse_order = [0, 0, 0]
        for axis in range(3):
            inverse_order[lay.axes[axis]] = axis
        file_box = data.transpose(inverse_order + [3])
        raw = self._encode(file_box) if self._encode is not None else file_box.astype(lay.dtype, copy=False)
        raw = raw if raw.flags.c_contiguous else c_order(raw)
        fstart = [start[inverse_order[i]] for i in range(3)]
        s0, s1, s2 = lay.file_shape
        vb = lay.voxel_bytes
        full_rows = raw.shape[2] == s2
        for i in range(raw.shape[0]):
            if full_rows:  # the rows of this plane are adjacent in the file: one write
                offset = lay.offset + ((fstart[0] + i) * s1 + fstart[1]) * s2 * vb
                self.paged.write(offset, raw[i].tobytes())
                continue
            for j in range(raw.shape[1]):
                offset = lay.offset + (((fstart[0] + i) * s1 + fstart[1] + j) * s2 + fstart[2]) * vb
                self.paged.write(offset, raw[i, j].tobytes())

    def close(self) -> None:
        self.paged.close()


@dataclass
class ArraySource:
    """An in-memory (or memory-mapped) array as a source; already in haarvol order."""

    array: NDArray[Any]
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    format: str = "array"
    name: str = "<array>"
    channels: int = field(init=False)
    slab_axis: int = 0

    def __post_init__(self) -> None:
        if self.array.ndim not in (3, 4):
            raise InvalidInputError(f"{self.name}: expected a 3-D or 4-D array, found {self.array.ndim}-D")
        self.channels = self.array.shape[3] if self.array.ndim == 4 else 1

    @property
    def shape(self) -> tuple[int, ...]:
        return self.array.shape

    @property
    def dtype(self) -> np.dtype[Any]:
        return self.array.dtype

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        return np.asarray(self.array[tuple(slice(a, b) for a, b in zip(start, stop))])

    def read_box_into(self, start: Sequence[int], stop: Sequence[int], out: NDArray[Any]) -> NDArray[Any]:
        np.copyto(out, self.array[tuple(slice(a, b) for a, b in zip(start, stop))])
        return out

    def close(self) -> None:
        pass


def read_box_into(source: VolumeSource, start: Sequence[int], stop: Sequence[int], out: NDArray[Any]
                  ) -> NDArray[Any]:
    """``source.read_box(start, stop)``, into ``out`` (C-contiguous, the box's shape and the
    source's dtype) where the source can read into a given array (``read_box_into``), else a
    new array. Reusing ``out`` spares the kernel zeroing fresh pages for every box, which
    cost a bulk reader more than the copy itself (docs/BENCHMARKS.md, section 4)."""
    reader = getattr(source, "read_box_into", None)
    return source.read_box(start, stop) if reader is None else reader(start, stop, out)


def iter_slabs(shape: Sequence[int], axis: int, max_bytes: int, voxel_bytes: int
               ) -> Iterator[tuple[tuple[int, ...], tuple[int, ...]]]:
    """``(start, stop)`` spatial boxes of whole slabs along ``axis``, each within ``max_bytes``."""
    spatial = list(shape[:3])
    plane = max(1, math.prod(n for a, n in enumerate(spatial) if a != axis) * voxel_bytes)
    step = max(1, max_bytes // plane)
    for lo in range(0, spatial[axis], step):
        start = [0, 0, 0]
        stop = list(spatial)
        start[axis], stop[axis] = lo, min(lo + step, spatial[axis])
        yield tuple(start), tuple(stop)

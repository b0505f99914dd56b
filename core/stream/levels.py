"""A store's levels as lazy arrays: :class:`LevelArray` (``store.level(k)``) and its dask
array (``store.to_dask(k)``).

A level array has the shape of level ``k``'s approximation (``(z, y, x)``, or ``(z, y, x, c)``
with the store's trailing channel axis), its voxels exactly what ``store.read(k)`` gives,
and basic NumPy indexing: integers (negative ones count from the end), slices with any
step, and ``...``. A slice reads only the chunks it needs: its indices along each axis are
grouped into runs that skip no whole chunk of the level's grid (:func:`level_chunks`),
and each box of runs is one ROI read (:meth:`HaarStore.read`), so a strided slice does
not fetch the chunks between its samples. Chunks read once stay in the store's LRU cache.

The level's chunk grid is the one its reconstruction falls into naturally: at the coarsest
level the approximation's chunks; at a finer level ``k`` twice the chunk of the details of
cycle ``k + 1`` (one chunk of each subband refines one such block), one channel per chunk as
the store has them. ``to_dask`` uses it, so every dask task reads its own chunks.

A level array pickles as its store's URL, open options and level (a dask.distributed worker
opens the store itself, once per process).
"""

from __future__ import annotations

import json
import operator
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import DTypeLike, NDArray

from haarvol.errors import InvalidInputError, LevelError, MissingDependencyError
from haarvol.store.meta import StoreMeta

if TYPE_CHECKING:
    from haarvol.store.bytes import ByteStore
    from haarvol.store.chunks import ChunkReader


class LevelStore(Protocol):
    """What a level array needs of its store (:class:`haarvol.stream.refine.HaarStore`,
    which imports this module: the protocol keeps the import one way)."""

    url: str
    meta: StoreMeta
    reader: ChunkReader
    bytes: ByteStore

    @property
    def levels(self) -> int: ...

    @property
    def shape(self) -> tuple[int, ...]: ...

    def level_shape(self, level: int) -> tuple[int, ...]: ...

    def read(self, level: int | None = 0, *, roi: Sequence[Sequence[int]] | None = None,
             channels: Sequence[int] | None = None) -> NDArray[Any]: ...


# reopens a pickled level array's store (once per process) and gives the level again
Reopen = Callable[[str, tuple[int, int, float, int], int], "LevelArray"]

__all__ = ["LevelArray", "LevelIndexError", "level_chunks"]


class LevelIndexError(InvalidInputError, IndexError):
    """An index that a level array does not take (out of bounds, too many, not basic)."""


def level_chunks(meta: StoreMeta, level: int) -> tuple[int, ...]:
    """The chunk shape of level ``level``'s grid (``(z, y, x)``, then 1 per channel where the
    store has channels): the approximation's chunks at the coarsest level, twice those of
    the details of cycle ``level + 1`` below it, clipped to the level's shape."""
    if not 0 <= level <= meta.levels:
        raise LevelError(f"level {level} is outside 0..{meta.levels}")
    shape = meta.plan.approx_shape(level)[:3]
    if level == meta.levels:
        spatial = meta.chunk_shape(level, None)[:3]
    else:
        spatial = tuple(2 * c for c in meta.chunk_shape(level + 1, "ddd")[:3])
    return tuple(min(c, n) for c, n in zip(spatial, shape)) + ((1,) if meta.channels > 1 else ())


class LevelArray:
    """Level ``level`` of a store as a read-only lazy array (see the module's docstring)."""

    def __init__(self, store: LevelStore, level: int, reopen: Reopen) -> None:
        if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
            raise InvalidInputError(f"level must be an integer, got {level!r}")
        level = int(level)
        if not 0 <= level <= store.levels:
            raise LevelError(f"level {level} is outside 0..{store.levels} of {store.url}")
        self.store = store
        self.level = level
        self._reopen = reopen
        self.shape: tuple[int, ...] = tuple(store.level_shape(level))
        # what a read gives: the source's dtype, float64 means in average mode
        self.dtype: np.dtype[Any] = np.dtype(np.float64) if store.meta.mode == "average" else store.meta.dtype
        self.chunks: tuple[int, ...] = level_chunks(store.meta, level)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def nbytes(self) -> int:
        return self.size * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"LevelArray({self.store.url!r}, level={self.level}, shape={self.shape}, dtype={self.dtype})"

    def __array__(self, dtype: DTypeLike | None = None, copy: bool | None = None) -> NDArray[Any]:
        data = self[...]
        return data if dtype is None else data.astype(dtype, copy=False)

    def __getitem__(self, key: Any) -> NDArray[Any]:
        """The voxels ``key`` selects, as NumPy's basic indexing would give them."""
        selections, dropped = self._selections(key)
        out = np.empty(tuple(len(r) for r in selections), self.dtype)
        if out.size:
            self._fill(out, selections)
        flips = tuple(axis for axis, r in enumerate(selections) if r.step < 0)
        if flips:
            out = np.flip(out, flips)
        if not out.flags.c_contiguous:
            out = out.copy()
        # an integer's axis (of length 1) goes; a reshape keeps an array where every axis goes
        return out.reshape(tuple(n for axis, n in enumerate(out.shape) if axis not in dropped))

    def _selections(self, key: Any) -> tuple[list[range], set[int]]:
        """Each axis's selected indices, in output order, and the axes an integer drops."""
        parts = key if isinstance(key, tuple) else (key,)
        ellipses = [i for i, part in enumerate(parts) if part is Ellipsis]  # `is`: an array part has no ==
        if len(ellipses) > 1:
            raise LevelIndexError(f"{self!r}: an index can only have a single ellipsis ('...'), got {key!r}")
        if ellipses:
            at = ellipses[0]
            parts = parts[:at] + (slice(None),) * (self.ndim - len(parts) + 1) + parts[at + 1 :]
        if len(parts) > self.ndim:
            raise LevelIndexError(f"{self!r}: too many indices ({len(parts)}) for {self.ndim} axes")
        parts = parts + (slice(None),) * (self.ndim - len(parts))
        selections: list[range] = []
        dropped: set[int] = set()
        for axis, (part, n) in enumerate(zip(parts, self.shape)):
            if isinstance(part, slice):
                selections.append(range(*part.indices(n)))
                continue
            if isinstance(part, (bool, np.bool_)):
                raise LevelIndexError(f"{self!r}: axis {axis}: boolean index {part!r}; only integers, slices "
                                      "and '...' (basic indexing)")
            try:
                index = operator.index(part)
            except TypeError:
                raise LevelIndexError(f"{self!r}: axis {axis}: index {part!r} of type {type(part).__name__}; "
                                      "only integers, slices and '...' (basic indexing)") from None
            if not -n <= index < n:
                raise LevelIndexError(f"{self!r}: index {index} is out of bounds for axis {axis} of size {n}")
            index %= n
            selections.append(range(index, index + 1))
            dropped.add(axis)
        return selections, dropped

    def _fill(self, out: NDArray[Any], selections: Sequence[range]) -> None:
        """Read the selected voxels into ``out`` (ascending order along every axis), one ROI
        read per box of runs."""
        ascending = [r if r.step > 0 else r[::-1] for r in selections]
        runs = [_runs(r, edge) for r, edge in zip(ascending[:3], self.chunks[:3])]
        channels = None if self.ndim == 3 else tuple(ascending[3])
        scale = 1 << self.level
        full = self.store.shape[:3]
        for zr in runs[0]:
            for yr in runs[1]:
                for xr in runs[2]:
                    box = (zr, yr, xr)
                    roi = [(first * scale, min((last + 1) * scale, n)) for (_, first, last, _), n in zip(box, full)]
                    data = self.store.read(self.level, roi=roi, channels=channels)
                    expected = tuple(last + 1 - first for _, first, last, _ in box)
                    assert data.shape[:3] == expected, (data.shape, expected)  # the ROI is the box at this level
                    picked = data[tuple(slice(None, None, step) for _, _, _, step in box)]
                    out[tuple(slice(at, at + picked.shape[axis]) for axis, (at, _, _, _) in enumerate(box))] = picked

    def to_dask(self) -> Any:
        """This level as a dask array, chunked as the level's grid (:func:`level_chunks`);
        each task reads its chunk from the store (a ``dask.array.Array``)."""
        try:
            import dask.array as da
            from dask.base import tokenize
        except ImportError:
            raise MissingDependencyError(f"{self.store.url}: to_dask needs dask; pip install haarvol[dask]") from None
        identity = self.store.meta.generation or json.dumps(self.store.meta.to_attrs(), sort_keys=True, default=str)
        name = f"haarvol-level-{tokenize(self.store.url, identity, self.level)}"
        from_array: Any = da.from_array  # partly annotated, untyped to mypy
        return from_array(self, chunks=self.chunks, name=name, lock=False, asarray=True, inline_array=False,
                          meta=np.empty((0,) * self.ndim, self.dtype))

    def __reduce__(self) -> tuple[Any, ...]:
        store = self.store
        options = (store.reader.cache_bytes, store.bytes.retries, store.bytes.timeout, store.reader.threads)
        return self._reopen, (store.url, options, self.level)


def _runs(indices: range, edge: int) -> list[tuple[int, int, int, int]]:
    """Ascending ``indices`` cut where a whole chunk (of ``edge``) lies between two of them:
    ``(position in the selection, first index, last index, step)`` for each run."""
    if len(indices) == 1 or indices.step <= edge:  # no chunk can be skipped between neighbours
        return [(0, indices[0], indices[-1], max(1, indices.step))]
    runs: list[tuple[int, int, int, int]] = []
    start = 0
    for i in range(1, len(indices) + 1):
        if i == len(indices) or indices[i] // edge - indices[i - 1] // edge > 1:
            runs.append((start, indices[start], indices[i - 1], indices.step))
            start = i
    return runs

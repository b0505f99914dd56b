"""The progressive reader: open a store, ask for what a scene needs, refine coarse to fine.

A :class:`Request` names a region of interest (full-resolution voxels), channels and a
target level. :class:`Refinement` fetches the coarsest approximation of the region,
then each level's detail chunks, and undoes one cycle at a time on the region's block
only, reusing the previous level. ``step()`` does one bounded unit of work (one chunk,
or one slab of one inverse cycle) so that a UI timer can drive it; iterating yields a
:class:`LevelResult` per level. Stopping at any point leaves the reader consistent.
From a remote store the finer levels' chunks are fetched ahead, in the order of the rows
they fill, while the rows above them are reconstructed; never before the preview is in hand.
"""


from __future__ import annotations

import functools
import math
import time
import warnings
from collections import deque
from collections.abc import Generator, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, HaarvolWarning, InvalidInputError, LevelError
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import ChunkId, ChunkReader, chunk_overlap, read_group_meta, worker_pool
from haarvol.store.exceptions import apply_exceptions, read_exceptions
from haarvol.store.meta import LevelInfo, StoreMeta
from haarvol.stream.lod import CameraView, box_at_level, level_for_budget, level_for_camera
from haarvol.stream.requests import LevelResult, Request, StepReport
from haarvol.transform.haar import from_work_domain, inverse_cycle_block
from haarvol.transform.plan import subband_keys
from haarvol.transform.prediction import prediction, predicts
from haarvol.volume.geometry import Geometry

if TYPE_CHECKING:
    from haarvol.ngff.zarr_store import NgffStore
    from haarvol.stream.levels import LevelArray

_SLAB_VOXELS = 1 << 21  # voxels of output per inverse step: a few MB, tens of milliseconds

Box = tuple[tuple[int, ...], tuple[int, ...]]  # a block's corners: [lo, hi) along each axis


class HaarStore:
    """A haarvol store opened for reading (a folder, ``file://``, ``http(s)://``, ``s3://``)."""

    def __init__(self, url: str, *, cache_bytes: int = 256 << 20, retries: int = 3, timeout: float = 10.0,
                 threads: int | None = None) -> None:
        self.url = str(url)
        self.bytes = open_byte_store(self.url, retries=retries, timeout=timeout)
        self.meta: StoreMeta = read_group_meta(self.bytes)
        if not self.meta.complete:
            raise FormatError(f"{self.url}/zarr.json: field complete is false: the store is incomplete "
                              "(its encode did not finish)")
        if self.meta.generation is None:
            warnings.warn(HaarvolWarning(f"{self.url}: written before manifests (no generation in zarr.json): its "
                                         "chunks are checked for damage but cannot be checked for identity "
                                         "(a swapped or replaced chunk is not detected); encode it again to seal it"),
                          stacklevel=2)
        self.reader = ChunkReader(self.bytes, self.meta, cache_bytes=cache_bytes, threads=threads)
        self.plan = self.meta.plan
        self._exceptions: tuple[NDArray[Any], NDArray[Any]] | None = None

    @property
    def levels(self) -> int:
        return self.meta.levels

    @property
    def shape(self) -> tuple[int, ...]:
        return self.meta.shape

    @property
    def spacing(self) -> tuple[float, float, float]:
        return self.meta.spacing

    @property
    def geometry(self) -> Geometry:
        """The store's world frame; ``geometry.level(k)`` is level k's."""
        return self.meta.geometry

    @property
    def channels(self) -> int:
        return self.meta.channels

    def level_shape(self, level: int) -> tuple[int, ...]:
        return self.plan.approx_shape(level)

    def exceptions(self) -> tuple[NDArray[Any], NDArray[Any]]:
        """A lossy store's exactly stored voxels, ``(flat positions, value bits)``; fetched once."""
        if self._exceptions is None:
            quantizer = self.meta.quantizer
            self._exceptions = read_exceptions(self.reader, 0 if quantizer is None else quantizer.exceptions)
        return self._exceptions

    def level_info(self, level: int) -> LevelInfo:
        return next(i for i in self.meta.level_info if i.level == level)

    def request(
        self,
        level: int | None = None,
        *,
        roi: Sequence[Sequence[int]] | None = None,
        world_roi: Sequence[Sequence[float]] | None = None,
        channels: Sequence[int] | None = None,
        camera: CameraView | None = None,
        voxel_budget: int | None = None,
        memory_budget: int | None = None,
    ) -> Request:
        """A request; ``roi`` is ``((z0, z1), (y0, y1), (x0, x1))`` in voxels, ``world_roi``
        the same in the spacing's units (voxel ``i`` sits at ``i * spacing``). The level is
        ``level``, else the coarsest that a ``camera`` (``distance``, ``fov_y_degrees``,
        ``viewport_pixels``) needs, else the finest that fits a voxel or memory budget,
        else 0."""
        spatial = self.meta.spatial_shape
        if roi is not None and world_roi is not None:
            raise InvalidInputError("give roi or world_roi, not both")
        if world_roi is not None:
            roi = [(math.floor(a / s), math.ceil(b / s) + 1) for (a, b), s in zip(world_roi, self.spacing)]
        box = [(0, n) for n in spatial] if roi is None else [tuple(int(v) for v in r) for r in roi]
        if len(box) != 3:
            raise InvalidInputError(f"roi must have three (start, stop) pairs, got {roi!r}")
        z0, y0, x0 = (max(0, a) for a, _ in box)
        z1, y1, x1 = (min(n, b) for (_, b), n in zip(box, spatial))
        lo, hi = (z0, y0, x0), (z1, y1, x1)
        if any(b <= a for a, b in zip(lo, hi)):
            raise InvalidInputError(f"roi {roi!r} does not intersect the volume {spatial}")
        chosen = None if channels is None else tuple(int(c) for c in channels)
        if chosen is not None and (not chosen or any(not 0 <= c < self.channels for c in chosen)):
            raise InvalidInputError(f"channels {chosen} are outside 0..{self.channels - 1}")
        if level is None:
            shapes = [self.level_shape(k)[:3] for k in range(self.levels + 1)]
            if camera is not None:
                level = level_for_camera(self.spacing, self.levels, **camera)
            elif voxel_budget is not None:
                level = level_for_budget(lo, hi, self.levels, shapes, voxel_budget)
            elif memory_budget is not None:
                per_voxel = self.meta.dtype.itemsize * (len(chosen) if chosen else self.channels)
                level = level_for_budget(lo, hi, self.levels, shapes, max(1, memory_budget // per_voxel))
            else:
                level = 0
        if not 0 <= level <= self.levels:
            raise LevelError(f"level {level} is outside 0..{self.levels} of {self.url}")
        return Request(level, lo, hi, chosen)

    def refine(self, request: Request | None = None) -> Refinement:
        return Refinement(self, request or self.request())

    def read(self, level: int | None = 0, *, roi: Sequence[Sequence[int]] | None = None,
             channels: Sequence[int] | None = None, request: Request | None = None) -> NDArray[Any]:
        """The region at ``level`` (``roi``, ``channels`` as for :meth:`request`; or any
        ``request`` it built), refined all the way, with no intermediate results kept."""
        if request is None:
            request = self.request(level, roi=roi, channels=channels)
        last = deque(self.refine(request), maxlen=1)
        assert last, "a refinement yields at least its coarsest level"
        return last[0].data

    def level(self, level: int) -> LevelArray:
        """Level ``level`` as a lazy array (shape, dtype, basic slicing that reads only the
        chunks a slice needs): :class:`haarvol.stream.levels.LevelArray`."""
        from haarvol.stream.levels import LevelArray

        return LevelArray(self, level, reopened_level)

    def to_dask(self, level: int = 0) -> Any:
        """Level ``level`` as a ``dask.array.Array`` chunked as the store's chunks of that
        level (needs haarvol[dask])."""
        return self.level(level).to_dask()

    def ngff(self, *, chunk: int = 64, cache_bytes: int = 64 << 20) -> NgffStore:
        """The store's OME-Zarr view (:mod:`haarvol.ngff`) as a read-only zarr-python ``Store``
        (a :class:`haarvol.ngff.zarr_store.NgffStore`): ``zarr.open_group(store.ngff(), mode="r")``."""
        from haarvol.ngff.view import NgffView
        from haarvol.ngff.zarr_store import NgffStore

        return NgffStore(NgffView(self, chunk=chunk, cache_bytes=cache_bytes))


def open_store(url: str, *, cache_bytes: int = 256 << 20, retries: int = 3, timeout: float = 10.0,
               threads: int | None = None) -> HaarStore:
    """Open a store; metadata is read now, voxels only when refined. A remote fetch is
    retried ``retries`` times after a transient failure; ``timeout`` (seconds) bounds
    connecting and each read. ``threads`` (default: the CPU cores) decode chunks of a
    local store and undo inverse cycles side by side; an ``http(s)://`` store is fetched
    ``haarvol.store.bytes.HTTP_CONNECTIONS`` chunks at once over persistent connections, the
    finer levels' ahead of their inverse cycles (``store.reader.fetch_threads = 1``: one at a
    time). The results are the same for any number."""
    return HaarStore(str(url), cache_bytes=cache_bytes, retries=retries, timeout=timeout, threads=threads)


@functools.lru_cache(maxsize=16)
def _shared_store(url: str, options: tuple[int, int, float, int]) -> HaarStore:
    """A store opened once per process for the level arrays unpickled there."""
    cache_bytes, retries, timeout, threads = options
    return open_store(url, cache_bytes=cache_bytes, retries=retries, timeout=timeout, threads=threads)


def reopened_level(url: str, options: tuple[int, int, float, int], level: int) -> LevelArray:
    """A pickled :class:`~haarvol.stream.levels.LevelArray` again, in this process."""
    return _shared_store(url, options).level(level)


class Refinement:
    """Coarse-to-fine reconstruction of one request, in bounded steps."""

    def __init__(self, store: HaarStore, request: Request) -> None:
        self.store = store
        self.request = request
        meta = store.meta
        self._channels = request.channels or (tuple(range(meta.channels)) if meta.channels > 1 else None)
        # the block each level's result covers, from the region upward
        self._boxes: list[tuple[tuple[int, int, int], tuple[int, int, int]]] = []
        lo, hi = request.lo, request.hi
        for level in range(meta.levels + 1):
            self._boxes.append(box_at_level(lo, hi, level, store.level_shape(level)[:3]))
        self._predict = predicts(meta.codec.predict, meta.mode)
        # the approximation held at each level, and the details needed (more when predicting)
        self._held: Sequence[Box]
        self._needed: Sequence[Box]
        self._held, self._needed = self._working_boxes() if self._predict else (self._boxes, self._boxes)
        self._started = time.perf_counter()
        self._fetched0 = store.reader.stats.bytes_fetched
        self._chunks0 = store.reader.stats.chunks_read
        self._units = self._plan_units()
        self._done_units = 0
        self._work = self._run()
        self.current: LevelResult | None = None
        self._finished = False
        self._pending: list[LevelResult] = []

    @property
    def done(self) -> bool:
        return self._finished

    def _working_boxes(self) -> tuple[list[Box], list[Box]]:
        """The blocks held, and the detail boxes needed, when the store predicts: the details
        are needed over the next finer block halved, and the prediction of a detail reads the
        approximation one voxel either side inside its brick share, so the approximation is
        held one voxel further where an end of the detail range is not a share's edge (the
        block never leaves the region's bricks); only that outer voxel is then
        reconstructed wrong, outside what the finer level needs."""
        held: list[Box] = list(self._boxes)
        needed: list[Box] = list(self._boxes)
        for level in range(self.request.level + 1, self.store.meta.levels + 1):
            share = self.store.meta.brick >> level
            shape, parent = self.store.level_shape(level)[:3], self.store.level_shape(level - 1)[:3]
            lo, hi = held[level - 1]
            lo, hi = tuple(a // 2 for a in lo), tuple(-(-b // 2) for b in hi)
            needed[level] = lo, hi
            box: tuple[list[int], list[int]] = [], []
            for a, b, n, p in zip(lo, hi, shape, parent):
                c = min(b, p // 2)  # the detail range along this axis is [a, c)
                box[0].append(a - 1 if c > a and a % share else a)
                box[1].append(max(b, c + 1) if c > a and c % share and c < n else b)
            held[level] = tuple(box[0]), tuple(box[1])
        return held, needed

    def _box_parts(self, level: int, key: str | None, boxes: Sequence[Box] | None = None
                   ) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The box of an array (approx at ``level``, or a subband of ``level``) of the block
        held (or of ``boxes``) at that level."""
        lo, hi = (self._held if boxes is None else boxes)[level]
        if key is None:
            return lo, hi
        parent = self.store.level_shape(level - 1)[:3]
        hi = tuple(h if letter == "a" else min(h, n // 2) for h, n, letter in zip(hi, parent, key))
        return lo, hi

    def _channel_boxes(self, lo: tuple[int, ...], hi: tuple[int, ...]) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
        if self._channels is None:
            return [(lo, hi)]
        return [(lo + (c,), hi + (c + 1,)) for c in self._channels]

    def _plan_units(self) -> int:
        reader = self.store.reader
        meta = self.store.meta
        units = 0
        for lo, hi in self._channel_boxes(*self._box_parts(meta.levels, None)):
            units += len(reader.chunk_indices(meta.levels, None, lo, hi))
        for level in range(meta.levels, self.request.level, -1):
            for key in subband_keys(3):
                for lo, hi in self._channel_boxes(*self._box_parts(level, key, self._needed)):
                    units += len(reader.chunk_indices(level, key, lo, hi))
            units += len(self._slabs(level))
        return units

    def _slabs(self, level: int) -> list[tuple[int, int]]:
        """Even-aligned z ranges of the parent block, each about ``_SLAB_VOXELS``."""
        lo, hi = self._held[level]
        parent_shape = self.store.level_shape(level - 1)[:3]
        z0, z1 = 2 * lo[0], min(2 * hi[0], parent_shape[0])
        plane = max(1, (min(2 * hi[1], parent_shape[1]) - 2 * lo[1]) * (min(2 * hi[2], parent_shape[2]) - 2 * lo[2]))
        step = max(2, (_SLAB_VOXELS // plane) // 2 * 2)
        return [(s, min(s + step, z1)) for s in range(z0, z1, step)]

    def _plan_fetch(self, level: int, keys: Sequence[str | None], *, by_rows: bool = False) -> _Fetch:
        """The chunks of the held block's boxes of ``keys`` (the approximation: None) at
        ``level`` and where each goes (details outside the needed box are 0): key by key,
        or, ``by_rows``, by the first box row each fills (so that inverse slabs can start
        while the rows below them are still being fetched)."""
        reader = self.store.reader
        plan = _Fetch()
        channels = () if self._channels is None else (len(self._channels),)
        for key in keys:
            held_lo, held_hi = self._box_parts(level, key)
            need_lo, need_hi = self._box_parts(level, key, self._held if key is None else self._needed)
            dtype = self.store.meta.approx_dtype if key is None else self.store.meta.detail_dtype
            box = plan.boxes[key] = _Pieces(tuple(b - a for a, b in zip(held_lo, held_hi)) + channels, dtype)
            offset = tuple(n - a for n, a in zip(need_lo, held_lo))
            depth = self.store.meta.chunk_shape(level, key)[0]
            for column, (lo, hi) in enumerate(self._channel_boxes(need_lo, need_hi)):
                for index in reader.chunk_indices(level, key, lo, hi):
                    plan.wanted.append((level, key, index))
                    plan.places.append((box, lo, hi, offset, column))
                    plan.starts.append(max(lo[0], index[0] * depth) - lo[0] + offset[0])
        if by_rows:
            order = sorted(range(len(plan.wanted)), key=plan.starts.__getitem__)  # stable: key order within a row
            plan.wanted = [plan.wanted[i] for i in order]
            plan.places = [plan.places[i] for i in order]
            plan.starts = [plan.starts[i] for i in order]
        return plan

    def _fetch(self, plan: _Fetch, chunks: Iterator[NDArray[Any]], rows: float = math.inf
               ) -> Generator[None, None, None]:
        """Take ``plan``'s next chunks from ``chunks`` (which yields them in its order, the
        next ones fetched ahead) into its boxes, up to the first that starts at box row
        ``rows`` or below (all by default); yield after each chunk."""
        channels = self._channels is not None
        while plan.taken < len(plan.wanted) and plan.starts[plan.taken] < rows:
            (level, key, index), (box, lo, hi, offset, column) = plan.wanted[plan.taken], plan.places[plan.taken]
            data = next(chunks)
            dst, src = chunk_overlap(lo, hi, index, self.store.meta.chunk_shape(level, key), data.shape)
            where = tuple(slice(d.start + o, d.stop + o) for d, o in zip(dst, offset))
            box.add(where + ((slice(column, column + 1),) if channels else ()), data[src])
            plan.taken += 1
            self._done_units += 1
            yield None

    def _result(self, level: int, block: NDArray[Any]) -> LevelResult:
        stats = self.store.reader.stats
        target_lo, target_hi = self._boxes[level]
        work_lo, _ = self._held[level]
        block = block[tuple(slice(a - w, b - w) for a, b, w in zip(target_lo, target_hi, work_lo))]
        data = from_work_domain(block, self.store.plan)
        quantizer = self.store.meta.quantizer
        if quantizer is not None:  # lossy: indices (coarse levels: their averages) -> source values
            data = quantizer.dequantize(data)
            if level == 0:
                apply_exceptions(data, *self.store.exceptions(), self.store.shape, target_lo, self._channels)
        return LevelResult(level, data, target_lo, stats.bytes_fetched - self._fetched0,
                           stats.chunks_read - self._chunks0, time.perf_counter() - self._started,
                           self.store.level_info(level))

    def _run(self) -> Generator[LevelResult | None, None, None]:
        meta, reader = self.store.meta, self.store.reader
        plan = self._plan_fetch(meta.levels, (None,))
        yield from self._fetch(plan, reader.chunks(plan.wanted))  # alone: nothing competes with the preview
        approx = plan.boxes[None]
        block = approx.rows(0, approx.shape[0], fresh=True)  # the result's own array, not the cache's
        yield self._result(meta.levels, block)
        levels = range(meta.levels, self.request.level, -1)
        # The chunks by rows (the same order from a folder and a URL). From a remote store, one
        # stream of every finer level's chunks: the next ones are fetched (reader.fetch_threads
        # ahead) while the slabs that do not need them are reconstructed, and the next level's
        # while this one's last slabs are. From a folder, fetching is decoding, on the cores the
        # inverse cycles use: a level's chunks, then its slabs.
        plans = [self._plan_fetch(level, subband_keys(3), by_rows=True) for level in levels]
        stream = None if self.store.bytes.local else reader.chunks([w for p in plans for w in p.wanted])
        try:
            yield from self._refine(levels, plans, block, stream)
        finally:  # a stopped refinement waits for the fetches it started
            if stream is not None:
                stream.close()

    def _refine(self, levels: range, plans: list[_Fetch], block: NDArray[Any],
                stream: Generator[NDArray[Any], None, None] | None) -> Generator[LevelResult | None, None, None]:
        reader = self.store.reader
        for level, plan in zip(levels, plans):
            chunks = reader.chunks(plan.wanted) if stream is None else stream
            if stream is None:
                yield from self._fetch(plan, chunks)
            details = plan.boxes
            lo, hi = self._held[level]
            parent_shape = self.store.level_shape(level - 1)[:3]
            out_hi = tuple(min(2 * h, n) for h, n in zip(hi, parent_shape))
            out_lo = tuple(2 * l for l in lo)
            channels = block.shape[3:]
            parent = np.empty(tuple(b - a for a, b in zip(out_lo, out_hi)) + channels, block.dtype)
            for s, e in self._slabs(level):
                # the chunks of the box rows this slab reads (a parent row r reads detail row r // 2)
                yield from self._fetch(plan, chunks, (e - out_lo[0] + 1) // 2)
                self._undo_slab(level, block, details, s - out_lo[0], e - out_lo[0], parent)
                for box in details.values():  # rows behind the slab are needed no more
                    box.release((e - out_lo[0] + 1) // 2)
                self._done_units += 1
                yield None
            yield from self._fetch(plan, chunks)  # any below the last slab's rows: the stream stays in step
            want_lo, want_hi = self._held[level - 1]
            crop = tuple(slice(w - o, w - o + (b - w)) for w, b, o in zip(want_lo, want_hi, out_lo))
            block = parent[crop]
            yield self._result(level - 1, block)

    def _undo_slab(self, level: int, block: NDArray[Any], details: dict[str | None, _Pieces], s: int, e: int,
                   parent: NDArray[Any]) -> None:
        """Undo cycle ``level`` for the parent block's rows ``[s, e)`` (``s`` even), straight into
        ``parent``; split into even-aligned parts run side by side by the reader's threads."""
        threads = self.store.reader.threads
        step = 2 * -(-(e - s) // (2 * threads))  # rows per part, even
        parts = [(a, min(a + step, e)) for a in range(s, e, step)]
        if len(parts) == 1:
            self._undo_rows(level, block, details, s, e, parent)
            return
        undo = functools.partial(self._undo_rows, level, block, details, parent=parent)
        list(worker_pool(threads).map(lambda part: undo(*part), parts))

    def _undo_rows(self, level: int, block: NDArray[Any], details: dict[str | None, _Pieces], s: int, e: int,
                   parent: NDArray[Any]) -> None:
        a0 = s // 2
        a1 = a0 + (e - s + 1) // 2
        d1 = a0 + (e - s) // 2
        sub = {k: v.rows(a0, d1 if k[0] == "d" else a1) for k, v in details.items() if k is not None}
        lo = self._held[level][0]
        if self._predict:  # stored: detail - P, with P from this level's approximation
            sub = self._add_prediction(level, block, lo, a0, sub)
        inverse_cycle_block(block[a0:a1], sub, self.store.plan, (e - s,) + parent.shape[1:], out=parent[s:e])

    def _add_prediction(self, level: int, block: NDArray[Any], lo: tuple[int, ...], row: int,
                        residuals: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
        """The details of a slab: ``residuals`` (from block row ``row``) plus their
        prediction from ``block``, the level's approximation over the working box at ``lo``
        (rows one either side of the slab included), modulo the detail dtype's width."""
        meta = self.store.meta
        rows = max(0, row - 1), min(block.shape[0], row + max(len(v) for v in residuals.values()) + 1)
        approx, approx_lo = block[rows[0] : rows[1]], (lo[0] + rows[0],) + lo[1:]
        extent = self.store.level_shape(level)[:3]
        return {key: v + prediction(approx, approx_lo, key, (lo[0] + row,) + lo[1:], v.shape[:3],
                                    meta.brick >> level, extent, v.dtype) for key, v in residuals.items()}

    def close(self) -> None:
        """Stop here: wait for the chunks being fetched ahead and let them go (garbage
        collection does the same for a refinement dropped unfinished, later)."""
        self._work.close()
        self._finished = True

    def step(self) -> StepReport:
        """Do one unit of work (one chunk fetched, or one slab of one inverse cycle)."""
        if not self._finished:
            try:
                produced = next(self._work)
                if produced is not None:
                    self.current = produced
                    self._pending.append(produced)
            except StopIteration:
                self._finished = True
        level = None if self.current is None else self.current.level
        if level == self.request.level and not self._finished:
            self._finished = True
        stats = self.store.reader.stats
        return StepReport(self._finished, level, self._done_units, self._units, stats.bytes_fetched - self._fetched0)

    def __iter__(self) -> Iterator[LevelResult]:
        while True:
            if self._pending:
                yield self._pending.pop(0)
                continue
            if self._finished:
                return
            self.step()


class _Fetch:
    """The chunks of one level's boxes, in order (:meth:`Refinement._plan_fetch`): each
    chunk's id and where it goes (its box, the box's needed part, its offset in the box,
    its channel's column, its first row in the box)."""

    def __init__(self) -> None:
        self.boxes: dict[str | None, _Pieces] = {}
        self.wanted: list[ChunkId] = []
        self.places: list[tuple[_Pieces, tuple[int, ...], tuple[int, ...], tuple[int, ...], int]] = []
        self.starts: list[int] = []  # the first box row each chunk fills
        self.taken = 0  # chunks placed so far


class _Pieces:
    """A box of one array at one level as the chunks that cover it, not assembled: an
    inverse slab copies out only its rows (or takes a chunk's own rows where one chunk
    spans them), and the chunks behind the last slab are let go."""

    def __init__(self, shape: tuple[int, ...], dtype: np.dtype[Any]) -> None:
        self.shape = shape
        self.dtype = dtype
        self._parts: list[tuple[tuple[slice, ...], NDArray[Any]]] = []  # (where in the box, the chunk's part)
        self._covered = 0

    def add(self, where: tuple[slice, ...], part: NDArray[Any]) -> None:
        self._parts.append((where, part))
        self._covered += part.size

    def rows(self, a: int, b: int, *, fresh: bool = False) -> NDArray[Any]:
        """Rows ``[a, b)`` along z, all else whole; a view of a (read-only) chunk where one
        chunk spans them, unless ``fresh``; zeros where no chunk is."""
        for where, part in self._parts:
            if (where[0].start <= a and b <= where[0].stop and part.dtype == self.dtype
                    and all(w.start == 0 and w.stop == n for w, n in zip(where[1:], self.shape[1:]))):
                view = part[a - where[0].start : b - where[0].start]
                return view.copy() if fresh else view
        whole = self._covered == math.prod(self.shape)
        out = (np.empty if whole else np.zeros)((b - a,) + self.shape[1:], self.dtype)
        for where, part in self._parts:
            top, bottom = max(a, where[0].start), min(b, where[0].stop)
            if top < bottom:
                out[(slice(top - a, bottom - a),) + where[1:]] = part[top - where[0].start : bottom - where[0].start]
        return out

    def release(self, row: int) -> None:
        """Let go of the chunks that end at or before ``row``."""
        self._parts = [(where, part) for where, part in self._parts if where[0].stop > row]

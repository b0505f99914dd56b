"""The progressive reader: open a store, ask for what a scene needs, refine coarse to fine.

A :class:`Request` names a region of interest (full-resolution voxels), channels and a
target level. :class:`Refinement` fetches the coarsest approximation of the region,
then each level's detail chunks, and undoes one cycle at a time on the region's block
only, reusing the previous level. ``step()`` does one bounded unit of work (one chunk,
or one slab of one inverse cycle) so that a UI timer can drive it; iterating yields a
:class:`LevelResult` per level. Stopping at any point leaves the reader consistent.
"""


from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Generator, Iterator, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError, LevelError
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import ChunkReader, read_group_meta
from haarvol.store.exceptions import apply_exceptions, read_exceptions
from haarvol.store.meta import LevelInfo, StoreMeta
from haarvol.stream.lod import CameraView, box_at_level, level_for_budget, level_for_camera
from haarvol.stream.requests import LevelResult, Request, StepReport
from haarvol.transform.haar import from_work_domain, inverse_cycle_block
from haarvol.transform.plan import subband_keys
from haarvol.transform.prediction import prediction, predicts
from haarvol.volume.geometry import Geometry

_SLAB_VOXELS = 1 << 21  # voxels of output per inverse step: a few MB, tens of milliseconds

Box = tuple[tuple[int, ...], tuple[int, ...]]  # a block's corners: [lo, hi) along each axis


class HaarStore:
    """A haarvol store opened for reading (a folder, ``file://``, ``http(s)://``, ``s3://``)."""

    def __init__(self, url: str, *, cache_bytes: int = 256 << 20, retries: int = 3, timeout: float = 10.0) -> None:
        self.url = str(url)
        self.bytes = open_byte_store(self.url, retries=retries, timeout=timeout)
        self.meta: StoreMeta = read_group_meta(self.bytes)
        if not self.meta.complete:
            raise FormatError(f"{self.url}/zarr.json: field complete is false: the store is incomplete "
                              "(its encode did not finish)")
        self.reader = ChunkReader(self.bytes, self.meta, cache_bytes=cache_bytes)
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


def open_store(url: str, *, cache_bytes: int = 256 << 20, retries: int = 3, timeout: float = 10.0) -> HaarStore:
    """Open a store; metadata is read now, voxels only when refined. A remote fetch is
    retried ``retries`` times after a transient failure; ``timeout`` (seconds) bounds
    connecting and each read."""
    return HaarStore(str(url), cache_bytes=cache_bytes, retries=retries, timeout=timeout)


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

    def _fetch(self, level: int, key: str | None) -> Generator[None, None, NDArray[Any]]:
        """Yield after each chunk fetched; return the assembled box (of the held block;
        details outside the needed box are 0)."""
        reader = self.store.reader
        parts: list[NDArray[Any]] = []
        boxes = self._held if key is None else self._needed
        for lo, hi in self._channel_boxes(*self._box_parts(level, key, boxes)):
            steps = reader.read_box_steps(level, key, lo, hi)
            while True:
                try:
                    next(steps)
                except StopIteration as done:
                    parts.append(done.value)
                    break
                self._done_units += 1
                yield None
        data = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)
        if boxes is self._held:
            return data
        (lo, hi), (need_lo, _) = self._box_parts(level, key), self._box_parts(level, key, boxes)
        held = np.zeros(tuple(b - a for a, b in zip(lo, hi)) + data.shape[3:], data.dtype)
        held[tuple(slice(n - a, n - a + m) for n, a, m in zip(need_lo, lo, data.shape))] = data
        return held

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
        meta = self.store.meta
        block = yield from self._fetch(meta.levels, None)
        yield self._result(meta.levels, block)
        for level in range(meta.levels, self.request.level, -1):
            details: dict[str, NDArray[Any]] = {}
            for key in subband_keys(3):
                details[key] = yield from self._fetch(level, key)
            lo, hi = self._held[level]
            parent_shape = self.store.level_shape(level - 1)[:3]
            out_hi = tuple(min(2 * h, n) for h, n in zip(hi, parent_shape))
            out_lo = tuple(2 * l for l in lo)
            channels = block.shape[3:]
            parent = np.empty(tuple(b - a for a, b in zip(out_lo, out_hi)) + channels, block.dtype)
            for s, e in self._slabs(level):
                a0 = (s - out_lo[0]) // 2
                a1 = a0 + (e - s + 1) // 2
                d1 = a0 + (e - s) // 2
                sub = {k: v[a0 : (d1 if k[0] == "d" else a1)] for k, v in details.items()}
                if self._predict:  # stored: detail - P, with P from this level's approximation
                    sub = self._add_prediction(level, block, lo, a0, sub)
                shape = (e - s,) + parent.shape[1:]
                parent[s - out_lo[0] : e - out_lo[0]] = inverse_cycle_block(block[a0:a1], sub, self.store.plan, shape)
                self._done_units += 1
                yield None
            want_lo, want_hi = self._held[level - 1]
            crop = tuple(slice(w - o, w - o + (b - w)) for w, b, o in zip(want_lo, want_hi, out_lo))
            block = parent[crop]
            yield self._result(level - 1, block)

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

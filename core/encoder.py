"""The brick encoder: source -> Haar store, out-of-core, serially or on Dask.

With ``L`` levels the transform is local to ``2**L``-aligned blocks, so the volume is cut
into bricks of ``S = 2**L * m`` voxels per axis; each brick is transformed on its own
(bit-identical to the whole-volume transform) and its share of every fine level is
exactly one chunk, written by whoever encoded the brick. Levels whose share per brick
would be smaller than :data:`MIN_FINE_CHUNK` are "coarse": bricks return those
(small) coefficients and the coordinator writes them, so no two writers ever touch
one chunk. The error of every level against the full-resolution data is summed per
brick, in brick order, so serial and distributed runs write identical stores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .errors import InvalidInputError, MissingDependencyError
from .haar import decompose, inverse
from .metrics import ErrorSums, level_error_sums
from .paged import default_budget
from .plan import MODES, max_levels, plan, subband_keys
from .store import ATTRIBUTE, LevelInfo, StoreCodec, StoreMeta, array_path, zigzag

__all__ = ["encode", "default_levels", "choose_brick", "EncodeJob", "brick_boxes", "MIN_FINE_CHUNK"]

MIN_FINE_CHUNK = 16
COARSE_CHUNK = 64
PREVIEW_EDGE = 32


def default_levels(shape: Sequence[int]) -> int:
    """Cycles until the coarsest level is at most :data:`PREVIEW_EDGE` voxels per axis."""
    longest = max(shape[:3])
    return min(max_levels(shape[:3]), max(0, math.ceil(math.log2(longest / PREVIEW_EDGE)))) if longest > 1 else 0


def choose_brick(levels: int, voxel_bytes: int, budget: int, chunk: int | None = None) -> int:
    """Brick edge ``S`` (a multiple of ``2**levels``) whose working set fits ``budget``.

    A brick's working set is about 8 times its bytes (data, coefficients at up to 8
    bytes per voxel for 32-bit data, the expanded approximations for the error figures);
    the source's page cache takes another quarter of the budget. ``chunk``, the level-1
    chunk edge, fixes ``S = 2 * chunk``.
    """
    bricks_budget = budget - budget // 4
    unit = 1 << levels
    if chunk is not None:
        brick = 2 * chunk
        if chunk < 1 or brick % unit:
            raise InvalidInputError(f"--chunk {chunk}: the level-1 chunk must be a multiple of 2**(levels-1) = "
                                    f"{unit // 2 or 1} for {levels} levels")
    else:
        brick = max(unit, 64)
        while brick * 2 <= 256 and (brick * 2) ** 3 * voxel_bytes * 8 <= bricks_budget:
            brick *= 2
    needed = brick**3 * voxel_bytes * 8
    if needed > bricks_budget:
        raise InvalidInputError(
            f"{levels} levels need bricks of {brick}^3 voxels, about {needed / 2**20:.0f} MiB of working memory; "
            f"the memory budget is {budget / 2**20:.0f} MiB: raise --memory-budget or lower --levels"
        )
    return brick


def brick_boxes(spatial: Sequence[int], brick: int) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """The bricks' ``(lo, hi)`` spatial boxes in C order."""
    ranges = [range(0, n, brick) for n in spatial]
    boxes = []
    for z in ranges[0]:
        for y in ranges[1]:
            for x in ranges[2]:
                lo = (z, y, x)
                boxes.append((lo, tuple(min(a + brick, n) for a, n in zip(lo, spatial))))
    return boxes


@dataclass(frozen=True)
class EncodeJob:
    """What every brick task needs: picklable, so it travels to Dask workers."""

    source: str
    store: str
    meta: StoreMeta
    fine: tuple[bool, ...]  # per level 1..L, then the approximation: written by bricks?
    budget: int


@dataclass
class BrickResult:
    lo: tuple[int, ...]
    coarse: dict[tuple[int, str | None], np.ndarray] = field(default_factory=dict)
    partials: list[ErrorSums] = field(default_factory=list)  # per level 0..L


def encode_bricks(job: EncodeJob, boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]]) -> list[BrickResult]:
    """Encode ``boxes`` of ``job.source``: write their fine chunks, return the rest."""
    import zarr

    from .io.registry import open_source

    meta = job.meta
    source = open_source(job.source, budget=job.budget // 4)
    arrays: dict[str, Any] = {}

    def array(level: int, key: str | None) -> Any:
        path = array_path(level, key)
        if path not in arrays:
            arrays[path] = zarr.open_array(job.store, path=path, mode="r+")
        return arrays[path]

    results = []
    channel_axis = -1 if meta.channels > 1 else None
    try:
        # every chunk is written, all-zero ones too: a missing chunk must mean damage
        with zarr.config.set({"array.write_empty_chunks": True}):
            for lo, hi in boxes:
                data = source.read_box(lo, hi)
                p = plan(data.shape, meta.levels, meta.dtype, mode=meta.mode, channel_axis=channel_axis,
                         allow_excess=True)
                dec = decompose(data, p)
                result = BrickResult(lo)
                pieces: list[tuple[int, str | None, np.ndarray]] = [(meta.levels, None, dec.approx)]
                for level, bands in enumerate(dec.details, start=1):
                    pieces += [(level, key, band) for key, band in bands.items()]
                for level, key, band in pieces:
                    stored = band if key is None or not meta.codec.zigzag or meta.mode != "lossless" else zigzag(band)
                    fine = job.fine[-1] if key is None else job.fine[level - 1]
                    if not fine:
                        result.coarse[(level, key)] = np.ascontiguousarray(stored)
                    elif band.size:
                        start = [a >> level for a in lo]
                        region = tuple(slice(s, s + n) for s, n in zip(start, band.shape[:3]))
                        array(level, key)[region] = stored
                result.partials = [level_error_sums(data, inverse(dec, level), level)
                                   for level in range(meta.levels + 1)]
                results.append(result)
    finally:
        source.close()
    return results


def _stored_bytes(store: str, prefix: str) -> int:
    if "://" in store and not store.startswith("file://"):
        import fsspec

        fs, root = fsspec.core.url_to_fs(store)
        return int(fs.du(f"{root}/{prefix}", total=True)) if fs.exists(f"{root}/{prefix}") else 0
    root = Path(store.removeprefix("file://")) / prefix
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file() and f.name != "zarr.json")


def encode(
    source: str | Path,
    store: str | Path,
    *,
    levels: int | None = None,
    mode: str = "lossless",
    chunk: int | None = None,
    budget: int | None = None,
    codec: StoreCodec = StoreCodec(),
    workers: int | None = None,
    scheduler: str | None = None,
    overwrite: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> StoreMeta:
    """Encode ``source`` (any path :func:`haarvol.io.open_volume` reads) into a store.

    Serial by default; ``workers=N`` starts a local Dask cluster of N processes on
    127.0.0.1, ``scheduler=ADDRESS`` uses a running one (every worker must reach the
    source and the store: a shared filesystem or an fsspec URL such as ``s3://``).
    """
    import zarr

    from .io.registry import open_source

    if mode not in MODES:
        raise InvalidInputError(f"mode must be one of {MODES}, got {mode!r}")
    budget = budget or default_budget()
    store = str(store)
    src = open_source(source, budget=budget // 4)
    try:
        shape, dtype, channels, spacing = tuple(src.shape), np.dtype(src.dtype), src.channels, tuple(src.spacing)
    finally:
        src.close()
    spatial = shape[:3]
    levels = default_levels(spatial) if levels is None else levels
    full = plan(shape, levels, dtype, mode=mode, channel_axis=-1 if channels > 1 else None)
    voxel_bytes = dtype.itemsize * channels
    brick = choose_brick(levels, voxel_bytes, budget, chunk)
    channel_chunk = (1,) if channels > 1 else ()
    fine = tuple((brick >> k) >= MIN_FINE_CHUNK for k in range(1, levels + 1)) + ((brick >> levels) >= MIN_FINE_CHUNK,)
    chunks = []
    for k in list(range(1, levels + 1)) + [levels]:
        level_shape = full.approx_shape(k)[:3]
        edge = brick >> k
        chunks.append(tuple(edge if edge >= MIN_FINE_CHUNK else max(1, min(COARSE_CHUNK, n)) for n in level_shape)
                      + channel_chunk)
    meta = StoreMeta(shape, dtype, channels, spacing, levels, mode, full.approx_dtype, full.detail_dtype, codec,
                     brick, tuple(chunks), source=str(source))

    if not overwrite and _exists(store):
        raise InvalidInputError(f"{store}: already exists; pass overwrite=True (--overwrite) to replace it")
    group = zarr.open_group(store, mode="w")
    group.attrs[ATTRIBUTE] = meta.to_attrs()
    for level, key in [(levels, None)] + [(k, key) for k in range(1, levels + 1) for key in subband_keys(3)]:
        stored = meta.stored_dtype(key)
        shape_k = full.approx_shape(level) if key is None else full.subband_shapes(level)[key]
        group.create_array(
            array_path(level, key), shape=shape_k, dtype=stored, chunks=meta.chunk_shape(level, key),
            compressors=codec.zarr_compressors(stored.itemsize), fill_value=0,
            attributes={"zigzag": key is not None and stored.kind == "u"},
        )
    job = EncodeJob(str(source), store, meta, fine, budget)
    boxes = brick_boxes(spatial, brick)
    results = _run(job, boxes, workers, scheduler, progress)
    with zarr.config.set({"array.write_empty_chunks": True}):
        _write_coarse(group, meta, fine, results)
    info = _level_info(meta, full, results, store)
    final = replace(meta, level_info=info, complete=True)
    group.attrs[ATTRIBUTE] = final.to_attrs()
    return final


def _exists(store: str) -> bool:
    if "://" in store and not store.startswith("file://"):
        import fsspec

        fs, root = fsspec.core.url_to_fs(store)
        return fs.exists(root)
    return Path(store.removeprefix("file://")).exists()


def _run(job: EncodeJob, boxes: list, workers: int | None, scheduler: str | None,
         progress: Callable[[int, int], None] | None) -> list[BrickResult]:
    if workers is None and scheduler is None:
        results = []
        for done, box in enumerate(boxes, start=1):
            results += encode_bricks(job, [box])
            if progress:
                progress(done, len(boxes))
        return results
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise MissingDependencyError("distributed encoding needs dask.distributed; pip install haarvol[dask]") from None
    groups = [boxes[i : i + 4] for i in range(0, len(boxes), 4)]
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    client = Client(scheduler or cluster)
    try:
        futures = client.map(encode_bricks, [job] * len(groups), groups, pure=False)
        order = {f.key: i for i, f in enumerate(futures)}
        collected: list[list[BrickResult] | None] = [None] * len(groups)
        for done, future in enumerate(as_completed(futures), start=1):
            collected[order[future.key]] = future.result()
            if progress:
                progress(done, len(groups))
        return [r for group in collected for r in group or []]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _write_coarse(group: Any, meta: StoreMeta, fine: tuple[bool, ...], results: list[BrickResult]) -> None:
    keys = [(meta.levels, None)] + [(k, key) for k in range(1, meta.levels + 1) for key in subband_keys(3)]
    for level, key in keys:
        if (fine[-1] if key is None else fine[level - 1]):
            continue
        target = group[array_path(level, key)]
        whole = np.zeros(target.shape, target.dtype)
        for result in results:
            band = result.coarse[(level, key)]
            start = [a >> level for a in result.lo]
            whole[tuple(slice(s, s + n) for s, n in zip(start, band.shape[:3]))] = band
        target[...] = whole


def _level_info(meta: StoreMeta, full: Any, results: list[BrickResult], store: str) -> tuple[LevelInfo, ...]:
    info = []
    for level in range(meta.levels, -1, -1):
        sums = ErrorSums()
        for result in results:  # in brick order, whatever order the bricks ran in
            sums.merge(result.partials[level])
        stats = sums.stats()
        prefix = "approx" if level == meta.levels else f"levels/{level + 1}"
        info.append(LevelInfo(level, full.approx_shape(level), _stored_bytes(store, prefix), stats.max_abs,
                              stats.rmse, stats.psnr))
    return tuple(info)

"""The brick encoder: source -> Haar store, out-of-core, serially or on Dask.

With ``L`` levels the transform is local to ``2**L``-aligned blocks, so the volume is cut
into bricks of ``S = 2**L * m`` voxels per axis; each brick is transformed on its own
(bit-identical to the whole-volume transform) and its share of every fine level is
exactly one chunk, written by whoever encoded the brick. Levels whose share per brick
would be smaller than :data:`MIN_FINE_CHUNK` are "coarse": bricks return those
(small) coefficients and the coordinator writes them, so no two writers ever touch
one chunk. The error of every level against the full-resolution data and the value
statistics (:mod:`haarvol.volume.stats`, recorded with the modality they and the source's
hint suggest) are gathered per brick and merged in brick order, so serial and distributed
runs write identical stores.

Crash safety (``docs/FORMAT.md``, "Interrupted encodes"): the store appears atomically
with ``complete=false``; every finished brick is recorded in a journal inside the store
(:data:`JOURNAL`) after its chunks are synced; ``resume=True`` encodes only the bricks the
journal lacks. The root ``zarr.json`` saying ``complete=true``, written last through a
temporary name, is the commit point: no reader sees a level before all chunks are written.
"""


from __future__ import annotations

import errno
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from haarvol.codecs.base import Codec, ValueTransform
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.quantize import Quantizer
from haarvol.encoder.bricks import encode_bricks, write_array
from haarvol.encoder.job import BrickResult, EncodeJob
from haarvol.encoder.journal import prepare_resume
from haarvol.encoder.layout import (
    COARSE_CHUNK,
    JOURNAL,
    MIN_FINE_CHUNK,
    brick_boxes,
    brick_chunk_keys,
    bricks_in_flight,
    choose_brick,
    coarse_arrays,
    default_levels,
)
from haarvol.encoder.skeleton import array_document, create_skeleton, group_document, refuse_replacing
from haarvol.errors import DiskFullError, HaarvolError, InvalidInputError, MissingDependencyError
from haarvol.metrics import ErrorSums
from haarvol.store.bytes import ByteStore, open_byte_store
from haarvol.store.chunks import default_threads
from haarvol.store.exceptions import EXCEPTION_CHUNK, EXCEPTIONS_PATH
from haarvol.store.manifest import seal
from haarvol.store.meta import NARROW_DETAILS_VERSION, LevelInfo, StoreMeta, array_path
from haarvol.transform.plan import MODES, Mode, Plan, narrows, plan
from haarvol.transform.prediction import predicts
from haarvol.volume.geometry import geometry_of
from haarvol.volume.paged import default_budget
from haarvol.volume.source import VolumeSource
from haarvol.volume.stats import ValueStats, ValueStatsAccumulator, guess_modality


def encode(
    source: str | Path,
    store: str | Path,
    *,
    levels: int | None = None,
    mode: Mode = "lossless",
    chunk: int | None = None,
    budget: int | None = None,
    codec: Codec = StoreCodec(),
    workers: int | None = None,
    scheduler: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    max_error: float | None = None,
    reader_options: Mapping[str, str | int] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> StoreMeta:
    """Encode ``source`` (any path :func:`haarvol.io.open_volume` reads) into a store.

    Serial by default; ``workers=N`` starts a local Dask cluster of N processes on
    127.0.0.1, ``scheduler=ADDRESS`` uses a running one (every worker must reach the
    source and the store: a shared filesystem or an fsspec URL such as ``s3://``).
    ``resume=True`` finishes an interrupted encode of the same source and options
    (a fresh encode where there is no store): the bricks its journal records are kept,
    the rest are encoded, and the store is byte-identical to an uninterrupted run.
    ``max_error=E`` (> 0) stores values quantised so that every voxel of the
    reconstruction is within ``E`` of the source (:mod:`haarvol.codecs.quantize`); levels still
    stream coarse to fine. ``E`` below the source's resolution (< 1 for integers) is lossless.
    ``reader_options`` (``{"series": "3"}``) go to the source's reader, as
    :func:`haarvol.io.open_source` takes them, and are recorded with the source.
    """
    from haarvol.io.sources.formats import open_source

    if mode not in MODES:
        raise InvalidInputError(f"mode must be one of {MODES}, got {mode!r}")
    budget = budget or default_budget()
    store = str(store)
    options = tuple(sorted((reader_options or {}).items()))
    # opened once for the whole in-process encode (a .nii.gz inflates its stream to index it
    # on every open, and the range pass leaves its pages cached for the bricks)
    src = open_source(source, budget=budget // 4, **dict(options))
    try:
        return _encode_source(src, str(source), store, options, budget, levels=levels, mode=mode, chunk=chunk,
                              codec=codec, workers=workers, scheduler=scheduler, overwrite=overwrite,
                              resume=resume, max_error=max_error, progress=progress)
    finally:
        src.close()


def _encode_source(src: VolumeSource, source: str, store: str, options: tuple[tuple[str, str | int], ...],
                   budget: int, *, levels: int | None, mode: Mode, chunk: int | None, codec: Codec,
                   workers: int | None, scheduler: str | None, overwrite: bool, resume: bool,
                   max_error: float | None, progress: Callable[[int, int], None] | None) -> StoreMeta:
    """:func:`encode` of the opened source ``src`` (at path ``source``)."""
    shape, dtype, channels, spacing = tuple(src.shape), np.dtype(src.dtype), src.channels, src.spacing
    geometry = geometry_of(src)
    hint: str | None = getattr(src, "modality_hint", None)  # optional: DICOM and NIfTI sources give one
    quantizer: ValueTransform | None = None  # the lossy mode's map of values to the indices coded
    if max_error is not None:
        quantizer = _quantizer(src, dtype, max_error, budget)
    if quantizer is not None and mode != "lossless":
        raise InvalidInputError(f"max_error needs mode 'lossless' (the transform of the indices), not {mode!r}")
    span = None if quantizer is not None else _detail_span(src, dtype, mode, codec, budget)
    spatial = shape[:3]
    levels = default_levels(spatial) if levels is None else levels
    full = plan(shape, levels, dtype if quantizer is None else quantizer.index_dtype, mode=mode,
                channel_axis=-1 if channels > 1 else None, span=span)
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
    try:
        meta = StoreMeta(shape, dtype, channels, spacing, levels, mode, full.approx_dtype, full.detail_dtype, codec,
                         brick, tuple(chunks), quantizer=quantizer, geometry=geometry, detail_span=span,
                         format_version=1 if span is None else NARROW_DETAILS_VERSION,
                         source=str(source) + "".join(f" ({name}={value})" for name, value in options))
    except InvalidInputError as exc:  # what the source says breaks a rule of the format (a spacing <= 0...)
        raise InvalidInputError(f"{source}: {exc}") from None

    files = open_byte_store(store)
    boxes = brick_boxes(spatial, brick)
    job = EncodeJob(str(source), store, meta, fine, budget, options)
    if workers is not None or scheduler is not None:
        _require_dask()  # before anything is written: a missing backend leaves no store behind
    created = not (resume and files.exists())
    try:  # every write of the encode: a full disk is one DiskFullError
        if not created:
            done = prepare_resume(files, job, boxes)
        else:
            if files.exists():
                refuse_replacing(files, overwrite)
            create_skeleton(files, meta, full)
            done = {}
        try:
            fresh = _run(job, src, [box for box in boxes if box[0] not in done], workers, scheduler, progress)
        except BaseException:
            if created and files.is_empty(f"{JOURNAL}/bricks"):  # nothing to resume: leave nothing behind
                files.remove_tree("")
            raise
        done.update((result.lo, result) for result in fresh)
        results = [done[lo] for lo, _ in boxes]  # brick order, however the bricks ran
        _write_coarse(files, meta, full, fine, results)
        if quantizer is not None:
            quantizer = _write_exceptions(files, meta, results)
        values = _value_stats(results)
        final = replace(meta, quantizer=quantizer, level_info=_level_info(meta, full, results, files), complete=True,
                        values=values, modality=guess_modality(hint, values))
        files.sync_under([f"{array_path(level, key)}/c" for level, key in coarse_arrays(meta, fine)])
        # the journal goes first: a kill from here to the commit leaves an incomplete store
        # whose resume encodes every brick again (still right, only slower), never a
        # complete store with a journal in it
        files.remove_tree(JOURNAL)
        final = seal(files, final)
        files.put("zarr.json", group_document(final))  # the commit point
        return final
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or isinstance(exc, HaarvolError):
            raise
        raise _disk_full(files, meta, fine, boxes, exc) from exc


def _disk_full(files: ByteStore, meta: StoreMeta, fine: tuple[bool, ...],
               boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]], exc: OSError) -> DiskFullError:
    """The error of an encode that found the disk full: the store, the space it still
    needs, the space free there, and that ``--resume`` finishes it. The need is estimated
    from the bricks' chunks still missing at the mean size of those in the store (which
    bricks finished is not the measure: chunks run ahead of the journal), or is the
    source's raw size where the store holds none (a remote store: not counted)."""
    expected = sum(len(brick_chunk_keys(meta, fine, lo, hi)) for lo, hi in boxes)
    count = size = 0
    if files.local:
        for folder, subfolders, names in os.walk(files.root):
            subfolders[:] = [name for name in subfolders if name != JOURNAL]
            for name in names:
                if name != "zarr.json" and not name.endswith(".partial"):
                    count += 1
                    size += os.path.getsize(os.path.join(folder, name))
    if count:
        needed = max(64 << 10, round(size / count * (expected - count)))
        how = (f"an estimate: {max(0, expected - count)} of the bricks' {expected} chunks are missing, the {count} "
               f"written average {size / count:,.0f} bytes; at least 64 KiB")
    else:
        needed = math.prod(meta.shape) * meta.dtype.itemsize
        how = "the source's raw size, an upper bound for a lossless store: no chunk is written yet"
    free = ""
    if files.local:
        where = Path(files.root).absolute()
        while not where.exists() and where != where.parent:
            where = where.parent
        try:
            free = f"; {shutil.disk_usage(where).free:,} bytes are free there"
        except OSError:
            pass
    error = DiskFullError(f"{files.url}: the disk is full ({exc.strerror or exc}): the store needs about "
                          f"{needed:,} bytes more ({how}){free}; the chunks written are kept: free space and run "
                          "the same command with --resume to finish the store")
    error.errno = exc.errno  # still ENOSPC or EDQUOT to a caller that tests it
    return error


def _source_range(src: VolumeSource, budget: int) -> tuple[float, float]:
    """The least and greatest value of the source over all channels: one extra read of it,
    in file order (``haarvol.volume.ops.value_range``)."""
    from haarvol.volume.ops import value_range

    found = value_range(src, budget=budget // 4)
    return min(found.minimum), max(found.maximum)


def _quantizer(src: VolumeSource, dtype: np.dtype[Any], max_error: float, budget: int) -> Quantizer | None:
    """The lossy mode's quantiser (``None``: lossless), its index dtype the narrowest for
    the source's value range, which costs one extra read of the source."""
    if Quantizer.for_source(dtype, max_error) is None:  # checks max_error first; below the resolution
        return None
    return Quantizer.for_source(dtype, max_error, _source_range(src, budget))


def _detail_span(src: VolumeSource, dtype: np.dtype[Any], mode: Mode, codec: Codec, budget: int) -> int | None:
    """The source's value span where it narrows the detail dtype (a 12-bit CT in int16:
    half the coefficient bytes to compress and to decompress), else None. Costs one extra
    read of a 16- or 32-bit integer source; never for a codec that predicts details (its
    residuals are not bounded by the span)."""
    n_axes = 3
    if predicts(codec.predict, mode) or not narrows(dtype, mode, n_axes, 0):
        return None
    low, high = _source_range(src, budget)
    span = int(high) - int(low)
    return span if narrows(dtype, mode, n_axes, span) else None


def _run(job: EncodeJob, src: VolumeSource, boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]],
         workers: int | None,
         scheduler: str | None, progress: Callable[[int, int], None] | None) -> list[BrickResult]:
    if not boxes:  # a resume whose journal holds every brick
        return []
    if workers is None and scheduler is None:
        finished = 0

        def journalled(result: BrickResult) -> None:
            nonlocal finished
            finished += 1
            if progress:
                progress(finished, len(boxes))
        in_flight = bricks_in_flight(job.meta.brick, job.meta.dtype.itemsize * job.meta.channels, job.budget,
                                     default_threads())
        return encode_bricks(job, boxes, journalled, in_flight, source=src)
    _require_dask()
    from dask.distributed import Client, LocalCluster, as_completed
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


def _require_dask() -> None:
    try:
        import dask.distributed  # noqa: F401 - only whether it imports
    except ImportError:
        raise MissingDependencyError("distributed encoding (--workers, --scheduler) needs dask.distributed; "
                                     "pip install haarvol[dask]") from None


def _write_coarse(files: ByteStore, meta: StoreMeta, full: Plan, fine: tuple[bool, ...], results: list[BrickResult]
                  ) -> None:
    for level, key in coarse_arrays(meta, fine):
        shape = full.approx_shape(level) if key is None else full.subband_shapes(level)[key]
        whole = np.zeros(shape, meta.stored_dtype(key))
        for result in results:
            band = result.coarse[(level, key)]
            start = [a >> level for a in result.lo]
            whole[tuple(slice(s, s + n) for s, n in zip(start, band.shape[:3]))] = band
        write_array(files, meta.codec, array_path(level, key), whole, meta.chunk_shape(level, key))


def _level_info(meta: StoreMeta, full: Plan, results: list[BrickResult], files: ByteStore) -> tuple[LevelInfo, ...]:
    info = []
    for level in range(meta.levels, -1, -1):
        sums = ErrorSums()
        for result in results:  # in brick order, whatever order the bricks ran in
            sums.merge(result.partials[level])
        stats = sums.stats()
        prefix = "approx" if level == meta.levels else f"levels/{level + 1}"
        info.append(LevelInfo(level, full.approx_shape(level), files.stored_bytes(prefix), stats.max_abs,
                              stats.rmse, stats.psnr))
    return tuple(info)


def _value_stats(results: list[BrickResult]) -> ValueStats:
    """The bricks' value statistics merged in brick order (a sampled dtype's sample
    depends on the order once decimated: serial and distributed runs agree)."""
    merged: ValueStatsAccumulator | None = None
    for result in results:
        assert result.values is not None  # set by every brick task and by every journal entry kept
        if merged is None:
            merged = ValueStatsAccumulator(result.values.dtype)
        merged.merge(result.values)
    assert merged is not None  # a volume has at least one brick
    return merged.result()


def _write_exceptions(files: ByteStore, meta: StoreMeta, results: list[BrickResult]) -> ValueTransform:
    """Write a lossy store's exceptions, sorted by position, as the array ``exceptions``;
    return the quantiser recording their count."""
    table = np.concatenate([result.exceptions for result in results], axis=1)
    table = table[:, np.argsort(table[0], kind="stable")]
    count = table.shape[1]
    if count:
        chunks = (2, min(EXCEPTION_CHUNK, count))
        files.remove_tree(EXCEPTIONS_PATH)  # what a killed run left
        files.put(f"{EXCEPTIONS_PATH}/zarr.json", array_document(table.shape, table.dtype, chunks, meta.codec,
                                                                  {"zigzag": False}), durable=False)
        write_array(files, meta.codec, EXCEPTIONS_PATH, table, chunks)
        files.sync_under([EXCEPTIONS_PATH])
    assert meta.quantizer is not None
    return meta.quantizer.with_exceptions(count)

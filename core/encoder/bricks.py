"""The brick task: transform bricks of the source, write their fine chunks and journal
entries, return their coarse coefficients and error sums (serially or on a Dask worker)."""

from __future__ import annotations

import itertools
import math
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ThreadPoolExecutor, wait
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import Codec, ValueTransform, zigzag, zigzag_as
from haarvol.encoder.job import BrickResult, EncodeJob
from haarvol.encoder.journal import journal_key, pack_brick
from haarvol.encoder.layout import brick_chunk_keys, chunk_key
from haarvol.errors import HaarvolWarning
from haarvol.metrics import levels_error_sums
from haarvol.store.bytes import ByteStore, open_byte_store
from haarvol.store.checksum import crc32c
from haarvol.store.chunks import default_threads, worker_pool
from haarvol.store.exceptions import volume_positions
from haarvol.store.manifest import chunk_key as array_chunk_key
from haarvol.store.meta import StoreMeta
from haarvol.transform.haar import decompose, inverse, to_work_domain
from haarvol.transform.plan import plan
from haarvol.transform.prediction import prediction, predicts
from haarvol.volume.source import VolumeSource, read_box_into
from haarvol.volume.stats import ValueStatsAccumulator


def reopen_source(source: str, budget: int, options: tuple[tuple[str, str | int], ...]) -> VolumeSource:
    """The encode's source opened again (per brick group, on any worker) without the
    warnings its first open already gave the user (skipped localizers, a doubtful order):
    they would repeat once per brick."""
    from haarvol.io.sources.formats import open_source

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", HaarvolWarning)
        return open_source(source, budget=budget, **dict(options))


def encode_bricks(job: EncodeJob, boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]],
                  done: Callable[[BrickResult], None] | None = None, in_flight: int = 1,
                  source: VolumeSource | None = None) -> list[BrickResult]:
    """Encode ``boxes`` of ``job.source``: write their fine chunks, return the rest;
    ``done(result)`` after each brick's journal entry. ``source``: the source already open
    in this process (left open), else it is opened here (on a Dask worker).

    Up to ``in_flight`` bricks are transformed at once on threads (the transform, the
    figures pass and the histogram release the GIL), each read here in brick order; their
    chunks are compressed and written on the process's worker threads (codecs release the
    GIL too). Bricks are journalled and returned in brick order once their chunks are
    synced, so the store does not depend on ``in_flight``."""
    files = open_byte_store(job.store)
    opened = source is None
    if source is None:
        source = reopen_source(job.source, job.budget // 4, job.reader_options)
    pool = worker_pool(default_threads())
    in_flight = max(1, in_flight)
    bricks = ThreadPoolExecutor(in_flight, thread_name_prefix="haarvol-brick")
    results = []
    running: deque[tuple[Future[tuple[BrickResult, list[Future[None]]]], tuple[int, ...]]] = deque()
    # the voxels of bricks being transformed: each buffer is read into again once its
    # brick's transform is done (nothing of a brick's result refers to its voxels)
    buffers: dict[Future[tuple[BrickResult, list[Future[None]]]], NDArray[Any]] = {}
    spare: list[NDArray[Any]] = []
    capacity = math.prod(min(job.meta.brick, n) for n in source.shape[:3]) * math.prod(source.shape[3:])
    try:
        for lo, hi in boxes:
            # at most in_flight bricks transforming, and one more whose chunks are still being written
            while len(running) > in_flight:
                results.append(_journal(files, job, *running.popleft(), done))
            if len(running) == in_flight:
                wait([brick for brick, _ in running], return_when=FIRST_COMPLETED)
            for brick in [brick for brick in buffers if brick.done()]:
                spare.append(buffers.pop(brick))
            shape = tuple(b - a for a, b in zip(lo, hi)) + source.shape[3:]
            flat = spare.pop() if spare else np.empty(capacity, source.dtype)
            # here: a source is read by one thread at a time
            data = read_box_into(source, lo, hi, flat[: math.prod(shape)].reshape(shape))
            brick = bricks.submit(_encode_brick, job, files, pool, lo, data)
            buffers[brick] = flat
            running.append((brick, hi))
            del data
        while running:
            results.append(_journal(files, job, *running.popleft(), done))
    finally:
        # nothing of this call may still be transforming or writing once it returns or raises
        for brick, _ in running:
            if not brick.cancel() and brick.exception() is None:
                wait(brick.result()[1])
        bricks.shutdown(wait=True)
        if opened:
            source.close()
    return results


def _encode_brick(job: EncodeJob, files: ByteStore, pool: Executor, lo: tuple[int, ...], data: NDArray[Any]
                  ) -> tuple[BrickResult, list[Future[None]]]:
    """Transform one brick (its source voxels ``data`` at ``lo``): submit its fine chunks'
    writes to ``pool``, return its result and those writes. On any thread."""
    meta = job.meta
    channel_axis = -1 if meta.channels > 1 else None
    coded, positions, bits = data, np.empty(0, np.int64), np.empty(0, np.uint64)
    if meta.quantizer is not None:  # lossy: the lossless transform codes the indices
        coded, positions, bits = meta.quantizer.quantize(data)
        meta.quantizer.check_exceptions(positions.size, data.size, f"{job.source} brick at {lo}")
    p = plan(coded.shape, meta.levels, coded.dtype, mode=meta.mode, channel_axis=channel_axis, allow_excess=True,
             span=meta.detail_span)
    dec = decompose(coded, p)
    result = BrickResult(lo)
    result.values = ValueStatsAccumulator(data.dtype)
    result.values.add(data, lo)  # the brick's own voxels: read_box stops at the volume's edge
    result.exceptions = np.stack([volume_positions(positions, data.shape, lo, meta.shape), bits])
    # every level's approximation: for the error figures, and what predicts its details;
    # the lossless transform's level 0 is ``coded`` itself (exact, tested), so it is not rebuilt
    approximations = [coded if meta.mode == "lossless" else inverse(dec, 0)]
    approximations += [inverse(dec, level) for level in range(1, meta.levels + 1)]
    predict = predicts(meta.codec.predict, meta.mode)
    pieces: list[tuple[int, str | None, NDArray[Any]]] = [(meta.levels, None, dec.approx)]
    for level, bands in enumerate(dec.details, start=1):
        approx = to_work_domain(approximations[level], p) if predict else None
        for name, band in bands.items():
            if approx is not None:  # the brick is one share of every level: clamped at its edges
                band = band - prediction(approx, (0, 0, 0), name, (0, 0, 0), band.shape[:3],
                                         meta.brick >> level, approx.shape[:3], band.dtype)
            pieces.append((level, name, band))
    writes = []
    try:
        for level, key, band in pieces:
            fine = job.fine[-1] if key is None else job.fine[level - 1]
            if not fine:
                result.coarse[(level, key)] = np.ascontiguousarray(_stored(meta, key, band))
            elif band.size:
                writes.append(pool.submit(_write_fine, files, meta, level, key, lo, band))
        # against the source: a lossy store reports its true error, level 0 included
        result.partials = levels_error_sums(
            data, [_reconstruct(meta.quantizer, coded_level, level, positions, bits)
                   for level, coded_level in enumerate(approximations)], range(meta.levels + 1))
    except BaseException:
        wait(writes)  # a failed brick leaves no write behind
        raise
    return result, writes


def _journal(files: ByteStore, job: EncodeJob, brick: Future[tuple[BrickResult, list[Future[None]]]],
             hi: tuple[int, ...], done: Callable[[BrickResult], None] | None) -> BrickResult:
    """Record a brick in the journal once it is encoded and its chunks are written and
    synced: a brick missing from the journal is encoded again by a resume, its chunks rewritten."""
    result, writes = brick.result()  # a failed brick raises here
    wait(writes)  # all of them, before a failed one raises
    for write in writes:
        write.result()  # a failed write raises here
    files.sync(brick_chunk_keys(job.meta, job.fine, result.lo, hi))
    files.put(journal_key(result.lo), pack_brick(result))
    if done is not None:
        done(result)
    return result


def _zigzagged(meta: StoreMeta, key: str | None) -> bool:
    """Whether the array of band ``key`` holds zigzag-mapped details (where the codec says)."""
    return key is not None and meta.codec.zigzag and meta.mode == "lossless"


def _stored(meta: StoreMeta, key: str | None, band: NDArray[Any]) -> NDArray[Any]:
    """A band's coefficients as its array stores them."""
    return zigzag(band) if _zigzagged(meta, key) else band


def _write_fine(files: ByteStore, meta: StoreMeta, level: int, key: str | None, lo: Sequence[int],
                band: NDArray[Any]) -> None:
    """Write a brick's share ``band`` of a fine array (on a worker thread): exactly one
    chunk per channel, full-size as zarr's regular grid stores it (an edge chunk's padding
    is the fill value, 0)."""
    edge = meta.chunk_shape(level, key)
    index = tuple((a >> level) // c for a, c in zip(lo, edge[:3]))
    dtype = meta.stored_dtype(key)
    mapped = _zigzagged(meta, key)
    for channel in range(meta.channels) if meta.channels > 1 else [None]:
        values = band if channel is None else band[..., channel : channel + 1]
        values = zigzag_as(values, dtype) if mapped else np.ascontiguousarray(values, dtype)
        if values.shape == edge:
            chunk = values
        else:
            chunk = np.zeros(edge, dtype)
            chunk[tuple(slice(0, n) for n in values.shape)] = values
        _write_chunk(files, meta.codec, chunk_key(level, key, index if channel is None else (*index, channel)), chunk)


def write_array(files: ByteStore, codec: Codec, path: str, whole: NDArray[Any], chunks: tuple[int, ...]) -> None:
    """Write every chunk of the array ``path`` holding ``whole``, on the worker threads."""
    grid = [range(0, n, c) for n, c in zip(whole.shape, chunks)]
    writes = []
    for start in itertools.product(*grid):
        part = whole[tuple(slice(s, s + c) for s, c in zip(start, chunks))]
        chunk = part
        if part.shape != chunks:  # an edge chunk: full-size, its padding the fill value
            chunk = np.zeros(chunks, whole.dtype)
            chunk[tuple(slice(0, n) for n in part.shape)] = part
        key = array_chunk_key(path, [s // c for s, c in zip(start, chunks)])
        writes.append(worker_pool(default_threads()).submit(_write_chunk, files, codec, key,
                                                              np.ascontiguousarray(chunk)))
    for write in writes:
        write.result()


def _write_chunk(files: ByteStore, codec: Codec, key: str, chunk: NDArray[Any]) -> None:
    """Store a chunk as zarr's chain does: the codec's bytes, then their crc32c (little-endian)."""
    body = codec.encode_chunk(chunk)
    files.put(key, body + crc32c(body).to_bytes(4, "little"), durable=False)  # synced per brick


def _reconstruct(quantizer: ValueTransform | None, coded: NDArray[Any], level: int, positions: NDArray[Any],
                 bits: NDArray[Any]) -> NDArray[Any]:
    """A brick's level ``level`` (``coded``, as the inverse transform returns it) in source
    values (what the reader returns for it)."""
    if quantizer is None:
        return coded
    return quantizer.reconstruct(coded, positions, bits) if level == 0 else quantizer.dequantize(coded)

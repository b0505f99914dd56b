"""The brick task: transform bricks of the source, write their fine chunks and journal
entries, return their coarse coefficients and error sums (serially or on a Dask worker)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import ValueTransform, zigzag
from haarvol.encoder.job import BrickResult, EncodeJob
from haarvol.encoder.journal import journal_key, pack_brick
from haarvol.encoder.layout import brick_chunk_keys
from haarvol.errors import HaarvolWarning
from haarvol.metrics import level_error_sums
from haarvol.store.bytes import open_byte_store
from haarvol.store.exceptions import volume_positions
from haarvol.store.meta import array_path
from haarvol.transform.haar import decompose, inverse, to_work_domain
from haarvol.transform.plan import plan
from haarvol.transform.prediction import prediction, predicts
from haarvol.volume.source import VolumeSource
from haarvol.volume.stats import ValueStatsAccumulator


def reopen_source(source: str, budget: int, options: tuple[tuple[str, str | int], ...]) -> VolumeSource:
    """The encode's source opened again (per brick group, on any worker) without the
    warnings its first open already gave the user (skipped localizers, a doubtful order):
    they would repeat once per brick."""
    from haarvol.io.sources.formats import open_source

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", HaarvolWarning)
        return open_source(source, budget=budget, **dict(options))


def encode_bricks(job: EncodeJob, boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]]) -> list[BrickResult]:
    """Encode ``boxes`` of ``job.source``: write their fine chunks, return the rest."""
    import zarr

    meta = job.meta
    files = open_byte_store(job.store)
    source = reopen_source(job.source, job.budget // 4, job.reader_options)
    arrays: dict[str, zarr.Array[Any]] = {}

    def array(level: int, key: str | None) -> zarr.Array[Any]:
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
                coded, positions, bits = data, np.empty(0, np.int64), np.empty(0, np.uint64)
                if meta.quantizer is not None:  # lossy: the lossless transform codes the indices
                    coded, positions, bits = meta.quantizer.quantize(data)
                    meta.quantizer.check_exceptions(positions.size, data.size, f"{job.source} brick at {lo}")
                p = plan(coded.shape, meta.levels, coded.dtype, mode=meta.mode, channel_axis=channel_axis,
                         allow_excess=True)
                dec = decompose(coded, p)
                result = BrickResult(lo)
                result.values = ValueStatsAccumulator(data.dtype)
                result.values.add(data, lo)  # the brick's own voxels: read_box stops at the volume's edge
                result.exceptions = np.stack([volume_positions(positions, data.shape, lo, meta.shape), bits])
                # every level's approximation: for the error figures, and what predicts its details
                approximations = [inverse(dec, level) for level in range(meta.levels + 1)]
                predict = predicts(meta.codec.predict, meta.mode)
                pieces: list[tuple[int, str | None, NDArray[Any]]] = [(meta.levels, None, dec.approx)]
                for level, bands in enumerate(dec.details, start=1):
                    approx = to_work_domain(approximations[level], p) if predict else None
                    for name, band in bands.items():
                        if approx is not None:  # the brick is one share of every level: clamped at its edges
                            band = band - prediction(approx, (0, 0, 0), name, (0, 0, 0), band.shape[:3],
                                                     meta.brick >> level, approx.shape[:3], band.dtype)
                        pieces.append((level, name, band))
                for level, key, band in pieces:
                    stored = band if key is None or not meta.codec.zigzag or meta.mode != "lossless" else zigzag(band)
                    fine = job.fine[-1] if key is None else job.fine[level - 1]
                    if not fine:
                        result.coarse[(level, key)] = np.ascontiguousarray(stored)
                    elif band.size:
                        start = [a >> level for a in lo]
                        region = tuple(slice(s, s + n) for s, n in zip(start, band.shape[:3]))
                        array(level, key)[region] = stored
                # against the source: a lossy store reports its true error, level 0 included
                result.partials = [level_error_sums(data, _reconstruct(meta.quantizer, coded_level, level, positions,
                                                                       bits), level)
                                   for level, coded_level in enumerate(approximations)]
                # the journal entry only once the brick's chunks are on disk: a brick
                # missing from the journal is encoded again by a resume, its chunks rewritten
                files.sync(brick_chunk_keys(meta, job.fine, lo, hi))
                files.put(journal_key(lo), pack_brick(result))
                results.append(result)
    finally:
        source.close()
    return results


def _reconstruct(quantizer: ValueTransform | None, coded: NDArray[Any], level: int, positions: NDArray[Any],
                 bits: NDArray[Any]) -> NDArray[Any]:
    """A brick's level ``level`` (``coded``, as the inverse transform returns it) in source
    values (what the reader returns for it)."""
    if quantizer is None:
        return coded
    return quantizer.reconstruct(coded, positions, bits) if level == 0 else quantizer.dequantize(coded)

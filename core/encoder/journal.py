"""The encode journal inside an incomplete store: one entry per finished brick, which a
resume keeps instead of encoding the brick again."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from haarvol.encoder.job import BrickResult, EncodeJob
from haarvol.encoder.layout import JOURNAL, brick_chunk_keys, coarse_arrays
from haarvol.errors import InvalidInputError
from haarvol.metrics import ErrorSums
from haarvol.store.bytes import ByteStore, open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.store.meta import StoreMeta, array_path
from haarvol.volume.stats import ValueStatsAccumulator


def journal_key(lo: Sequence[int]) -> str:
    return f"{JOURNAL}/bricks/" + "-".join(map(str, lo)) + ".npz"


def pack_brick(result: BrickResult) -> bytes:
    """A brick's journal entry: its coarse coefficients, its error sums and its value
    statistics, exactly (float64 holds every error-sum field bit for bit, the integer sums of
    8/16-bit data included; the statistics are their own arrays, under ``values/``)."""
    sums = np.array([[s.max_abs, s.squares, s.count, s.low, s.high, s.scale_exp] for s in result.partials],
                    np.float64)
    arrays = {f"coarse/{level}/{key or 'approx'}": band for (level, key), band in result.coarse.items()}
    if result.values is not None:
        arrays.update((f"values/{name}", array) for name, array in result.values.to_arrays().items())
    buffer = io.BytesIO()
    np.savez(buffer, partials=sums, exceptions=result.exceptions, **arrays)
    return buffer.getvalue()


def unpack_brick(data: bytes, lo: tuple[int, ...], meta: StoreMeta, coarse_keys: set[tuple[int, str | None]]
                 ) -> BrickResult | None:
    """The entry back; None for one that is not readable or not of this store, or written
    before entries held value statistics (encode it again)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as entry:
            sums = entry["partials"]
            exceptions = entry["exceptions"]
            coarse = {}
            for name in entry.files:
                if name.startswith("coarse/"):
                    _, level, key = name.split("/")
                    coarse[(int(level), None if key == "approx" else key)] = entry[name]
            values = ValueStatsAccumulator.from_arrays({name.removeprefix("values/"): entry[name]
                                                        for name in entry.files if name.startswith("values/")})
    except (OSError, ValueError, KeyError, EOFError):  # InvalidInputError (values) is a ValueError
        return None
    if values.dtype != meta.dtype.newbyteorder("="):
        return None
    if sums.shape != (meta.levels + 1, 6) or set(coarse) != coarse_keys or exceptions.dtype != np.uint64 \
            or exceptions.ndim != 2 or exceptions.shape[0] != 2:
        return None
    partials = [ErrorSums(float(m), float(q), int(c), float(low), float(high), int(e))
                for m, q, c, low, high, e in sums]
    return BrickResult(lo, coarse, partials, exceptions, values)


_RESUMED_FIELDS = ("format_version", "source", "shape", "dtype", "channels", "spacing", "levels", "mode",
                   "approx_dtype", "detail_dtype", "detail_span", "codec", "brick", "chunks", "quantizer", "geometry")


def prepare_resume(files: ByteStore, job: EncodeJob, boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]]
                   ) -> dict[tuple[int, ...], BrickResult]:
    """Check that the store is this encode's, interrupted; clean what a kill left; the
    bricks its journal records."""
    meta, store = job.meta, job.store
    recorded = read_group_meta(open_byte_store(store))
    if recorded.complete:
        raise InvalidInputError(f"{store}: the store is complete (zarr.json says complete=true): nothing to "
                                "resume; nothing was changed")
    mine, theirs = meta.to_attrs(), recorded.to_attrs()
    differ = [f"field {name} is {theirs.get(name)!r} in the store, this encode gives {mine.get(name)!r}"
              for name in _RESUMED_FIELDS if mine.get(name) != theirs.get(name)]  # .get: "quantizer" only if lossy
    if differ:
        raise InvalidInputError(f"{store}/zarr.json: cannot resume: {'; '.join(differ)}; pass the source and "
                                "options of the interrupted encode, or overwrite=True (--overwrite) to start again")
    files.remove_partials()
    coarse = set(coarse_arrays(meta, job.fine))
    done = {}
    for lo, hi in boxes:
        data = files.get(journal_key(lo))
        result = None if data is None else unpack_brick(data, lo, meta, coarse)
        if result is None:  # its chunks may be half-written (zarr versions that write in place)
            files.remove(brick_chunk_keys(meta, job.fine, lo, hi))
        else:
            done[lo] = result
    for level, key in coarse:  # written whole by the coordinator, again
        files.remove_tree(f"{array_path(level, key)}/c")
    files.make_dirs(f"{JOURNAL}/bricks")  # gone if the kill hit the commit
    return done

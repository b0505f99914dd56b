"""Value statistics (exact histograms, sampled floats, merging, the journal's arrays) and the
modality guess."""

from __future__ import annotations

import io

import numpy as np
import pytest

from haarvol.codecs.blosc import StoreCodec
from haarvol.encoder.job import BrickResult
from haarvol.encoder.journal import pack_brick, unpack_brick
from haarvol.errors import FormatError, InvalidInputError
from haarvol.metrics import ErrorSums
from haarvol.store.meta import StoreMeta
from haarvol.volume.stats import (
    PERCENTILES,
    SAMPLE_CAP,
    SAMPLE_STEP,
    ValueStats,
    ValueStatsAccumulator,
    dicom_hint,
    guess_modality,
    nifti_hint,
    value_stats,
)

HISTOGRAM_DTYPES = ["u1", "i1", "u2", "i2", ">i2", ">u2"]


def _numpy_stats(values: np.ndarray) -> list[tuple[float, float]]:
    return [(q, float(np.percentile(values, q, method="lower"))) for q in PERCENTILES]


@pytest.mark.parametrize("dtype", HISTOGRAM_DTYPES)
def test_histogram_percentiles_are_numpys_lower_bit_for_bit(dtype: str) -> None:
    info = np.iinfo(np.dtype(dtype))
    rng = np.random.default_rng(7)
    data = rng.integers(info.min, info.max, (9, 11, 13), endpoint=True).astype(dtype)
    data[0, 0, 0], data[-1, -1, -1] = info.min, info.max  # -32768, 65535, ...
    stats = value_stats(data)
    assert stats.exact and stats.count == data.size and stats.non_finite == 0
    assert (stats.minimum, stats.maximum) == (float(info.min), float(info.max))
    assert list(stats.percentiles) == _numpy_stats(data)


@pytest.mark.parametrize("dtype", ["u1", "i2", "u2", "f4", "f8", "i4", "u8"])
@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 5, 7)])
def test_constant_and_one_voxel_volumes(dtype: str, shape: tuple[int, ...]) -> None:
    value = 200 if np.dtype(dtype).kind in "uf" else -7
    stats = value_stats(np.full(shape, value, dtype))
    assert (stats.minimum, stats.maximum) == (value, value)
    assert all(v == value for _, v in stats.percentiles)
    assert stats.count == np.prod(shape) and stats.exact == (np.dtype(dtype).itemsize <= 2)


def test_a_skewed_histogram_gives_the_lower_rank_value() -> None:
    data = np.zeros((10, 10, 10), np.uint16)
    data.flat[:5] = 65535          # sorted, index floor(999 * 0.995) = 994 is the one 3
    data.flat[5] = 3
    stats = value_stats(data)
    assert list(stats.percentiles) == _numpy_stats(data)
    assert stats.percentile(99.5) == 3.0 and stats.percentile(99.0) == 0.0 and stats.maximum == 65535.0


def test_floats_count_non_finite_values_and_leave_them_out() -> None:
    rng = np.random.default_rng(3)
    data = rng.normal(100.0, 30.0, (16, 20, 24)).astype(np.float32)
    data[0, 0, 0], data[4, 4, 4], data[1, 2, 3] = np.nan, np.inf, -np.inf
    stats = value_stats(data)
    finite = data[np.isfinite(data)]
    assert not stats.exact and stats.non_finite == 3 and stats.count == finite.size
    assert (stats.minimum, stats.maximum) == (float(finite.min()), float(finite.max()))
    sample = data[::SAMPLE_STEP, ::SAMPLE_STEP, ::SAMPLE_STEP]
    assert list(stats.percentiles) == _numpy_stats(sample[np.isfinite(sample)].astype(np.float64))


def test_nothing_finite() -> None:
    stats = value_stats(np.full((2, 2, 2), np.nan, np.float32))
    assert (stats.minimum, stats.maximum, stats.percentiles, stats.count, stats.non_finite) == (None, None, (), 0, 8)
    with pytest.raises(InvalidInputError, match="no finite value"):
        stats.percentile(50)
    assert ValueStats.from_dict(stats.to_dict()) == stats


def _blocks(data: np.ndarray, edge: int) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    return [((z, y, x), data[z:z + edge, y:y + edge, x:x + edge])
            for z in range(0, data.shape[0], edge) for y in range(0, data.shape[1], edge)
            for x in range(0, data.shape[2], edge)]


@pytest.mark.parametrize("dtype", ["u1", "i2", "f4", "i4"])
@pytest.mark.parametrize("edge", [4, 6, 16])
def test_merged_blocks_equal_one_pass(dtype: str, edge: int) -> None:
    """Blocks of any edge (6: not a multiple of the sample step) merge to the one-pass
    result, the journal's arrays round trip included."""
    data = (np.random.default_rng(5).normal(0, 1000, (14, 17, 19))).astype(dtype)
    merged = ValueStatsAccumulator(data.dtype)
    for origin, block in _blocks(data, edge):
        part = ValueStatsAccumulator(data.dtype)
        part.add(block, origin)
        merged.merge(ValueStatsAccumulator.from_arrays(part.to_arrays()))
    assert merged.result().to_dict() == value_stats(data).to_dict()


def test_the_sample_stays_capped_and_keeps_the_range_exact() -> None:
    acc = ValueStatsAccumulator(np.float32)
    block = np.random.default_rng(2).uniform(0, 1000, (64, 64, 64)).astype(np.float32)  # 4096 sampled per block
    blocks = 2 * SAMPLE_CAP // 4096 + 3
    for i in range(blocks):
        part = ValueStatsAccumulator(np.float32)
        part.add(block + np.float32(i))
        acc.merge(part)
    assert acc.sample is not None and acc.sample.size <= SAMPLE_CAP and acc.weight >= 4
    stats = acc.result()
    assert (stats.minimum, stats.maximum) == (float(block.min()), float(block.max() + np.float32(blocks - 1)))
    assert stats.count == blocks * block.size
    assert stats.percentile(50) == pytest.approx(500 + (blocks - 1) / 2, rel=0.01)


def test_state_arrays_are_checked() -> None:
    acc = ValueStatsAccumulator(np.uint8)
    acc.add(np.arange(8, dtype=np.uint8).reshape(2, 2, 2))
    arrays = acc.to_arrays()
    assert set(arrays) == {"dtype", "head", "bins", "counts"} and arrays["bins"].size == 8  # sparse
    with pytest.raises(InvalidInputError, match="bins"):
        ValueStatsAccumulator.from_arrays({**arrays, "bins": arrays["bins"] + 250})
    with pytest.raises(InvalidInputError, match="not value statistics"):
        ValueStatsAccumulator.from_arrays({"head": arrays["head"]})
    with pytest.raises(InvalidInputError, match="were given int16"):
        acc.add(np.zeros((1, 1, 1), np.int16))


@pytest.mark.parametrize("change, message", [
    ({"minimum": "low"}, r"field values\.minimum: expected a finite number"),
    ({"count": -1}, r"field values\.count: expected a non-negative integer"),
    ({"exact": 1}, r"field values\.exact: expected true or false"),
    ({"percentiles": [[50, 1e9]]}, r"field values\.percentiles: values outside"),
    ({"percentiles": "x"}, r"field values\.percentiles: expected a list"),
    ({"maximum": None}, r"field values: minimum"),
])
def test_stats_from_dict_name_the_field(change: dict, message: str) -> None:
    good = value_stats(np.arange(27, dtype=np.int16).reshape(3, 3, 3)).to_dict()
    assert ValueStats.from_dict(good).to_dict() == good
    with pytest.raises(FormatError, match=message):
        ValueStats.from_dict({**good, **change})
    with pytest.raises(FormatError, match="field values: field count is missing"):
        ValueStats.from_dict({k: v for k, v in good.items() if k != "count"})


CT_LIKE = value_stats(np.array([-1024] * 10 + [40] * 80 + [1500] * 10, np.int16).reshape(1, 10, 10))
MR_LIKE = value_stats(np.arange(1000, dtype=np.uint16).reshape(10, 10, 10))


@pytest.mark.parametrize("hint, stats, name, reason", [
    (dicom_hint("CT"), MR_LIKE, "CT", "DICOM Modality CT"),
    (dicom_hint("MR"), CT_LIKE, "MR", "DICOM Modality MR"),
    (dicom_hint("MRI"), None, "MR", "DICOM Modality MRI"),
    (dicom_hint("PT"), CT_LIKE, "unknown", "DICOM Modality PT is neither CT nor MR"),
    (nifti_hint("", "T1 MPRAGE"), CT_LIKE, "MR", "names T1"),
    (nifti_hint("mri", ""), None, "MR", "names mri"),
    (nifti_hint("", "ct head"), MR_LIKE, "CT", "names ct"),
    (nifti_hint("", "T1w_CTX"), CT_LIKE, "CT", "Hounsfield"),  # no whole word: the values decide
    (None, CT_LIKE, "CT", "Hounsfield units (p0.5 -1024 <= -500, maximum 1500 <= 5000)"),
    (None, MR_LIKE, "unknown", "do not look like Hounsfield units"),
    (None, value_stats(np.array([-600, 9000], np.int16).reshape(1, 1, 2)), "unknown", "do not look"),
    (None, None, "unknown", "no finite values"),
])
def test_guess_modality(hint: str | None, stats: ValueStats | None, name: str, reason: str) -> None:
    found = guess_modality(hint, stats)
    assert found.name == name and reason in found.reason, found


def test_hints_of_empty_texts_are_none() -> None:
    assert dicom_hint("  ") is None and nifti_hint("", " ") is None


def test_an_old_journal_entry_without_values_reads_as_not_done() -> None:
    """An entry written before entries held value statistics: its brick is encoded again."""
    meta = StoreMeta((4, 4, 4), np.dtype(np.uint8), 1, (1.0, 1.0, 1.0), 1, "lossless", np.dtype(np.uint8),
                     np.dtype(np.int16), StoreCodec(),
                     4, ((2, 2, 2), (2, 2, 2)))
    values = ValueStatsAccumulator(np.uint8)
    values.add(np.arange(64, dtype=np.uint8).reshape(4, 4, 4))
    sums = [ErrorSums() for _ in range(2)]
    result = BrickResult((0, 0, 0), {}, sums, values=values)
    back = unpack_brick(pack_brick(result), (0, 0, 0), meta, set())
    assert back is not None and back.values is not None
    assert back.values.result() == values.result()
    with np.load(io.BytesIO(pack_brick(result))) as entry:
        old = {name: entry[name] for name in entry.files if not name.startswith("values/")}
    buffer = io.BytesIO()
    np.savez(buffer, **old)
    assert unpack_brick(buffer.getvalue(), (0, 0, 0), meta, set()) is None
    other = BrickResult((0, 0, 0), {}, sums, values=ValueStatsAccumulator(np.int16))  # not this store's dtype
    assert unpack_brick(pack_brick(other), (0, 0, 0), meta, set()) is None

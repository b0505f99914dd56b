"""The error-bounded quantiser on its own: the bound on every value, at every dtype edge
(errors measured without the quantiser's arithmetic: ``tests/lossy/conftest.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from haarvol.codecs.quantize import SPECIAL_CODES, Quantizer
from haarvol.errors import FormatError, InvalidInputError

from .conftest import assert_float_within, max_int_error

INT_DTYPES = ["i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8"]
FLOAT_DTYPES = ["f2", "f4", "f8"]


def round_trip(q: Quantizer, data: np.ndarray) -> np.ndarray:
    index, positions, bits = q.quantize(data)
    assert index.dtype == q.index_dtype
    return q.reconstruct(index, positions, bits)


@pytest.mark.parametrize("dtype", INT_DTYPES)
@pytest.mark.parametrize("max_error", [1, 2, 3, 7.9, 127, 1000, 2**40, 1e30])
def test_integer_bound_at_the_dtype_edges(dtype: str, max_error: float) -> None:
    info = np.iinfo(dtype)
    rng = np.random.default_rng(hash((dtype, max_error)) & 0xFFFF)
    edges = [info.min, info.min + 1, info.min + 2, info.max - 2, info.max - 1, info.max, 0, 1]
    data = np.concatenate([np.array(edges, dtype),
                           rng.integers(info.min, info.max, 4000, dtype=dtype, endpoint=True)])
    q = Quantizer.for_source(dtype, max_error)
    restored = round_trip(q, data)
    assert restored.dtype == data.dtype
    assert max_int_error(data, restored) <= math.floor(max_error)
    # the index dtype is the narrowest signed one that holds every index
    narrower = {8: None, 16: "i1", 32: "i2", 64: "i4"}[q.index_dtype.itemsize * 8]
    index = q.quantize(np.array([info.min, info.max], dtype))[0].astype(np.int64)
    if narrower is not None:
        assert index.min() < np.iinfo(narrower).min or index.max() > np.iinfo(narrower).max


def test_integer_step_and_index_width() -> None:
    q = Quantizer.for_source("u1", 1)
    assert (q.step, q.index_dtype) == (3, np.dtype("i1"))
    assert Quantizer.for_source("u2", 1).index_dtype == np.dtype("i2")
    assert Quantizer.for_source("u1", 1e9).step == 255  # E capped at (max - min) // 2: two indices
    # uint8 E=1: indices 0..85, 255 = 85 * 3 is exact
    assert q.quantize(np.array([0, 1, 2, 254, 255], np.uint8))[0].tolist() == [0, 0, 1, 85, 85]


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("max_error", ["subnormal", 1e-6, 1e-3, 0.5, 3.0, 1e4, 1e30, 1e300])
def test_float_bound_on_hard_values(dtype: str, max_error) -> None:
    fi = np.finfo(dtype)
    bound = float(fi.smallest_subnormal) if max_error == "subnormal" else max_error
    rng = np.random.default_rng(7)
    special = np.array([0.0, -0.0, fi.max, -fi.max, fi.tiny, -fi.tiny, fi.smallest_subnormal,
                        -fi.smallest_subnormal, 3 * fi.smallest_subnormal, np.inf, -np.inf, np.nan, -np.nan,
                        1.0, -1.0, 0.5, fi.eps], dtype)
    smooth = (np.sin(np.linspace(0, 20, 3000)) * 100).astype(dtype)
    data = np.concatenate([special, smooth, rng.normal(0, 10, 2000).astype(dtype)])
    bits = data.view(f"u{data.itemsize}")
    payload = {2: 0x7E01, 4: 0x7FC0_1234, 8: 0x7FF8_0000_0000_1234}[data.itemsize]
    bits[-1] = payload  # a NaN with a payload: an exception
    q = Quantizer.for_source(dtype, bound)
    index, positions, stored = q.quantize(data)
    assert_float_within(data, q.reconstruct(index, positions, stored), bound)
    assert bits.size - 1 in positions.tolist()  # the payload NaN is stored exactly
    # the common non-finite values use the reserved indices, not exceptions
    low = np.iinfo(q.index_dtype).min
    assert index[9:13].tolist() == list(range(low, low + SPECIAL_CODES))  # +Inf, -Inf, NaN, -NaN


def test_exceptions_are_rare_where_the_bound_is_above_the_precision() -> None:
    """With ``|v| <= 2**14 E`` the step's headroom covers the rounding: no exception."""
    rng = np.random.default_rng(1)
    data = rng.uniform(-16000, 16000, 200_000).astype(np.float32)
    _, positions, _ = Quantizer.for_source("f4", 1.0).quantize(data)
    assert positions.size == 0
    # far below the precision nearly every voxel is one, and a brick of them is refused
    q = Quantizer.for_source("f4", 1e-6)
    _, positions, _ = q.quantize(data)
    assert positions.size > data.size // 2
    with pytest.raises(InvalidInputError, match="too small for"):
        q.check_exceptions(positions.size, data.size, "brick (0, 0, 0)")


def test_value_range_picks_the_narrowest_index_and_outliers_stay_bounded() -> None:
    assert Quantizer.for_source("f4", 4.0, (-100.0, 200.0)).index_dtype == np.int8  # 4 reserved codes below
    assert Quantizer.for_source("f4", 0.1, (-100.0, 200.0)).index_dtype == np.int16
    assert Quantizer.for_source("f4", 1e-9, (-1e3, 1e3)).index_dtype == np.int64  # wider than the float32 default
    assert Quantizer.for_source("f4", 1.0, (np.inf, -np.inf)).index_dtype == np.int8  # no finite value
    assert Quantizer.for_source("i2", 20, (-1024.0, 3071.0)).index_dtype == np.int8
    assert Quantizer.for_source("i8", 20, (0.0, 10.0)).index_dtype == np.int64  # float64 ranges of int64: unused
    # data outside the range it was told (a source that changed): exceptions, still within E
    for dtype, told, values in [("i2", (0.0, 100.0), [-32768, -5, 0, 50, 100, 4000, 32767]),
                                ("f4", (0.0, 100.0), [-1e30, -5.0, 0.0, 50.0, 100.0, 1e4, np.inf])]:
        q = Quantizer.for_source(dtype, 3, told)
        data = np.array(values, dtype)
        index, positions, bits = q.quantize(data)
        assert positions.size >= 2 and index.dtype == np.int8
        restored = q.reconstruct(index, positions, bits)
        if data.dtype.kind == "f":
            assert_float_within(data, restored, 3)
        else:
            assert max_int_error(data, restored) <= 3


@pytest.mark.parametrize("bad", [-1, -1e-9, math.nan, math.inf, -math.inf, "1", None, True, [1]])
def test_refuses_a_bad_max_error(bad) -> None:
    with pytest.raises(InvalidInputError, match="max_error"):
        Quantizer.for_source("f4", bad)


@pytest.mark.parametrize("dtype, max_error", [("u1", 0), ("i2", 0.99), ("f4", 0), ("f4", 1e-46), ("f8", 0.0),
                                              ("f2", 5e-8)])
def test_below_the_resolution_is_lossless(dtype: str, max_error: float) -> None:
    assert Quantizer.for_source(dtype, max_error) is None


def test_dict_round_trip_and_validation() -> None:
    for dtype, e in [("u1", 4), ("<i8", 2**50), ("f4", 0.25), (">f8", 1e-3)]:
        q = Quantizer.for_source(dtype, e)
        assert Quantizer.from_dict(q.to_dict()) == q
    good = Quantizer.for_source("i2", 5).to_dict()
    for change, match in [({"name": "zfp"}, "uniform"), ({"step": 10}, "odd integer"), ({"step": 13}, "odd integer"),
                          ({"step": 11.0}, "odd integer"), ({"index_dtype": "<u2"}, "int8/16/32/64"),
                          ({"index_dtype": "<i4"}, "wider than"),
                          ({"max_error": -1}, "max_error"),
                          ({"exceptions": -3}, "exceptions"), ({"source_dtype": "<c8"}, "integer or float")]:
        with pytest.raises(FormatError, match=match):
            Quantizer.from_dict({**good, **change})
    with pytest.raises(FormatError, match="'step' is missing"):
        Quantizer.from_dict({k: v for k, v in good.items() if k != "step"})
    floats = Quantizer.for_source("f4", 0.5).to_dict()
    with pytest.raises(FormatError, match="2 \\* max_error"):
        Quantizer.from_dict({**floats, "step": 1.5})


# --- properties ---------------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(data=st.data(), dtype=st.sampled_from(INT_DTYPES), max_error=st.one_of(
    st.integers(1, 40), st.integers(1, 2**62), st.floats(1.0, 1e25)))
def test_property_integer_bound(data, dtype: str, max_error) -> None:
    values = data.draw(hnp.arrays(dtype, hnp.array_shapes(max_dims=2, max_side=24)))
    q = Quantizer.for_source(dtype, max_error)
    restored = round_trip(q, values)
    assert max_int_error(values, restored) <= math.floor(max_error)


@settings(max_examples=150, deadline=None)
@given(data=st.data(), dtype=st.sampled_from(FLOAT_DTYPES),
       max_error=st.floats(1e-30, 1e30, allow_nan=False, allow_infinity=False))
def test_property_float_bound(data, dtype: str, max_error: float) -> None:
    values = data.draw(hnp.arrays(dtype, hnp.array_shapes(max_dims=2, max_side=24),
                                  elements=st.floats(width=8 * np.dtype(dtype).itemsize)))
    q = Quantizer.for_source(dtype, max_error)
    if q is None:  # below the dtype's resolution: the exact path
        assert max_error < np.finfo(dtype).smallest_subnormal
        return
    assert_float_within(values, round_trip(q, values), max_error)


def test_blocks_keep_positions_and_shapes() -> None:
    """Exceptions in several blocks of :data:`haarvol.codecs.quantize.BLOCK` voxels keep their positions."""
    from haarvol.codecs.quantize import BLOCK

    data = np.random.default_rng(2).normal(0, 5, (3, 5, BLOCK // 7 + 11)).astype(np.float32)
    flat = data.reshape(-1)
    where = [5, BLOCK - 1, BLOCK, 2 * BLOCK + 17, flat.size - 1]
    flat.view(np.uint32)[where] = 0x7FC0_0ABC  # payload NaNs: exceptions
    q = Quantizer.for_source("f4", 0.01)
    index, positions, bits = q.quantize(data)
    assert index.shape == data.shape and positions.tolist() == where
    assert_float_within(data, q.reconstruct(index, positions, bits), 0.01)
    ints = np.random.default_rng(3).integers(-30000, 30000, (2, 3, BLOCK // 5 + 3)).astype(np.int16)
    qi = Quantizer.for_source("i2", 9, (-100.0, 100.0))  # most values outside: exceptions in every block
    index, positions, bits = qi.quantize(ints)
    assert positions.size > ints.size // 2 and np.all(np.diff(positions) > 0)
    assert max_int_error(ints, qi.reconstruct(index, positions, bits)) <= 9

"""The shape-only planner (haarvol.plan / haarvol.max_levels) against real decompositions.

Every expected shape here is recomputed independently from the definition in the brief /
module docstring: one cycle maps an axis of length n to a low band of ceil(n/2) and a high
band of floor(n/2) samples, and max_levels is the number of cycles until every transformed
axis has length 1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import haarvol
from haarvol.errors import HaarvolError, InvalidInputError, LevelError, UnsupportedDtypeError

ALL_DTYPES = [
    np.int8, np.int16, np.int32, np.int64,
    np.uint8, np.uint16, np.uint32, np.uint64,
    np.float16, np.float32, np.float64,
]

SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- independent reference computations (no haarvol) ----------------------------------


def ref_max_levels(shape, channel_axis=None):
    """Cycles of n -> ceil(n/2) until every transformed axis is 1 (pure integer loop)."""
    ch = None if channel_axis is None else channel_axis % len(shape)
    lengths = [n for a, n in enumerate(shape) if a != ch]
    cycles = 0
    while any(n > 1 for n in lengths):
        lengths = [(n + 1) // 2 for n in lengths]
        cycles += 1
    return cycles


def ref_approx_shape(shape, level, channel_axis=None):
    ch = None if channel_axis is None else channel_axis % len(shape)
    out = list(shape)
    for _ in range(level):
        out = [n if a == ch else (n + 1) // 2 for a, n in enumerate(out)]
    return tuple(out)


def ref_subband_shapes(shape, level, channel_axis=None):
    """Keys: one letter per transformed axis in array order, 'a' = ceil half, 'd' = floor half."""
    ch = None if channel_axis is None else channel_axis % len(shape)
    parent = ref_approx_shape(shape, level - 1, channel_axis)
    axes = [a for a in range(len(shape)) if a != ch]
    result = {}
    for code in range(1, 2 ** len(axes)):
        letters = ["d" if code >> (len(axes) - 1 - i) & 1 else "a" for i in range(len(axes))]
        s = list(parent)
        for letter, a in zip(letters, axes):
            s[a] = (parent[a] + 1) // 2 if letter == "a" else parent[a] // 2
        result["".join(letters)] = tuple(s)
    return result


# --- strategies -----------------------------------------------------------------------


@st.composite
def layouts(draw, max_axis=40, max_transformed=3):
    """(shape, channel_axis) with 1..max_transformed transformed axes and maybe a channel axis."""
    n_t = draw(st.integers(1, max_transformed))
    spatial = draw(st.lists(st.integers(1, max_axis), min_size=n_t, max_size=n_t))
    if draw(st.booleans()):
        channels = draw(st.integers(1, 4))
        pos = draw(st.integers(0, n_t))
        shape = spatial[:pos] + [channels] + spatial[pos:]
        # refer to the channel axis by a positive or a negative index
        channel_axis = pos if draw(st.booleans()) else pos - len(shape)
    else:
        shape, channel_axis = spatial, None
    return tuple(shape), channel_axis


# --- planner == actual arrays -----------------------------------------------------------


@SETTINGS
@given(
    layout=layouts(),
    dtype=st.sampled_from(ALL_DTYPES),
    mode=st.sampled_from(["lossless", "average"]),
    backend=st.sampled_from(["numpy", "auto"]),
    data=st.data(),
)
@example(layout=((1, 1, 37), None), dtype=np.uint8, mode="lossless", backend="auto", data=None)
@example(layout=((37, 1, 1), None), dtype=np.int16, mode="lossless", backend="auto", data=None)
@example(layout=((5, 7, 3, 4), -1), dtype=np.uint8, mode="lossless", backend="auto", data=None)
@example(layout=((4, 5, 7, 3), 0), dtype=np.float32, mode="lossless", backend="auto", data=None)
def test_plan_matches_decomposition(layout, dtype, mode, backend, data):
    shape, channel_axis = layout
    top = haarvol.max_levels(shape, channel_axis)
    levels = top if data is None else data.draw(st.integers(0, top), label="levels")
    p = haarvol.plan(shape, levels, dtype, mode=mode, channel_axis=channel_axis)
    array = np.zeros(shape, dtype)
    dec = haarvol.forward(array, levels, mode=mode, channel_axis=channel_axis, backend=backend)

    assert dec.plan == p
    assert dec.levels == levels and len(dec.details) == levels
    assert dec.approx.shape == p.approx_shape(levels) == ref_approx_shape(shape, levels, channel_axis)
    assert dec.approx.dtype == p.approx_dtype
    assert dec.approx.nbytes == p.approx_nbytes(levels)
    for k in range(1, levels + 1):
        bands = dec.details[k - 1]
        planned = p.subband_shapes(k)
        assert planned == ref_subband_shapes(shape, k, channel_axis)
        assert set(bands) == set(planned)
        for key, band in bands.items():
            assert band.shape == planned[key], (k, key)
            assert band.dtype == p.detail_dtype, (k, key)
        assert sum(b.nbytes for b in bands.values()) == p.detail_nbytes(k)
    for k in range(levels + 1):
        assert p.approx_shape(k) == ref_approx_shape(shape, k, channel_axis)
        assert haarvol.inverse(dec, k, backend=backend).shape == p.approx_shape(k)


def test_plan_four_transformed_axes_numpy():
    # More than three transformed axes: only the numpy reference handles it.
    shape = (3, 5, 2, 7)
    p = haarvol.plan(shape, 2, np.uint8)
    dec = haarvol.forward(np.zeros(shape, np.uint8), 2, backend="numpy")
    assert len(p.subband_shapes(1)) == 2**4 - 1
    for k in (1, 2):
        shapes = {key: b.shape for key, b in dec.details[k - 1].items()}
        assert shapes == p.subband_shapes(k) == ref_subband_shapes(shape, k)
    with pytest.raises(InvalidInputError):
        haarvol.forward(np.zeros(shape, np.uint8), 1, backend="compiled")


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7, 8, 9, 15, 16, 17, 63, 64, 65])
def test_odd_lengths_split_ceil_low_floor_high(n):
    p = haarvol.plan((n,), min(1, haarvol.max_levels((n,))), np.int32)
    if p.levels == 0:  # n == 1: nothing to split
        assert p.approx_shape(0) == (1,)
        return
    assert p.approx_shape(1) == (math.ceil(n / 2),)
    assert p.subband_shapes(1) == {"d": (n // 2,)}
    dec = haarvol.forward(np.arange(n, dtype=np.int32), 1)
    assert dec.approx.shape == (math.ceil(n / 2),) and dec.details[0]["d"].shape == (n // 2,)
    if n % 2:  # the unpaired last sample is carried into the low band unchanged
        assert dec.approx[-1] == n - 1


# --- max_levels --------------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(
    shape=st.lists(st.integers(1, 10**6), min_size=1, max_size=4),
    use_channel=st.booleans(),
    data=st.data(),
)
def test_max_levels_definition(shape, use_channel, data):
    shape = tuple(shape)
    channel_axis = None
    if use_channel and len(shape) > 1:
        channel_axis = data.draw(st.integers(-len(shape), len(shape) - 1), label="channel_axis")
    expected = ref_max_levels(shape, channel_axis)
    assert haarvol.max_levels(shape, channel_axis) == expected
    # max_levels is the largest level the planner accepts
    assert haarvol.plan(shape, expected, np.uint8, channel_axis=channel_axis).levels == expected
    with pytest.raises(LevelError):
        haarvol.plan(shape, expected + 1, np.uint8, channel_axis=channel_axis)
    # ...and after max_levels cycles every transformed axis has length 1
    final = haarvol.plan(shape, expected, np.uint8, channel_axis=channel_axis).approx_shape(expected)
    ch = None if channel_axis is None else channel_axis % len(shape)
    assert all(n == 1 for a, n in enumerate(final) if a != ch)


@pytest.mark.parametrize("n", sorted({2**k + d for k in (0, 1, 2, 10, 20, 31, 32, 40) for d in (-1, 0, 1)} - {0}))
def test_max_levels_powers_of_two(n):
    # Lengths next to powers of two, up to 2**40 + 1 (where a float log2 is still exact).
    assert haarvol.max_levels((n,)) == ref_max_levels((n,))
    assert haarvol.max_levels((1, n, 1)) == ref_max_levels((n,))


def test_max_levels_ignores_channel_axis():
    assert haarvol.max_levels((4, 1000), channel_axis=-1) == ref_max_levels((4,))
    assert haarvol.max_levels((1000, 4), channel_axis=0) == ref_max_levels((4,))
    assert haarvol.max_levels((1, 1, 1, 4), channel_axis=3) == 0


# --- errors ------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(8,), (5, 9), (3, 4, 17)])
def test_level_errors(shape):
    top = ref_max_levels(shape)
    for bad in (top + 1, top + 5, -1, -100):
        with pytest.raises(LevelError):
            haarvol.plan(shape, bad, np.uint8)
        with pytest.raises(LevelError):
            haarvol.forward(np.zeros(shape, np.uint8), bad)
    for bad in (1.0, "2", None, True):
        with pytest.raises(LevelError):
            haarvol.plan(shape, bad, np.uint8)
    p = haarvol.plan(shape, top, np.uint8)
    with pytest.raises(LevelError):
        p.approx_shape(top + 1)
    with pytest.raises(LevelError):
        p.approx_shape(-1)
    with pytest.raises(LevelError):
        p.subband_shapes(0)  # details exist for cycles 1..levels only
    with pytest.raises(LevelError):
        p.subband_shapes(top + 1)
    dec = haarvol.forward(np.zeros(shape, np.uint8), top)
    for bad in (top + 1, -1):
        with pytest.raises(LevelError):
            haarvol.inverse(dec, bad)
    assert issubclass(LevelError, HaarvolError) and issubclass(LevelError, ValueError)


@pytest.mark.parametrize("shape", [(0,), (0, 3), (4, 0), (3, 0, 5), (2, 2, 0)])
def test_empty_shapes_are_invalid(shape):
    with pytest.raises(InvalidInputError):
        haarvol.max_levels(shape)
    with pytest.raises(InvalidInputError):
        haarvol.plan(shape, 0, np.uint8)
    with pytest.raises(InvalidInputError):
        haarvol.forward(np.zeros(shape, np.uint8), 0)


def test_zero_dimensional_and_channel_only_shapes_are_invalid():
    with pytest.raises(InvalidInputError):
        haarvol.max_levels(())
    with pytest.raises(InvalidInputError):
        haarvol.plan((), 0, np.uint8)
    with pytest.raises(InvalidInputError):  # only a channel axis: nothing to transform
        haarvol.plan((4,), 0, np.uint8, channel_axis=0)
    for bad_axis in (2, -3):
        with pytest.raises(InvalidInputError):
            haarvol.plan((4, 4), 0, np.uint8, channel_axis=bad_axis)


@pytest.mark.parametrize("dtype", [np.bool_, np.complex64, np.complex128, object, "U3", "S3", "M8[s]", "m8[s]",
                                   np.longdouble])
def test_planner_refuses_dtypes(dtype):
    with pytest.raises(UnsupportedDtypeError):
        haarvol.plan((4, 4), 1, dtype)
    assert issubclass(UnsupportedDtypeError, TypeError) and issubclass(UnsupportedDtypeError, ValueError)


# --- coefficient dtypes -------------------------------------------------------------------

# (input dtype, approximation dtype, detail dtype) for lossless mode, as documented.
LOSSLESS_DTYPES = [
    (np.uint8, np.uint8, np.int16),
    (np.int8, np.int8, np.int16),
    (np.uint16, np.uint16, np.int32),
    (np.int16, np.int16, np.int32),
    (np.uint32, np.uint32, np.int64),
    (np.int32, np.int32, np.int64),
    (np.uint64, np.int64, np.int64),  # cannot grow: wrap-around (mod 2**64) lifting
    (np.int64, np.int64, np.int64),
    (np.float16, np.int16, np.int32),  # order-preserving bit map to int16
    (np.float32, np.int32, np.int64),
    (np.float64, np.int64, np.int64),
]


@pytest.mark.parametrize("dtype, approx_dtype, detail_dtype", LOSSLESS_DTYPES)
@pytest.mark.parametrize("shape", [(6,), (6, 5), (6, 5, 3)])
def test_coefficient_dtypes(dtype, approx_dtype, detail_dtype, shape):
    p = haarvol.plan(shape, 1, dtype)
    assert (p.approx_dtype, p.detail_dtype) == (np.dtype(approx_dtype), np.dtype(detail_dtype))
    for backend in ("numpy", "compiled"):
        dec = haarvol.forward(np.ones(shape, dtype), 1, backend=backend)
        assert dec.approx.dtype == approx_dtype
        assert all(b.dtype == detail_dtype for b in dec.details[0].values())
        # inverse returns the input dtype at every level
        assert haarvol.inverse(dec, 0, backend=backend).dtype == dtype
        assert haarvol.inverse(dec, 1, backend=backend).dtype == dtype
    pa = haarvol.plan(shape, 1, dtype, mode="average")
    assert (pa.approx_dtype, pa.detail_dtype) == (np.dtype(np.float64), np.dtype(np.float64))
    dec = haarvol.forward(np.ones(shape, dtype), 1, mode="average")
    assert dec.approx.dtype == np.float64
    assert all(b.dtype == np.float64 for b in dec.details[0].values())
    assert haarvol.inverse(dec).dtype == np.float64


@pytest.mark.parametrize("dtype", [">i2", ">u4", ">f4", ">f8", "<i2"])
def test_non_native_dtypes_plan_native_coefficients(dtype):
    p = haarvol.plan((4, 4), 1, dtype)
    native = np.dtype(dtype).newbyteorder("=")
    expected = {d: (a, dd) for d, a, dd in LOSSLESS_DTYPES}[native.type]
    assert (p.approx_dtype, p.detail_dtype) == (np.dtype(expected[0]), np.dtype(expected[1]))


@pytest.mark.parametrize("n_axes", range(1, 10))
@pytest.mark.parametrize("dtype", [np.uint8, np.int8])
def test_detail_dtype_grows_with_axes(n_axes, dtype):
    """A detail needs bits + n_axes signed bits; extreme data shows that this is enough.

    A 2x...x2 checkerboard of the dtype's min/max makes the all-high subband reach
    +-(max - min) * 2**(n_axes - 1), the largest magnitude n_axes nested differences of
    floor-averaged values can have; lossless round trip proves nothing overflowed.
    """
    bits = 8
    need = bits + n_axes
    expected = next(t for t in (np.int16, np.int32, np.int64) if np.iinfo(t).bits >= need)
    shape = (2,) * n_axes
    p = haarvol.plan(shape, 1, dtype)
    assert p.detail_dtype == expected
    info = np.iinfo(dtype)
    board = np.where(np.indices(shape).sum(axis=0) % 2 == 0, info.max, info.min).astype(dtype)
    dec = haarvol.forward(board, 1, backend="numpy")
    top_band = dec.details[0]["d" * n_axes]
    assert abs(int(top_band.astype(np.int64).ravel()[0])) == (int(info.max) - int(info.min)) * 2 ** (n_axes - 1)
    np.testing.assert_array_equal(haarvol.inverse(dec, backend="numpy"), board)

"""The Haar transform itself: exactness, backends, the lossless approximation and its bound.

Lossless mode is checked bit for bit (tolerance 0: it is integer lifting). Average mode
is checked against a bound derived below. The reference computations in this file
(floor averages with Python integers, exact float64 block averages) never call haarvol.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

import haarvol
import haarvol.io
from haarvol.errors import HaarvolError, InvalidInputError, LevelError, UnsupportedDtypeError

INT_DTYPES = [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64]
FLOAT_DTYPES = [np.float16, np.float32, np.float64]
BACKENDS = ["numpy", "compiled"]
MAX_AXIS = 70

SLOW_DATA = [HealthCheck.too_slow, HealthCheck.data_too_large]
PROP = settings(max_examples=150, deadline=None, suppress_health_check=SLOW_DATA)
PROP_SMALL = settings(max_examples=80, deadline=None, suppress_health_check=SLOW_DATA)


def uint_of(dtype) -> np.dtype:
    return np.dtype(f"u{np.dtype(dtype).itemsize}")


def bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Same shape and the same bit pattern in every element (NaN payloads included)."""
    same_layout = a.shape == b.shape and a.dtype.itemsize == b.dtype.itemsize
    return same_layout and np.array_equal(a.view(uint_of(a.dtype)), b.view(uint_of(b.dtype)))


def assert_same_decomposition(d1, d2, same_input_dtype=True):
    if same_input_dtype:
        assert d1.plan == d2.plan
    else:  # e.g. '<i2' and '>i2' inputs: the coefficients' plan is the same
        assert (d1.plan.shape, d1.plan.levels, d1.plan.approx_dtype, d1.plan.detail_dtype) == (
            d2.plan.shape, d2.plan.levels, d2.plan.approx_dtype, d2.plan.detail_dtype)
    assert d1.approx.dtype == d2.approx.dtype and d1.approx.shape == d2.approx.shape
    np.testing.assert_array_equal(d1.approx, d2.approx)
    assert len(d1.details) == len(d2.details)
    for k, (b1, b2) in enumerate(zip(d1.details, d2.details), start=1):
        assert b1.keys() == b2.keys(), k
        for key in b1:
            assert b1[key].dtype == b2[key].dtype and b1[key].shape == b2[key].shape, (k, key)
            np.testing.assert_array_equal(b1[key], b2[key], err_msg=f"cycle {k} band {key}")


# --- integer contents ------------------------------------------------------------------

CONTENTS = ["min", "max", "zero", "checker", "random", "ramp", "wrap_ramp"]


def windows(dtype, bounded64: bool) -> list[tuple[int, int]]:
    """(lo, width) value windows; width is a power of two.

    Full range normally. With ``bounded64`` a 64-bit dtype gets windows of width 2**63
    (range < 2**63, where the documented floor-average property holds), including ones
    that straddle 0 (int64) and 2**63 (uint64, the int64 view's wrap point).
    """
    info = np.iinfo(dtype)
    if bounded64 and info.bits == 64:
        w = 2**63
        return [(int(info.min), w), (int(info.max) - w + 1, w), (int(info.min) + 2**62, w)]
    return [(int(info.min), 2**info.bits)]


def build_int(dtype, shape, kind, seed=0, window=0, bounded64=False) -> np.ndarray:
    dtype = np.dtype(dtype)
    info = np.iinfo(dtype)
    lo, width = windows(dtype, bounded64)[window % len(windows(dtype, bounded64))]
    hi = lo + width - 1
    size = math.prod(shape)
    rng = np.random.default_rng(seed)
    if kind == "min":
        return np.full(shape, info.min, dtype)
    if kind == "max":
        return np.full(shape, info.max, dtype)
    if kind == "zero":
        return np.zeros(shape, dtype)
    if kind == "checker":
        return np.where(np.indices(shape).sum(axis=0) % 2 == 0, dtype.type(hi), dtype.type(lo)).astype(dtype)
    if kind == "random":
        return rng.integers(lo, hi, size=shape, dtype=dtype, endpoint=True)
    idx = np.arange(size, dtype=np.uint64)
    if kind == "ramp":  # monotone from lo towards hi
        start, step = 0, max(1, (width - 1) // max(1, size - 1))
    else:  # "wrap_ramp": random start and step, wrapping inside the window
        start, step = (int(v) for v in rng.integers(0, 2**64 - 1, size=2, dtype=np.uint64, endpoint=True))
    offset = (np.uint64(start) + np.uint64(step) * idx) & np.uint64(width - 1)
    values = offset + np.uint64(lo % 2**64)  # wraps mod 2**64; truncation below maps into the dtype
    return values.astype(uint_of(dtype)).view(dtype).reshape(shape)


# Axis lengths 1..70, with odd/even neighbours of powers of two drawn more often; the
# number of axes (1..3) is drawn uniformly.
axis_lengths = st.one_of(st.integers(1, MAX_AXIS),
                         st.sampled_from([1, 2, 3, 15, 16, 17, 31, 32, 33, 63, 64, 65, 69, 70]))
shapes = st.integers(1, 3).flatmap(lambda n: st.tuples(*[axis_lengths] * n))


@st.composite
def int_cases(draw, dtypes=tuple(INT_DTYPES), bounded64=False):
    dtype = np.dtype(draw(st.sampled_from(dtypes)))
    shape = draw(shapes)
    levels = draw(st.integers(0, haarvol.max_levels(shape)))
    kind = draw(st.sampled_from(CONTENTS))
    seed = draw(st.integers(0, 2**32 - 1))
    window = draw(st.integers(0, 2))
    return build_int(dtype, shape, kind, seed, window, bounded64), levels


def case(dtype, shape, kind, levels=None, seed=0, window=0, bounded64=False):
    data = build_int(dtype, shape, kind, seed, window, bounded64)
    return data, haarvol.max_levels(shape) if levels is None else levels


# Explicit examples: 1x1xN and Nx1x1 shapes; (69, 70, 70) of a wide dtype, so that the
# numpy path works in several slabs with an odd last slab; full-range 64-bit data.
INT_EXAMPLES = [
    case(np.uint8, (1, 1, 67), "random"),
    case(np.int16, (67, 1, 1), "checker"),
    case(np.uint64, (1, 70, 1), "random"),
    case(np.int64, (69, 70, 70), "random"),
    case(np.uint32, (70, 70, 70), "checker"),
    case(np.uint64, (2,), "checker"),
    case(np.int8, (1,), "min"),
    case(np.int32, (70, 1, 69), "wrap_ramp", levels=3),
]


def with_examples(examples):
    def deco(f):
        for ex in examples:
            f = example(case=ex)(f)
        return f

    return deco


# --- the seed thesis' example ------------------------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_thesis_example(backend):
    data = [7, 5, 3, 9, 3, 7, 5, 3]
    dec = haarvol.forward(np.array(data), 1, mode="average", backend=backend)
    np.testing.assert_array_equal(dec.approx, [6, 6, 5, 4])
    assert len(dec.details) == 1 and set(dec.details[0]) == {"d"}
    np.testing.assert_array_equal(dec.details[0]["d"], [1, -3, -2, 1])
    np.testing.assert_array_equal(haarvol.inverse(dec, backend=backend), data)
    np.testing.assert_array_equal(haarvol.inverse(dec, 1, backend=backend), [6, 6, 5, 4])


# --- lossless integers: round trip and backend agreement ----------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
@PROP
@given(case=int_cases())
@with_examples(INT_EXAMPLES)
def test_lossless_roundtrip_integers(case, backend):
    data, levels = case
    before = data.copy()
    dec = haarvol.forward(data, levels, backend=backend)
    out = haarvol.inverse(dec, backend=backend)
    assert out.dtype == data.dtype and out.shape == data.shape
    np.testing.assert_array_equal(out, data)  # tolerance 0: integer lifting is exact
    np.testing.assert_array_equal(data, before)  # the input is not modified


@PROP
@given(case=int_cases())
@with_examples(INT_EXAMPLES)
def test_compiled_coefficients_equal_numpy(case):
    data, levels = case
    dn = haarvol.forward(data, levels, backend="numpy")
    dc = haarvol.forward(data, levels, backend="compiled")
    assert_same_decomposition(dn, dc)
    # every level reconstructs identically, also across backends
    for k in range(levels + 1):
        ref = haarvol.inverse(dn, k, backend="numpy")
        np.testing.assert_array_equal(haarvol.inverse(dc, k, backend="compiled"), ref)
        np.testing.assert_array_equal(haarvol.inverse(dn, k, backend="compiled"), ref)


# --- the lossless approximation, against Python integers ----------------------------------


def ref_floor_approx(data: np.ndarray, k: int) -> np.ndarray:
    """k cycles of pairwise floor averages with Python ints; axes last first; odd tail carried."""
    a = data.astype(object)  # Python ints: exact, no wrap-around
    for _ in range(k):
        for axis in reversed(range(a.ndim)):
            n = a.shape[axis]
            if n == 1:
                continue
            m = n // 2
            even = a.take(range(0, 2 * m, 2), axis=axis)
            odd = a.take(range(1, 2 * m, 2), axis=axis)
            low = (even + odd) // 2  # Python floor division: floor((a + b) / 2)
            if n % 2:
                low = np.concatenate([low, a.take([n - 1], axis=axis)], axis=axis)
            a = low
    return a


@PROP_SMALL
@given(case=int_cases(bounded64=True))
@with_examples(
    [
        case(np.uint64, (1, 1, 67), "random", window=2, bounded64=True),  # straddles 2**63
        case(np.int64, (67, 1, 1), "checker", window=2, bounded64=True),  # straddles 0
        case(np.uint64, (9, 1, 33), "checker", window=1, bounded64=True),
        case(np.int8, (37, 5, 21), "random"),
        case(np.uint16, (70, 3, 65), "wrap_ramp"),
    ]
)
def test_lossless_approximation_is_iterated_floor_average(case):
    # 64-bit data keeps its range < 2**63 (bounded64): the documented condition for the
    # approximation to be the floor average (otherwise it wraps modulo 2**64).
    data, levels = case
    decs = {b: haarvol.forward(data, levels, backend=b) for b in BACKENDS}
    for k in range(levels + 1):
        expected = ref_floor_approx(data, k).astype(data.dtype)  # in range: averages stay in range
        for b, dec in decs.items():
            got = haarvol.inverse(dec, k, backend=b)
            assert got.dtype == data.dtype
            np.testing.assert_array_equal(got, expected, err_msg=f"level {k}, backend {b}")


# --- the error bound of the lossless approximation ----------------------------------------
#
# Derivation. One floor step computes floor((a + b) / 2) = (a + b) / 2 - f with f = 0 or
# f = 1/2 exactly (1/2 when a + b is odd). So a step's loss is in [-1/2, 0] -- closed: the
# value -1/2 is attained (e.g. a = 0, b = 1), it is not "< 1/2". If the inputs a, b carry
# errors e_a, e_b relative to the exact means of what they summarise, the output carries
# (e_a + e_b) / 2 - f: averaging never grows an error, each step can add at most 1/2. By
# induction, after s floor steps the error is in [-s/2, 0]. A level-k voxel of a d-axis
# volume went through s = k*d floor steps (one per axis per cycle), hence
#
#     -(k * d) / 2  <=  approx_k - mean  <=  0,
#
# where mean is the exact mean of the 2**k x ... x 2**k block it summarises. Both ends are
# attained (0 by even data; -k*d/2 by the construction in test_bound_is_attained), so the
# interval cannot be tightened. Near odd edges a carried sample skips a step (adding no
# error) but is then weighted more than its neighbours: such a voxel is not the plain mean
# of its clipped block, but the same bound holds against the *un-floored* iterated average
# with the same carries (the same recursion with f = 0), which we compute exactly in
# float64 (uint8 data, at most 8 + k*d < 53 bits: every value is exact).


def exact_average_cycle(x: np.ndarray) -> np.ndarray:
    """One cycle of un-floored pairwise averages in float64, axes last first, tails carried."""
    for axis in reversed(range(x.ndim)):
        n = x.shape[axis]
        if n == 1:
            continue
        m = n // 2
        low = (x.take(range(0, 2 * m, 2), axis=axis) + x.take(range(1, 2 * m, 2), axis=axis)) / 2
        if n % 2:
            low = np.concatenate([low, x.take([n - 1], axis=axis)], axis=axis)
        x = low
    return x


MRI_PATHS = [
    Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.nii.gz",
    Path("/usr/share/mricron/templates/ch2.nii.gz"),  # the same Colin27 template (mricron)
]


def read_volume(path: Path) -> np.ndarray:
    return np.asarray(haarvol.io.open_volume(path)[...])


@pytest.fixture(scope="module")
def mri() -> np.ndarray:
    for path in MRI_PATHS:
        if path.exists():
            data = read_volume(path)
            assert data.dtype == np.uint8 and data.shape == (181, 217, 181), (path, data.dtype, data.shape)
            return data
    pytest.fail(f"no Colin27 MRI found at any of {[str(p) for p in MRI_PATHS]}")


def test_lossless_approximation_bound_on_mri(mri):
    data = mri
    d = data.ndim
    levels = 7  # 2**7 = 128 <= 181: every tested level has at least one full block per axis
    dec = haarvol.forward(data, levels)
    x = data.astype(np.float64)
    exact = x
    for k in range(1, levels + 1):
        approx = haarvol.inverse(dec, k).astype(np.float64)
        exact = exact_average_cycle(exact)
        bound = k * d / 2
        # whole volume, edges included, against the un-floored average with the same carries
        err = approx - exact
        assert err.max() <= 0 and err.min() >= -bound, (k, err.min(), err.max())
        # interior: blocks of 2**k per axis lying wholly inside are plain block means
        b = 2**k
        nz, ny, nx = (n // b for n in data.shape)
        block_mean = x[: nz * b, : ny * b, : nx * b].reshape(nz, b, ny, b, nx, b).mean(axis=(1, 3, 5))
        np.testing.assert_array_equal(exact[:nz, :ny, :nx], block_mean)  # exact in float64 (dyadic)
        inner = approx[:nz, :ny, :nx] - block_mean
        assert inner.max() <= 0 and inner.min() >= -bound, (k, inner.min(), inner.max())
        print(f"level {k}: bound -{bound}; interior {inner.shape} error in [{inner.min()}, {inner.max()}], "
              f"whole volume error in [{err.min()}, {err.max()}]")


def worst_case_block(k: int, d: int) -> np.ndarray:
    """A (2**k,)*d uint8 block in which every one of the k*d floor steps discards 1/2.

    Recursively a subtree with result t is (subtree with result t + 1, subtree with result
    t): their sum 2t + 1 is odd, so the floor loses 1/2 and gives t. The tree is laid out on
    the axes the way the transform pairs samples: the last step (the root) is the z step of
    cycle k, which pairs by bit k-1 of z; then y, then x; then cycle k-1, and so on.
    """
    s = k * d

    def build(depth, t):
        return [t] if depth == 0 else build(depth - 1, t + 1) + build(depth - 1, t)

    block = np.zeros((2**k,) * d, np.uint8)
    for leaf, value in enumerate(build(s, 0)):
        coord = [0] * d
        bit = s - 1
        for c in reversed(range(k)):
            for a in range(d):
                if leaf >> bit & 1:
                    coord[a] |= 1 << c
                bit -= 1
        block[tuple(coord)] = value
    return block


@pytest.mark.parametrize("k, d", [(1, 1), (3, 1), (1, 3), (2, 3), (2, 2)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_bound_is_attained(k, d, backend):
    block = worst_case_block(k, d)
    approx = haarvol.inverse(haarvol.forward(block, k, backend=backend), k, backend=backend)
    assert approx.size == 1
    error = float(approx.ravel()[0]) - block.astype(np.float64).mean()
    assert error == -(k * d) / 2  # exactly the lower end of the bound


# --- floats, lossless: every bit pattern survives -----------------------------------------


def special_bits(dtype) -> np.ndarray:
    """Bit patterns of NaNs with payloads (quiet and signalling), +-Inf, +-0, subnormals,
    the smallest normal, the largest finite, 1.0 -- each with both signs."""
    fi = np.finfo(dtype)
    w, m, e = np.dtype(dtype).itemsize * 8, fi.nmant, fi.nexp
    sign, exp_all, quiet = 1 << (w - 1), ((1 << e) - 1) << m, 1 << (m - 1)
    one = int(np.array(1, dtype).view(uint_of(dtype)))
    positive = [
        0, 1, (1 << m) - 1, 1 << m, exp_all - 1, exp_all, one,
        exp_all | quiet, exp_all | quiet | 1, exp_all | quiet | (quiet - 1), exp_all | quiet | 0x5,
        exp_all | 1, exp_all | (quiet - 1), exp_all | 0x3,  # signalling NaNs (payload != 0)
    ]
    return np.array(positive + [p | sign for p in positive], dtype=uint_of(dtype)).view(dtype)


def test_special_bits_are_what_they_claim():
    for dtype in FLOAT_DTYPES:
        v = special_bits(dtype)
        fi = np.finfo(dtype)
        with np.errstate(invalid="ignore"):
            assert np.isnan(v).sum() == 14 and np.isposinf(v).sum() == 1 and np.isneginf(v).sum() == 1
            assert fi.max in v and -fi.max in v and fi.tiny in v
            assert np.any((v != 0) & (np.abs(v) < fi.tiny))  # subnormals
            assert np.signbit(v[(v == 0)]).tolist() == [False, True]
        assert len(set(v.view(uint_of(dtype)).tolist())) == v.size  # all distinct payloads


FLOAT_KINDS = ["bits", "specials", "mixed", "const"]


def build_float(dtype, shape, kind, seed=0) -> np.ndarray:
    dtype = np.dtype(dtype)
    rng = np.random.default_rng(seed)
    specials = special_bits(dtype)
    if kind == "bits":  # any bit pattern: includes NaNs with random payloads
        top = 2 ** (dtype.itemsize * 8) - 1
        return rng.integers(0, top, size=shape, dtype=uint_of(dtype), endpoint=True).view(dtype)
    if kind == "specials":
        return rng.choice(specials, size=shape)
    if kind == "const":  # one special value everywhere, filled as bits (no float conversion)
        pattern = specials.view(uint_of(dtype))[rng.integers(specials.size)]
        return np.full(shape, pattern, uint_of(dtype)).view(dtype)
    values = (rng.standard_normal(shape) * 2.0 ** rng.integers(-20, 10, shape)).astype(dtype)
    mask = rng.random(shape) < 0.2
    values[mask] = rng.choice(specials, size=int(mask.sum()))
    return values


@st.composite
def float_cases(draw):
    dtype = np.dtype(draw(st.sampled_from(FLOAT_DTYPES)))
    shape = draw(shapes)
    levels = draw(st.integers(0, haarvol.max_levels(shape)))
    kind = draw(st.sampled_from(FLOAT_KINDS))
    seed = draw(st.integers(0, 2**32 - 1))
    return build_float(dtype, shape, kind, seed), levels


FLOAT_EXAMPLES = [
    (build_float(dt, shape, kind, 1), haarvol.max_levels(shape))
    for dt in FLOAT_DTYPES
    for shape, kind in [((28,), "specials"), ((1, 1, 40), "bits"), ((40, 1, 1), "mixed"), ((5, 6, 7), "const")]
]


@pytest.mark.parametrize("backend", BACKENDS)
@PROP
@given(case=float_cases())
@with_examples(FLOAT_EXAMPLES)
def test_lossless_roundtrip_floats_bit_exact(case, backend):
    data, levels = case
    before = data.copy()
    dec = haarvol.forward(data, levels, backend=backend)
    for k in range(levels + 1):
        out = haarvol.inverse(dec, k, backend=backend)
        assert out.dtype == data.dtype and out.shape == dec.plan.approx_shape(k)
    out = haarvol.inverse(dec, backend=backend)
    assert bits_equal(out, data)  # tolerance 0, compared as same-width unsigned ints
    assert bits_equal(data, before)


@PROP_SMALL
@given(case=float_cases())
@with_examples(FLOAT_EXAMPLES[:4])
def test_compiled_float_coefficients_equal_numpy(case):
    data, levels = case
    dn = haarvol.forward(data, levels, backend="numpy")
    dc = haarvol.forward(data, levels, backend="compiled")
    assert_same_decomposition(dn, dc)
    for k in range(levels + 1):
        assert bits_equal(haarvol.inverse(dc, k, backend="compiled"), haarvol.inverse(dn, k, backend="numpy"))


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_every_special_value_round_trips_at_every_level(dtype, backend):
    specials = special_bits(dtype)
    n = specials.size
    for data in [specials, np.broadcast_to(specials, (4, n)).copy(),
                 np.broadcast_to(specials[:, None, None], (n, 3, 2)).copy()]:
        shape = data.shape
        for levels in range(haarvol.max_levels(shape) + 1):
            out = haarvol.inverse(haarvol.forward(data, levels, backend=backend), backend=backend)
            assert bits_equal(out, data), (shape, levels)


# --- average mode: reconstruction error ----------------------------------------------------
#
# Average mode computes low = (a + b) / 2 and high = (a - b) / 2 in float64 and inverts with
# a = low + high, b = low - high. Let u = 2**-53 (unit round-off), M = max |x|, s = k * d
# the number of steps (k cycles, d axes) and T = 1 + k * (2**d - 1).
#
# * Exactness for integer data of at most B bits: every forward value is m / 2**j with j <= s
#   and |m| < 2**(B + s) (lows are averages, highs half differences, both within the input
#   range), and the inverse recovers those same values exactly; all are exact in float64 when
#   B + s <= 53. So for int8..uint32 and s <= 21 (all shapes here: 7 cycles x 3 axes) the
#   reconstruction must be exact: tolerance 0.
# * General bound (floats, 64-bit ints): halving is exact, so each forward step rounds once
#   (error <= u * M, every exact intermediate is bounded by M) and averaging does not grow
#   the incoming error: coefficient errors <= s * u * M. Each output voxel is the sum of T
#   coefficients with signs +-1 (the approximation plus 2**d - 1 details per cycle), so that
#   becomes <= T * s * u * M. The inverse rounds each of the 2**d - 1 intermediate values of
#   a cycle that a voxel depends on once (<= u * M each), adding k * (2**d - 1) * u * M:
#
#       |inverse(forward(x)) - x| <= (T * s + k * (2**d - 1)) * u * M  (+ second order terms)
#
#   We allow a relative 1e-6 for the second-order terms and the same count of 2**-1075
#   (half the smallest subnormal) for halvings that underflow. float64 data is kept below
#   2**1000 in magnitude: the library's (a + b) / 2 overflows to inf for |a + b| > max.


def average_bound(levels: int, n_axes: int, scale: float) -> float:
    u = 2.0**-53
    inner = 2**n_axes - 1
    count = (1 + levels * inner) * levels * n_axes + levels * inner
    # each rounding also loses up to half a subnormal unit, 2**-1075: that is not a
    # float64, so count * 2**-1075 is rounded up to whole units, ceil(count / 2) * 2**-1074
    return count * u * scale * (1 + 1e-6) + (count + 1) // 2 * 2.0**-1074


@PROP
@given(case=int_cases())
@with_examples(INT_EXAMPLES)
def test_average_mode_integers(case):
    data, levels = case
    dec = haarvol.forward(data, levels, mode="average")
    out = haarvol.inverse(dec)
    assert out.dtype == np.float64 and out.shape == data.shape
    reference = data.astype(np.float64)  # the mode's documented domain
    bits = data.dtype.itemsize * 8
    steps = levels * data.ndim
    if bits + steps <= 53:
        np.testing.assert_array_equal(out, reference)  # exact: see the derivation above
        # the level-k approximation is the exact (un-floored) iterated average
        exact = reference
        for k in range(1, levels + 1):
            exact = exact_average_cycle(exact)
            np.testing.assert_array_equal(haarvol.inverse(dec, k), exact)
    else:
        error = np.abs(out - reference).max()
        assert error <= average_bound(levels, data.ndim, np.abs(reference).max())


def build_finite_float(dtype, shape, kind, seed) -> np.ndarray:
    dtype = np.dtype(dtype)
    fi = np.finfo(dtype)
    rng = np.random.default_rng(seed)
    top = {2: 15, 4: 127, 8: 1000}[dtype.itemsize]  # float64 kept < 2**1000 (see above)
    low = int(fi.minexp) - int(fi.nmant)  # down into the subnormals
    if kind == "wide":
        values = rng.uniform(-1, 1, shape) * 2.0 ** rng.integers(low, top, shape)
    elif kind == "normal":
        values = rng.standard_normal(shape) * 1000
    else:  # "extremes": largest finite (float64: 2**1000), smallest normal/subnormal, zeros
        big = float(fi.max) if dtype.itemsize < 8 else 2.0**1000
        values = rng.choice(np.array([big, -big, float(fi.tiny), 2.0**low, 0.0, -0.0, 1.0]), size=shape)
    return values.astype(dtype)


@PROP
@given(
    dtype=st.sampled_from(FLOAT_DTYPES),
    shape=shapes,
    kind=st.sampled_from(["wide", "normal", "extremes"]),
    seed=st.integers(0, 2**32 - 1),
    data=st.data(),
)
def test_average_mode_floats_error_bound(dtype, shape, kind, seed, data):
    levels = data.draw(st.integers(0, haarvol.max_levels(shape)), label="levels")
    x = build_finite_float(dtype, shape, kind, seed)
    out = haarvol.inverse(haarvol.forward(x, levels, mode="average"))
    assert out.dtype == np.float64 and np.isfinite(out).all()
    reference = x.astype(np.float64)
    error = np.abs(out - reference).max()
    assert error <= average_bound(levels, len(shape), np.abs(reference).max()), (error, levels)


# --- channel axis ---------------------------------------------------------------------------


@pytest.mark.parametrize("spatial", [(7, 9, 5), (1, 1, 13), (6, 11), (33,), (16, 16, 16)])
@pytest.mark.parametrize("channel_axis", [-1, 0])
@pytest.mark.parametrize("backend", BACKENDS)
def test_rgba_channel_axis(spatial, channel_axis, backend):
    rng = np.random.default_rng(len(spatial) * 7 + channel_axis)
    shape = spatial + (4,) if channel_axis == -1 else (4,) + spatial
    data = rng.integers(0, 256, size=shape, dtype=np.uint8)
    alpha = [slice(None)] * data.ndim
    alpha[channel_axis] = 3
    data[tuple(alpha)] = 255  # an extreme constant channel too (opaque alpha)
    levels = haarvol.max_levels(spatial)
    assert haarvol.max_levels(shape, channel_axis) == levels
    dec = haarvol.forward(data, levels, channel_axis=channel_axis, backend=backend)
    np.testing.assert_array_equal(haarvol.inverse(dec, backend=backend), data)
    ax = channel_axis % data.ndim
    for c in range(4):
        alone = haarvol.forward(np.take(data, c, axis=ax), levels, backend=backend)
        np.testing.assert_array_equal(np.take(dec.approx, c, axis=ax), alone.approx)
        for k in range(1, levels + 1):
            assert dec.details[k - 1].keys() == alone.details[k - 1].keys()
            for key, band in dec.details[k - 1].items():
                np.testing.assert_array_equal(np.take(band, c, axis=ax), alone.details[k - 1][key],
                                              err_msg=f"{c} {k} {key}")
        for k in range(levels + 1):
            np.testing.assert_array_equal(
                np.take(haarvol.inverse(dec, k, backend=backend), c, axis=ax),
                haarvol.inverse(alone, k, backend=backend),
            )


# --- refused inputs ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "array",
    [
        np.ones((4, 4), np.complex128),
        np.ones(4, np.complex64),
        np.array([1, 2, 3], dtype=object),
        np.array(["a", "b"]),
        np.array([b"a", b"b"]),
        np.array([True, False, True]),  # kind 'b' is refused, not treated as 0/1
        np.array(["2020-01-01"], dtype="M8[D]"),
        np.array([1, 2], dtype="m8[s]"),
        np.zeros(4, dtype=[("a", "u1"), ("b", "u1")]),
        np.zeros(4, np.longdouble),
    ],
    ids=lambda a: str(a.dtype),
)
def test_refused_dtypes(array):
    with pytest.raises(UnsupportedDtypeError) as info:
        haarvol.forward(array, 1)
    assert str(array.dtype) in str(info.value)
    assert isinstance(info.value, TypeError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize("shape", [(0,), (0, 4), (3, 0, 2)])
def test_refused_empty(shape):
    with pytest.raises(InvalidInputError, match="empty"):
        haarvol.forward(np.zeros(shape, np.uint8), 0)


def test_refused_zero_dimensional_and_odd_objects():
    with pytest.raises(InvalidInputError):
        haarvol.forward(np.array(5, np.int16), 0)
    with pytest.raises(InvalidInputError):
        haarvol.forward(np.float32(1.5), 0)
    with pytest.raises(InvalidInputError):
        haarvol.forward([[1, 2], [3]], 1)  # ragged
    # a plain nested list of ints is accepted like np.asarray would
    np.testing.assert_array_equal(haarvol.inverse(haarvol.forward([[1, 2], [3, 4]], 1)), [[1, 2], [3, 4]])


def test_refused_levels_modes_backends():
    data = np.arange(10, dtype=np.int16)
    for bad in (5, -1, 2.0, True):  # max_levels((10,)) == 4
        with pytest.raises(LevelError):
            haarvol.forward(data, bad)
    with pytest.raises(InvalidInputError, match="mode"):
        haarvol.forward(data, 1, mode="lossy")
    with pytest.raises(InvalidInputError, match="backend"):
        haarvol.forward(data, 1, backend="cuda")
    dec = haarvol.forward(data, 2)
    with pytest.raises(InvalidInputError, match="backend"):
        haarvol.inverse(dec, backend="cuda")
    with pytest.raises(LevelError):
        haarvol.inverse(dec, 3)
    with pytest.raises(InvalidInputError):  # the kernel is lossless only
        haarvol.forward(data, 1, mode="average", backend="compiled")
    with pytest.raises(InvalidInputError):
        haarvol.inverse(haarvol.forward(data, 1, mode="average"), backend="compiled")
    with pytest.raises(InvalidInputError):
        haarvol.forward(data.reshape(2, 5), 1, channel_axis=2)
    assert issubclass(InvalidInputError, HaarvolError)


# --- byte order and memory layout ----------------------------------------------------------


def layouts(a: np.ndarray):
    yield "contiguous", a
    yield "[::2, ::-1]", a[::2, ::-1]
    yield "transposed", a.T
    yield "fortran", np.asfortranarray(a)
    yield "strided", a[1:, 3:11:3, ::-2]


@pytest.mark.parametrize("dtype", [">i2", ">u2", ">i4", ">u4", ">i8", ">u8", ">f2", ">f4", ">f8", "<u1", "<f4", "<i8"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_byte_order_and_layouts(dtype, backend):
    dtype = np.dtype(dtype)
    rng = np.random.default_rng(3)
    bits = rng.integers(0, 2 ** (dtype.itemsize * 8) - 1, size=(9, 12, 7), dtype=np.uint64, endpoint=True)
    if dtype.kind == "f":  # random bits plus every special value
        special = special_bits(dtype.newbyteorder("=")).view(uint_of(dtype))
        bits.ravel()[: special.size] = special
    native_bits = bits.astype(uint_of(dtype))  # the intended values' bit patterns, native order
    base = native_bits.view(dtype.newbyteorder("=")).astype(dtype)  # stored in the requested order
    stored_bits = uint_of(dtype).newbyteorder(dtype.byteorder)
    assert np.array_equal(base.view(stored_bits).astype(uint_of(dtype)), native_bits)
    for name, a in layouts(base):
        expected = a.view(uint_of(dtype).newbyteorder(dtype.byteorder)).astype(uint_of(dtype))
        for levels in sorted({0, 1, haarvol.max_levels(a.shape)}):
            out = haarvol.inverse(haarvol.forward(a, levels, backend=backend), backend=backend)
            # values and type are preserved; the result is in native byte order
            assert out.dtype.newbyteorder("=") == dtype.newbyteorder("="), (name, out.dtype)
            assert out.shape == a.shape
            out_bits = out.view(uint_of(out.dtype).newbyteorder(out.dtype.byteorder)).astype(uint_of(dtype))
            assert np.array_equal(out_bits, expected), (name, levels)


def test_byte_order_gives_same_coefficients():
    rng = np.random.default_rng(4)
    a = rng.integers(-(2**15), 2**15, size=(6, 7, 8), dtype=np.int16)
    for backend in BACKENDS:
        native = haarvol.forward(a, 2, backend=backend)
        assert_same_decomposition(native, haarvol.forward(a.astype(">i2"), 2, backend=backend), False)
        assert_same_decomposition(native, haarvol.forward(a.T.copy().T, 2, backend=backend))


@pytest.mark.parametrize("shape", [(1001, 33, 35), (1500, 700), (2**20 + 3,), (803, 41, 3, 4)])
def test_numpy_slabs_agree_with_kernel(shape):
    # The numpy path works in ~1 MiB slabs along axis 0; these shapes give several slabs
    # with an odd last one, for uint8 (the dtype with the most planes per slab).
    channel_axis = -1 if len(shape) == 4 else None
    data = build_int(np.uint8, shape, "random", seed=5)
    levels = min(3, haarvol.max_levels(shape, channel_axis))
    dn = haarvol.forward(data, levels, channel_axis=channel_axis, backend="numpy")
    dc = haarvol.forward(data, levels, channel_axis=channel_axis, backend="compiled")
    assert_same_decomposition(dn, dc)
    for k in range(levels + 1):
        np.testing.assert_array_equal(haarvol.inverse(dn, k, backend="numpy"),
                                      haarvol.inverse(dc, k, backend="compiled"))
    np.testing.assert_array_equal(haarvol.inverse(dn, backend="numpy"), data)


# --- returned buffers are the caller's own -------------------------------------------------


def all_buffers(dec):
    yield dec.approx
    for bands in dec.details:
        yield from bands.values()


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint32, np.int64, np.uint64, np.float16, np.float32,
                                   np.float64, ">i2"])
@pytest.mark.parametrize("mode", ["lossless", "average"])
@pytest.mark.parametrize("channel_axis", [None, -1])
@pytest.mark.parametrize("backend", ["numpy", "auto"])
def test_inverse_does_not_share_decomposition_memory(dtype, mode, channel_axis, backend):
    rng = np.random.default_rng(6)
    data = rng.integers(0, 100, size=(6, 5, 4)).astype(dtype)
    top = haarvol.max_levels(data.shape, channel_axis)
    for levels in (0, 1, top):
        dec = haarvol.forward(data, levels, mode=mode, channel_axis=channel_axis, backend=backend)
        assert not any(np.shares_memory(data, b) for b in all_buffers(dec))
        for level in range(levels + 1):
            out = haarvol.inverse(dec, level, backend=backend)
            assert not any(np.shares_memory(out, b) for b in all_buffers(dec)), (levels, level)
        # writing into the returned coarsest level must not change the decomposition
        out = haarvol.inverse(dec, levels, backend=backend)
        snapshot = [b.copy() for b in all_buffers(dec)]
        out[...] = 0
        for b, s in zip(all_buffers(dec), snapshot):
            assert bits_equal(b, s)
        np.testing.assert_array_equal(haarvol.inverse(dec, backend=backend), data)


def test_average_mode_survives_the_float64_extremes():
    """Sums near the float64 maximum must not overflow; a pair of equal subnormals must
    not flush to zero (halving before adding would). Subnormal differences can still
    lose their last bit, as (a - b) / 2 must round: that is average mode's measured error."""
    big, tiny = np.finfo(np.float64).max, np.nextafter(0.0, 1.0)
    x = np.array([big, big, -big, big])
    dec = haarvol.forward(x, 2, mode="average")
    assert np.isfinite(dec.approx).all() and np.isfinite(dec.details[0]["d"]).all()
    np.testing.assert_array_equal(haarvol.inverse(dec, 1), [big, 0.0])
    np.testing.assert_array_equal(haarvol.inverse(dec), x)
    pair = haarvol.forward(np.array([tiny, tiny]), 1, mode="average")
    np.testing.assert_array_equal(pair.approx, [tiny])
    np.testing.assert_array_equal(haarvol.inverse(pair), [tiny, tiny])

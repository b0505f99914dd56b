"""Exact error measurement for the lossy tests, independent of the quantiser's arithmetic:
integers as exact unsigned differences (the wrap-around subtraction of the smaller from
the larger is exact for 64-bit too), floats in float64 with every value near the bound
re-checked in exact rational arithmetic, non-finite values bit for bit."""

from __future__ import annotations

from fractions import Fraction

import numpy as np


def max_int_error(source: np.ndarray, restored: np.ndarray) -> int:
    """Exact ``max |source - restored|`` of two integer arrays of one dtype."""
    a, b = source.astype(np.uint64), restored.astype(np.uint64)  # modular: exact after the choice below
    diff = np.where(source >= restored, a - b, b - a)
    return int(diff.max()) if diff.size else 0


def assert_float_within(source: np.ndarray, restored: np.ndarray, bound: float) -> None:
    """Finite voxels within ``bound`` (exactly), non-finite ones bit for bit."""
    assert restored.dtype == source.dtype and restored.shape == source.shape
    finite = np.isfinite(source)
    bits = f"u{source.dtype.itemsize}"
    assert np.array_equal(source[~finite].view(bits), restored[~finite].view(bits)), "non-finite values changed"
    a, b = source[finite].astype(np.float64), restored[finite].astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        diff = np.abs(a - b)
    assert np.all(np.isfinite(restored[finite])), "a finite value came back non-finite"
    close = ~(diff <= bound * (1 - 1e-12))
    for x, y in zip(a[close], b[close]):  # the few near the bound: exactly
        assert abs(Fraction(float(x)) - Fraction(float(y))) <= Fraction(bound), (x, y, bound)

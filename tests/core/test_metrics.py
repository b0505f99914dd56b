"""Error figures near float64's range limits: no overflow, no crash, exact merges."""

from __future__ import annotations

import math

import numpy as np
import pytest

from haarvol.metrics import ErrorSums, error_stats


def reference_stats(ref: np.ndarray, est: np.ndarray, scale: float) -> tuple[float, float, float]:
    """max abs, RMSE and PSNR computed on data scaled down by ``scale`` (no overflow), scaled back."""
    r, e = ref / scale, est / scale
    diff = np.abs(r - e)
    rmse = math.sqrt(float(np.mean(diff**2)))
    return float(diff.max()) * scale, rmse * scale, 20 * math.log10((r.max() - r.min()) / rmse)


@pytest.mark.parametrize("magnitude", [1e10, 1e160, 1e300])
def test_huge_errors_are_scaled_instead_of_overflowing(magnitude: float) -> None:
    rng = np.random.default_rng(7)
    ref = rng.standard_normal((16, 8, 8)) * magnitude
    est = ref + rng.standard_normal(ref.shape) * magnitude / 4
    stats = error_stats(ref, est, slab=4)
    want = reference_stats(ref, est, 2.0**900 if magnitude > 1e150 else 1.0)
    assert math.isfinite(stats.rmse) and math.isfinite(stats.psnr)
    assert stats.max_abs == want[0]
    # float64 sums in two orders (slabs and whole): relative rounding of a few ulps per term
    assert stats.rmse == pytest.approx(want[1], rel=1e-12)
    assert stats.psnr == pytest.approx(want[2], rel=1e-12)


def test_merging_parts_of_different_scales_equals_adding_them_in_order() -> None:
    small = (np.array([1.0, 2.0, 3.0]), np.array([1.5, 2.0, 2.0]))
    huge = (np.array([1e300, -1e300]), np.array([0.0, 0.0]))
    whole = ErrorSums()
    whole.add(*small)
    whole.add(*huge)
    parts = [ErrorSums(), ErrorSums()]
    parts[0].add(*small)
    parts[1].add(*huge)
    merged = ErrorSums()
    for part in parts:
        merged.merge(part)
    assert merged == whole
    assert whole.scale_exp > 0 and whole.stats().max_abs == 1e300


def test_an_error_beyond_float64_is_infinite_not_a_crash() -> None:
    stats = error_stats(np.array([[[1.7e308]]]), np.array([[[-1.7e308]]]))
    assert stats.max_abs == math.inf and stats.rmse == math.inf and stats.psnr == -math.inf


def test_eight_bit_sums_stay_exact_integers() -> None:
    rng = np.random.default_rng(3)
    ref = rng.integers(0, 256, (32, 32, 32)).astype(np.uint8)
    est = (ref // 3 * 3).astype(np.uint8)
    sums = ErrorSums()
    sums.add(ref, est)
    assert sums.scale_exp == 0
    assert sums.squares == float(np.sum((ref.astype(np.int64) - est) ** 2))

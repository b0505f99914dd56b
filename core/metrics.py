"""Error figures of a level against the full-resolution data, and the per-level record
that the CLI, benchmarks and tests share."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ErrorStats", "LevelFigures", "error_stats", "expand"]


@dataclass(frozen=True)
class ErrorStats:
    """Voxel-space error: max absolute, root mean square, and PSNR in dB.

    PSNR uses the data's own value range (max - min) as the peak; it is infinite for an
    exact match. Only voxels finite in both arrays count.
    """

    max_abs: float
    rmse: float
    psnr: float


@dataclass(frozen=True)
class LevelFigures:
    """Bytes, seconds and error of one level of a progressive stream."""

    level: int
    shape: tuple[int, ...]
    level_nbytes: int       # bytes this level adds (the approximation for the coarsest)
    cumulative_nbytes: int  # bytes needed to reconstruct this level
    seconds: float          # time to reconstruct this level
    error: ErrorStats


def expand(approx: np.ndarray, shape: tuple[int, ...], factors: tuple[int, ...]) -> np.ndarray:
    """Upsample ``approx`` by repetition (``factors`` per axis) and crop to ``shape``."""
    out = approx
    for axis, factor in enumerate(factors):
        if factor > 1:
            out = np.repeat(out, factor, axis=axis)
    return out[tuple(slice(0, n) for n in shape)]


def error_stats(reference: np.ndarray, estimate: np.ndarray, *, slab: int = 16) -> ErrorStats:
    """Error of ``estimate`` against ``reference`` (same shape), in float64 slabs."""
    if reference.shape != estimate.shape:
        raise ValueError(f"shapes differ: {reference.shape} vs {estimate.shape}")
    max_abs = 0.0
    squares = 0.0
    count = 0
    low, high = math.inf, -math.inf
    for start in range(0, reference.shape[0], slab):
        ref = reference[start : start + slab].astype(np.float64)
        est = estimate[start : start + slab].astype(np.float64)
        finite = np.isfinite(ref) & np.isfinite(est)
        if not finite.all():
            ref, est = ref[finite], est[finite]
        if ref.size == 0:
            continue
        diff = np.abs(ref - est)
        max_abs = max(max_abs, float(diff.max()))
        squares += float(np.dot(diff.ravel(), diff.ravel()))
        count += diff.size
        low, high = min(low, float(ref.min())), max(high, float(ref.max()))
    rmse = math.sqrt(squares / count) if count else 0.0
    peak = high - low if count else 0.0
    if rmse == 0.0:
        psnr = math.inf
    elif peak == 0.0:
        psnr = -math.inf
    else:
        psnr = 20.0 * math.log10(peak / rmse)
    return ErrorStats(max_abs, rmse, psnr)

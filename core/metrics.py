"""Error figures of a level against the full-resolution data, and the per-level record
that the CLI, benchmarks and tests share."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ErrorStats", "ErrorSums", "LevelFigures", "error_stats", "level_error_sums", "levels_error_sums", "expand"]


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


def expand(approx: NDArray[Any], shape: tuple[int, ...], factors: tuple[int, ...]) -> NDArray[Any]:
    """Upsample ``approx`` by repetition (``factors`` per axis) and crop to ``shape``."""
    out = approx
    for axis, factor in enumerate(factors):
        if factor > 1:
            out = np.repeat(out, factor, axis=axis)
    return out[tuple(slice(0, n) for n in shape)]


@dataclass
class ErrorSums:
    """Running sums from which :class:`ErrorStats` follow; sums of parts (bricks, slabs)
    merge exactly in a fixed order, so serial and distributed runs agree to the bit.

    ``squares`` is the sum of ``(error * 2**-scale_exp)**2``: ``scale_exp`` stays 0 unless
    an error exceeds 2**500 (float64 data near its range limits), where plain squares
    would overflow; scaling by powers of two is exact, so ordinary data keep exact sums.
    """

    max_abs: float = 0.0
    squares: float = 0.0
    count: int = 0
    low: float = math.inf
    high: float = -math.inf
    scale_exp: int = 0

    def add(self, reference: NDArray[Any], estimate: NDArray[Any]) -> None:
        """Add the voxels of ``reference`` and ``estimate`` (same shape) finite in both."""
        if reference.dtype.kind in "iu" and estimate.dtype.kind in "iu" and max(
                reference.dtype.itemsize, estimate.dtype.itemsize) <= 2:
            # 8- and 16-bit data: exact integer arithmetic, several times faster than float64
            diff = np.abs(reference.astype(np.int32) - estimate.astype(np.int32))
            if diff.size:
                self.max_abs = max(self.max_abs, float(diff.max()))
                self.squares += math.ldexp(float(np.square(diff, dtype=np.int64).sum()), -2 * self.scale_exp)
                self.count += diff.size
                self.low = min(self.low, float(reference.min()))
                self.high = max(self.high, float(reference.max()))
            return
        with np.errstate(invalid="ignore"):  # a signalling NaN warns when cast; it stays NaN
            ref, est = reference.astype(np.float64), estimate.astype(np.float64)
        finite = np.isfinite(ref) & np.isfinite(est)
        if not finite.all():
            ref, est = ref[finite], est[finite]
        if ref.size == 0:
            return
        with np.errstate(over="ignore"):  # an error beyond float64's range is inf, and says so
            diff = np.abs(ref - est)
        largest = float(diff.max())
        self._rescale(math.frexp(largest)[1] if math.isfinite(largest) and largest > 2.0**500 else 0)
        self.max_abs = max(self.max_abs, largest)
        # numpy's pairwise sum, not a BLAS dot product, whose rounding depends on threads
        with np.errstate(over="ignore"):
            self.squares += float(np.square(np.ldexp(diff, -self.scale_exp)).sum())
        self.count += diff.size
        self.low, self.high = min(self.low, float(ref.min())), max(self.high, float(ref.max()))

    def _rescale(self, scale_exp: int) -> None:
        if scale_exp > self.scale_exp:
            self.squares = math.ldexp(self.squares, 2 * (self.scale_exp - scale_exp))
            self.scale_exp = scale_exp

    def merge(self, other: ErrorSums) -> None:
        self._rescale(other.scale_exp)
        self.max_abs = max(self.max_abs, other.max_abs)
        self.squares += math.ldexp(other.squares, 2 * (other.scale_exp - self.scale_exp))
        self.count += other.count
        self.low, self.high = min(self.low, other.low), max(self.high, other.high)

    def stats(self) -> ErrorStats:
        # in units of 2**scale_exp, where neither the mean square nor the peak overflows
        scaled_rmse = math.sqrt(self.squares / self.count) if self.count else 0.0
        scaled_peak = math.ldexp(self.high, -self.scale_exp) - math.ldexp(self.low, -self.scale_exp) \
            if self.count else 0.0
        rmse = math.ldexp(scaled_rmse, self.scale_exp) if math.isfinite(scaled_rmse) else math.inf
        if scaled_rmse == 0.0:
            psnr = math.inf
        elif scaled_peak == 0.0 or not math.isfinite(scaled_rmse):
            psnr = -math.inf
        else:
            psnr = 20.0 * math.log10(scaled_peak / scaled_rmse)
        return ErrorStats(self.max_abs, rmse, psnr)


def error_stats(reference: NDArray[Any], estimate: NDArray[Any], *, slab: int = 16) -> ErrorStats:
    """Error of ``estimate`` against ``reference`` (same shape), in float64 slabs."""
    if reference.shape != estimate.shape:
        raise ValueError(f"shapes differ: {reference.shape} vs {estimate.shape}")
    sums = ErrorSums()
    for start in range(0, reference.shape[0], slab):
        sums.add(reference[start : start + slab], estimate[start : start + slab])
    return sums.stats()


def level_error_sums(reference: NDArray[Any], approx: NDArray[Any], level: int) -> ErrorSums:
    """:class:`ErrorSums` of a level-``level`` approximation against ``reference``
    (``(z, y, x[, c])``)."""
    return levels_error_sums(reference, [approx], [level])[0]


def levels_error_sums(reference: NDArray[Any], approximations: Sequence[NDArray[Any]], levels: Sequence[int]
                      ) -> list[ErrorSums]:
    """:func:`level_error_sums` of each approximation (``approximations[i]`` of level
    ``levels[i]``) against ``reference``: for 8/16-bit integers both, in one compiled pass
    over ``reference`` that expands no approximation (the same figures bit for bit)."""
    kernel = _figures_kernel()
    if kernel is None or not _small_integers(reference, *approximations) or reference.size == 0:
        return [_slab_error_sums(reference, approx, level) for approx, level in zip(approximations, levels)]
    for approx, level in zip(approximations, levels):
        covers = [-(-n // (1 << level)) for n in reference.shape[:3]] + list(reference.shape[3:])
        if approx.ndim != reference.ndim or any(a < n for a, n in zip(approx.shape, covers)) \
                or approx.shape[3:] != reference.shape[3:]:
            raise ValueError(f"level {level}: an approximation of shape {approx.shape} does not cover a reference "
                             f"of shape {reference.shape} (expected at least {tuple(covers)})")
    low, high, figures = kernel.level_sums(np.ascontiguousarray(reference),
                                           [np.ascontiguousarray(a) for a in approximations], tuple(levels))
    return [ErrorSums(float(max_abs), squares, reference.size, float(low), float(high))
            for max_abs, squares in figures]


def _small_integers(*arrays: NDArray[Any]) -> bool:
    """Whether every array holds 8- or 16-bit integers (:meth:`ErrorSums.add`'s exact path)."""
    return all(a.dtype.kind in "iu" and a.dtype.itemsize <= 2 for a in arrays)


def _figures_kernel() -> Any:
    """The compiled pass (:mod:`haarvol.encoder._figures`), or None where it is not built."""
    try:
        import haarvol.encoder._figures as figures
    except ImportError:  # pragma: no cover - where no compiler was available
        return None
    return figures


def _slab_error_sums(reference: NDArray[Any], approx: NDArray[Any], level: int) -> ErrorSums:
    """:func:`level_error_sums` in numpy, expanding the approximation one slab at a time
    (the compiled pass adds its sums of squares in the same slabs, in the same order)."""
    step = max(1 << level, 8)
    factors = (1 << level,) * 3 + (1,) * (reference.ndim - 3)
    sums = ErrorSums()
    for z0 in range(0, reference.shape[0], step):
        ref = reference[z0 : z0 + step]
        rows = approx[z0 >> level : -(-(z0 + ref.shape[0]) // (1 << level))]
        sums.add(ref, expand(rows, ref.shape, factors))
    return sums

"""Cross-level prediction of detail subbands from their level's approximation."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray


def predicts(predict: bool, mode: str) -> bool:
    """Whether a store whose codec says ``predict`` (:attr:`haarvol.codecs.base.Codec.predict`)
    holds prediction residuals in ``mode``: only integer details are predicted (the
    ``average`` mode's float64 details never are, whatever ``predict`` says: a float sum
    would not undo exactly)."""
    return predict and mode == "lossless"


def prediction(approx: NDArray[np.integer[Any]], approx_lo: Sequence[int], key: str, lo: Sequence[int],
               shape: Sequence[int], share: int, extent: Sequence[int], dtype: np.dtype[Any]) -> NDArray[Any]:
    """The cross-level prediction ``P`` of subband ``key`` at the level's spatial box
    ``[lo, lo + shape)``, from ``approx``: the level's approximation over
    ``[approx_lo, approx_lo + approx.shape[:3])`` (work-domain integers, channels last).

    For each 'd' axis in turn (z, y, x), with the neighbours of ``i`` clamped into its
    brick share (``[j * share, min((j + 1) * share, extent))``, ``j = i // share``) so that
    ``P`` depends on the brick's own approximation only: ``l = X[i-1] - X[i]``,
    ``r = X[i] - X[i+1]``, ``X[i] <- sign(l) * min(|l + r|, 4 * min(|l|, |r|))`` where ``l``
    and ``r`` have the same non-zero sign, else 0 (4 times the Haar detail of the linear
    interpolation, slope-limited as in the monotonised central limiter: no prediction at
    an extremum, noise or a brick share's edge). ``P = (X + 2**(2n-1)) >> 2n`` for ``n``
    'd' axes, all in 64-bit two's complement that wraps, then wrapped to ``dtype``.
    Positions with a neighbour outside ``approx`` get 0 (the caller crops what they reach).
    """
    # approximations of up to 16 bits never leave int32 (|P * 4**m| < 2**22): same values, half the bytes
    work: type[np.signedinteger[Any]] = np.int32 if approx.dtype.itemsize <= 2 else np.int64
    crop = tuple(slice(lo[a] - approx_lo[a], lo[a] - approx_lo[a] + shape[a]) if letter == "a" else slice(None)
                 for a, letter in enumerate(key))
    pred = approx[crop].astype(work)
    for axis, letter in enumerate(key):
        if letter == "d":
            pred = _limited_difference(pred, axis, lo[axis] - approx_lo[axis], shape[axis], approx_lo[axis], share,
                                       extent[axis])
    m = key.count("d")
    pred += work(1 << (2 * m - 1))
    pred >>= 2 * m
    return pred.astype(dtype)


def _limited_difference(x: NDArray[np.signedinteger[Any]], axis: int, start: int, n: int, origin: int, share: int,
                        extent: int) -> NDArray[np.signedinteger[Any]]:
    """One axis of :func:`prediction`: the limited ``X[i-1] - X[i+1]`` at local positions
    ``[start, start + n)`` along ``axis`` (global ``origin + i``); 0 where a neighbour is
    clamped (a brick share's edge gives ``l = 0`` or ``r = 0``; the edge of ``x`` is the
    caller's to crop). In place where it can: a level holds millions of coefficients."""
    out_shape = list(x.shape)
    out_shape[axis] = n
    out = np.zeros(out_shape, x.dtype)
    inner = max(start, 1), min(start + n, x.shape[axis] - 1)  # positions with both neighbours in x
    if inner[1] > inner[0]:
        def along(a: int, b: int) -> tuple[slice, ...]:
            return (slice(None),) * axis + (slice(a, b),)

        before, centre, after = (x[along(inner[0] + d, inner[1] + d)] for d in (-1, 0, 1))
        left = before - centre
        right = centre - after
        total = left + right  # X[i-1] - X[i+1]
        same = ((left ^ right) >= 0) & (left != 0) & (right != 0)  # one sign, neither 0
        negative = left < 0
        np.abs(left, out=left)
        np.abs(right, out=right)
        np.minimum(left, right, out=left)
        left <<= 2  # 4 * min(|l|, |r|), wrapping as a product would
        np.abs(total, out=total)
        np.minimum(total, left, out=total)
        np.negative(total, out=total, where=negative)
        total *= same
        out[along(inner[0] - start, inner[1] - start)] = total
    g = origin + start + np.arange(n)
    edges = np.flatnonzero((g % share == 0) | (g % share == share - 1) | (g == extent - 1))
    out[(slice(None),) * axis + (edges,)] = 0
    return out

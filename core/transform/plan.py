"""Shape-only planning of a Haar decomposition (no data touched).

Axis convention, used everywhere in haarvol: arrays are C-ordered ``(z, y, x)``
(``(z, y, x, c)`` with channels), spacing is ``(dz, dy, dx)``. File formats and scene
tools that order axes otherwise are converted at their edges (``haarvol.io``).

One level (cycle) splits every transformed axis of length ``n`` into a low band of
``ceil(n / 2)`` and a high band of ``floor(n / 2)`` samples: for odd ``n`` the last sample
has no partner and is carried into the low band unchanged. A length-1 axis is therefore
left as it is, and ``max_levels`` is the number of cycles until every transformed axis
has length 1. Within a cycle the axes are transformed last first (x, then y, then z, as
in the seed thesis). Subband keys have one letter per transformed axis in array order,
``'a'`` (low) or ``'d'`` (high), like PyWavelets' ``wavedecn``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import DTypeLike

from haarvol.errors import InvalidInputError, LevelError, UnsupportedDtypeError

Mode = Literal["lossless", "average"]
MODES: tuple[Mode, ...] = ("lossless", "average")

__all__ = ["Mode", "MODES", "Plan", "plan", "max_levels", "coefficient_dtypes", "narrows"]


def _transformed_axes(ndim: int, channel_axis: int | None) -> tuple[int, ...]:
    if ndim == 0:
        raise InvalidInputError("a 0-dimensional array cannot be transformed")
    if channel_axis is None:
        return tuple(range(ndim))
    if not -ndim <= channel_axis < ndim:
        raise InvalidInputError(f"channel_axis {channel_axis} is out of range for {ndim} dimensions")
    channel_axis %= ndim
    axes = tuple(a for a in range(ndim) if a != channel_axis)
    if not axes:
        raise InvalidInputError("an array with only a channel axis has nothing to transform")
    return axes


def max_levels(shape: Sequence[int], channel_axis: int | None = None) -> int:
    """Number of cycles until every transformed axis of ``shape`` has length 1."""
    shape = tuple(int(n) for n in shape)
    axes = _transformed_axes(len(shape), channel_axis)
    if any(n <= 0 for n in shape):
        raise InvalidInputError(f"shape {shape} has an empty axis; nothing to transform")
    return max((shape[a] - 1).bit_length() for a in axes)  # exact ceil(log2 n), no floats


def coefficient_dtypes(dtype: DTypeLike, mode: Mode, n_axes: int, span: int | None = None
                       ) -> tuple[np.dtype[Any], np.dtype[Any]]:
    """The (approximation, detail) dtypes for input ``dtype`` in ``mode``.

    Lossless: the approximation keeps the input's integer type (a floor average never
    leaves the input range; floats use the same-width signed integer of their
    order-preserving bit map). A detail band is a difference of up to ``n_axes``
    nested differences, so it needs ``bits + n_axes`` signed bits: the smallest signed
    integer that holds them. 64-bit inputs (and float64) cannot grow, so their bands use
    int64 with wrap-around (mod 2**64) lifting, which is still exactly invertible.
    Average: both are float64.

    ``span`` (integer inputs of 16 or 32 bits, lossless): the values are known to lie in
    an interval of that width (``max - min``), so every detail is at most
    ``span * 2**(n_axes - 1)`` in magnitude (a difference of values is within
    ``±span``, each further axis' difference of differences doubles it, its floor average
    keeps it) and the detail type is the smallest signed integer as wide as the input or
    wider that holds it, when narrower than the default: a 12-bit CT's details fit int16.
    """
    dt = _checked_dtype(dtype)
    if mode == "average":
        return np.dtype(np.float64), np.dtype(np.float64)
    if mode != "lossless":
        raise InvalidInputError(f"mode must be one of {MODES}, got {mode!r}")
    bits = dt.itemsize * 8
    if dt.kind == "f":
        approx = np.dtype(f"i{dt.itemsize}")
    elif bits == 64:
        approx = np.dtype(np.int64)
    else:
        approx = dt.newbyteorder("=")
    detail: np.dtype[Any] = np.dtype(np.int64)
    for candidate in (np.int16, np.int32, np.int64):
        if np.iinfo(candidate).bits >= bits + n_axes:
            detail = np.dtype(candidate)
            break
    if span is not None and narrows(dt, mode, n_axes, span):
        detail = _span_detail(dt, n_axes, span)
    return approx, detail


def narrows(dtype: DTypeLike, mode: Mode, n_axes: int, span: int) -> bool:
    """Whether values of ``dtype`` within a ``span`` wide interval get a narrower detail
    type than ``dtype`` alone (see :func:`coefficient_dtypes`)."""
    dt = np.dtype(dtype)
    if mode != "lossless" or dt.kind not in "iu" or dt.itemsize not in (2, 4) or span < 0:
        return False
    return _span_detail(dt, n_axes, span).itemsize < 2 * dt.itemsize


def _span_detail(dtype: np.dtype[Any], n_axes: int, span: int) -> np.dtype[Any]:
    """The smallest signed integer, at least as wide as ``dtype`` (the compiled kernel's
    pairs), that holds details of values within ``span``."""
    bound = int(span) << max(0, n_axes - 1)
    for candidate in (np.int16, np.int32):
        if np.dtype(candidate).itemsize >= dtype.itemsize and bound <= np.iinfo(candidate).max:
            return np.dtype(candidate)
    return np.dtype(np.int64)


def _checked_dtype(dtype: DTypeLike) -> np.dtype[Any]:
    dt = np.dtype(dtype)
    if dt.kind not in "iuf" or (dt.kind == "f" and dt.itemsize not in (2, 4, 8)):
        raise UnsupportedDtypeError(
            f"dtype {dt} cannot be transformed: expected a signed/unsigned integer or "
            "float16/32/64 array"
        )
    return dt


@dataclass(frozen=True)
class Plan:
    """Every level's and subband's shape and dtype for a decomposition, without data."""

    shape: tuple[int, ...]
    dtype: np.dtype[Any]
    levels: int
    mode: str
    channel_axis: int | None
    axes: tuple[int, ...]
    approx_dtype: np.dtype[Any]
    detail_dtype: np.dtype[Any]

    def approx_shape(self, level: int) -> tuple[int, ...]:
        """Shape of the approximation after ``level`` cycles (0 = the input)."""
        self._check_level(level, allow_zero=True)
        shape = list(self.shape)
        for a in self.axes:
            shape[a] = -(-shape[a] // (1 << level))
        return tuple(shape)

    def subband_shapes(self, level: int) -> dict[str, tuple[int, ...]]:
        """Shapes of the detail subbands produced by cycle ``level`` (1 = finest)."""
        self._check_level(level, allow_zero=False)
        parent = self.approx_shape(level - 1)
        shapes: dict[str, tuple[int, ...]] = {}
        for key in subband_keys(len(self.axes)):
            shape = list(parent)
            for letter, a in zip(key, self.axes):
                shape[a] = (parent[a] + 1) // 2 if letter == "a" else parent[a] // 2
            shapes[key] = tuple(shape)
        return shapes

    def detail_nbytes(self, level: int) -> int:
        """Bytes of all detail subbands of cycle ``level``."""
        per_item = self.detail_dtype.itemsize
        return sum(math.prod(s) * per_item for s in self.subband_shapes(level).values())

    def approx_nbytes(self, level: int) -> int:
        """Bytes of the approximation after ``level`` cycles, in the coefficient dtype."""
        return math.prod(self.approx_shape(level)) * self.approx_dtype.itemsize

    def _check_level(self, level: int, *, allow_zero: bool) -> None:
        low = 0 if allow_zero else 1
        if not low <= level <= self.levels:
            raise LevelError(f"level {level} is outside {low}..{self.levels} of this decomposition")


def subband_keys(n_axes: int) -> tuple[str, ...]:
    """Detail subband keys for ``n_axes`` transformed axes, in a fixed order."""
    return tuple("".join(k) for k in itertools.product("ad", repeat=n_axes))[1:]


def plan(
    shape: Sequence[int],
    levels: int,
    dtype: DTypeLike = np.uint8,
    *,
    mode: Mode = "lossless",
    channel_axis: int | None = None,
    allow_excess: bool = False,
    span: int | None = None,
) -> Plan:
    """Plan a ``levels``-cycle decomposition of an array of ``shape`` and ``dtype``.

    ``allow_excess`` permits more cycles than ``max_levels`` (the extra ones change
    nothing): a brick at the edge of a volume is planned with the volume's levels.
    ``span``: the width of the interval the values lie in, which may narrow the detail
    type (:func:`coefficient_dtypes`); values outside it still invert exactly (the
    lifting wraps around), but their coarse levels are then not averages.
    """
    shape = tuple(int(n) for n in shape)
    top = max_levels(shape, channel_axis)
    if isinstance(levels, bool) or not isinstance(levels, (int, np.integer)):
        raise LevelError(f"levels must be an integer, got {levels!r}")
    if levels < 0 or (levels > top and not allow_excess):
        raise LevelError(f"levels={levels} is outside 0..{top} for shape {shape}")
    axes = _transformed_axes(len(shape), channel_axis)
    dt = _checked_dtype(dtype)
    approx_dt, detail_dt = coefficient_dtypes(dt, mode, len(axes), span)
    ch = None if channel_axis is None else channel_axis % len(shape)
    return Plan(shape, dt, int(levels), mode, ch, axes, approx_dt, detail_dt)

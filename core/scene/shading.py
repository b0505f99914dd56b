"""A transfer function as scene shading: the function a scene preset resolves to, a colour
ramp, the extinction of a volume and the opacity of a plane standing for a slab."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError
from haarvol.render.transfer import AUTO, TransferFunction, auto_table, auto_transfer, preset
from haarvol.volume.stats import Modality, ValueStats, guess_modality, value_stats


def scene_transfer(name: str, data: ArrayLike, values: ValueStats | None = None,
                   modality: Modality | None = None) -> tuple[TransferFunction, str]:
    """Preset ``name`` (``"auto"``, ``"ct"`` or ``"mri"``) with its window resolved for a
    scene whose first level loaded is ``data``, and the preset whose table it uses.
    ``auto`` takes the store's recorded ``values`` and ``modality`` (a store without them:
    those of ``data``, the modality guessed from its values); ``mri`` its window from
    ``data`` (its minimum and 99.5th percentile)."""
    if name.lower() != AUTO:
        return preset(name).resolved(data), name.lower()
    stats = values if values is not None else value_stats(data)
    chosen = modality if modality is not None else guess_modality(None, stats)
    return auto_transfer(chosen, stats), auto_table(chosen)


def ramp_points(table: ArrayLike, max_points: int = 32, tolerance: float = 1e-4) -> list[tuple[float, ...]]:
    """Control points ``(t, r, g, b, a)`` of a piecewise-linear colour ramp (Blender's holds
    at most 32) that reproduces the transfer ``table`` (n x 4, evenly spaced over ``t``
    in ``[0, 1]``) within ``tolerance`` where it can: the table's corners, then the
    points that most reduce the error until ``max_points``."""
    rgba = np.asarray(table, np.float64)
    if rgba.ndim != 2 or rgba.shape[1] != 4 or len(rgba) < 2:
        raise InvalidInputError(f"a transfer table must be (n >= 2, 4), got {rgba.shape}")
    if max_points < 2:
        raise InvalidInputError(f"a ramp needs at least 2 points, got {max_points}")
    n = len(rgba)
    t = np.linspace(0.0, 1.0, n)
    keep = {0, n - 1}
    while len(keep) < max_points:
        idx = sorted(keep)
        approx = np.stack([np.interp(t, t[idx], rgba[idx, c]) for c in range(4)], axis=1)
        error = np.abs(approx - rgba).max(axis=1)
        worst = int(np.argmax(error))
        if error[worst] <= tolerance:
            break
        keep.add(worst)
    return [(float(t[i]), *(float(v) for v in rgba[i])) for i in sorted(keep)]


def air_value(tf: TransferFunction, dtype: np.dtype[Any] | None = None) -> float | None:
    """The largest data value at and below which ``tf`` (window resolved) shows nothing: the
    end of the leading transparent run of its colour ramp (:func:`ramp_points`, what the
    materials evaluate), or None when its very first stop is visible. For an integer
    ``dtype`` it is rounded down to an integer, so that ``value - air`` stays exact in float32.
    The volume target stores ``max(value - air, 0)``: air is the grid's background and
    inactive, and the background 0 reads as ``air``, the transfer function's zero."""
    clear = list(itertools.takewhile(lambda point: point[4] == 0.0, ramp_points(tf.table)))
    if not clear:
        return None
    low, high = tf.window_ends()
    air = low + clear[-1][0] * (high - low)
    return float(math.floor(air)) if dtype is not None and np.dtype(dtype).kind in "uib" else float(air)


def grid_air(tf: TransferFunction, dtype: np.dtype[Any], minimum: float) -> float:
    """The value a volume grid's background stands for (:func:`air_value`); when ``tf`` shows
    every value, one below the values' ``minimum`` (rounded down to an integer), so that
    no voxel is lost and the background is still nothing (the material gives value 0 no
    density)."""
    air = air_value(tf, dtype)
    return air if air is not None else float(math.floor(minimum) - 1)


def extinction_scale(alpha: ArrayLike, unit: float) -> NDArray[np.float64]:
    """Extinction (per frame unit) of a medium whose slab ``unit`` thick has opacity
    ``alpha``: ``-ln(1 - alpha) / unit`` (alpha kept below 1)."""
    if not unit > 0:
        raise InvalidInputError(f"the opacity unit must be positive, got {unit}")
    a = np.clip(np.asarray(alpha, np.float64), 0.0, 0.9999)
    return -np.log1p(-a) / unit


def plane_opacity_exponent(step: float, unit: float) -> float:
    """``step / unit``: a plane standing for a slab ``step`` thick has opacity
    ``1 - (1 - alpha) ** (step / unit)`` (:func:`haarvol.render.transfer.correct_opacity`)."""
    if not (step > 0 and unit > 0):
        raise InvalidInputError(f"plane step and opacity unit must be positive, got {step}, {unit}")
    return float(step / unit)

"""Axis order and boxes at the scene's edge: haarvol's ``(z, y, x)`` in a frame whose axes are
``(x, y, z)`` (see :mod:`haarvol.scene`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError


def zyx_to_xyz(values: Sequence[float]) -> tuple[float, float, float]:
    """``(z, y, x)`` -> ``(x, y, z)`` (the one axis swap at the scene's edge)."""
    v = tuple(values)
    if len(v) != 3:
        raise InvalidInputError(f"expected three values (z, y, x), got {v}")
    return v[::-1]


def xyz_to_zyx(values: Sequence[float]) -> tuple[float, float, float]:
    """``(x, y, z)`` -> ``(z, y, x)``."""
    v = tuple(values)
    if len(v) != 3:
        raise InvalidInputError(f"expected three values (x, y, z), got {v}")
    return v[::-1]


def level_box_xyz(shape: Sequence[int], spacing: Sequence[float], level: int = 0,
                  lo: Sequence[int] = (0, 0, 0)) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Frame ``(min, max)`` corners ``(x, y, z)`` of a level block of ``shape`` ``(z, y, x)``
    whose first voxel has level index ``lo``: the voxel cells, as the grid draws them."""
    from haarvol.io.exports.openvdb import level_box  # numpy only: openvdb itself loads when a file is written

    return level_box(shape, spacing, level, (0.0, 0.0, 0.0), lo)


def volume_box_xyz(shape: Sequence[int], spacing: Sequence[float]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The full-resolution volume's box in its frame, ``(x, y, z)``."""
    return level_box_xyz(shape[:3], spacing, 0)


def fit_scale(shape: Sequence[int], spacing: Sequence[float], size: float) -> float:
    """Scene units per frame unit that make the volume's longest side ``size`` long
    (``size <= 0``: 1, the spacing's own units)."""
    if not size > 0:
        return 1.0
    low, high = volume_box_xyz(shape, spacing)
    return float(size / max(high - low))

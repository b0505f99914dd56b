"""Axis order and boxes at the scene's edge: haarvol's ``(z, y, x)`` in a frame whose axes are
``(x, y, z)``.

Axes: haarvol is ``(z, y, x)`` with spacing ``(dz, dy, dx)``; scenes (Blender, USD,
OpenVDB) are ``x`` right, ``y`` back, ``z`` up. Functions named ``*_xyz`` take or
return scene order; everything else is haarvol order. The conversion happens here
and in :mod:`haarvol.io.exports.openvdb`, nowhere else.

The *frame* of a loaded volume is the OpenVDB grid's object space (see
:mod:`haarvol.io.exports.openvdb`): the centre of full-resolution voxel ``(z, y, x)`` is at
``(x dx, y dy, z dz)``, a level-``k`` voxel is ``2**k`` voxels large and centred on its
block, so every level's box starts at ``-spacing / 2``.
"""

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


def xyz_from_zyx(values: Sequence[float], what: str) -> NDArray[np.float64]:
    """Three finite ``(z, y, x)`` numbers as a float64 ``(x, y, z)`` array; ``what`` names them in the error."""
    out = np.asarray([float(v) for v in values], np.float64)
    if out.shape != (3,) or not np.all(np.isfinite(out)):
        raise InvalidInputError(f"{what} must be three finite numbers (z, y, x), got {tuple(values)}")
    return out[::-1]


def level_transform(spacing: Sequence[float], level: int = 0, origin: Sequence[float] = (0.0, 0.0, 0.0)
                    ) -> NDArray[np.float64]:
    """The 4x4 index-to-world matrix of a level, OpenVDB's row-vector layout
    (``world = [i, j, k, 1] @ M``); ``spacing`` and ``origin`` are ``(z, y, x)``."""
    s = xyz_from_zyx(spacing, "spacing")
    if np.any(s <= 0):
        raise InvalidInputError(f"spacing must be positive, got {tuple(spacing)}")
    if level < 0:
        raise InvalidInputError(f"level must be >= 0, got {level}")
    scale = float(1 << level)
    matrix = np.eye(4)
    matrix[0, 0], matrix[1, 1], matrix[2, 2] = s * scale
    matrix[3, :3] = xyz_from_zyx(origin, "origin") + (scale - 1.0) / 2.0 * s
    return matrix


def level_box(shape: Sequence[int], spacing: Sequence[float], level: int = 0,
              origin: Sequence[float] = (0.0, 0.0, 0.0), lo: Sequence[int] = (0, 0, 0)
              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World ``(min, max)`` corners, ``(x, y, z)``, of the voxel cells of a level block
    of ``shape`` ``(z, y, x)`` whose first voxel has level index ``lo`` ``(z, y, x)``."""
    matrix = level_transform(spacing, level, origin)
    first = np.asarray(lo[:3], np.float64)[::-1] - 0.5
    last = first + np.asarray(shape[:3], np.float64)[::-1]
    return first @ matrix[:3, :3] + matrix[3, :3], last @ matrix[:3, :3] + matrix[3, :3]

"""Which level a scene needs: from a camera (voxels no finer than a pixel), or from a
voxel or memory budget. Pure functions, no data."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, TypedDict

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError

__all__ = ["CameraView", "pixel_footprint", "level_for_pixel", "level_for_camera", "level_for_budget", "box_at_level",
           "slice_indices"]


class CameraView(TypedDict):
    """A perspective camera, as :func:`level_for_camera` takes it (keyword arguments)."""

    distance: float
    fov_y_degrees: float
    viewport_pixels: int


def pixel_footprint(distance: float, fov_y_degrees: float, viewport_pixels: int) -> float:
    """World size of one pixel at ``distance`` for a perspective camera."""
    if distance <= 0 or not 0 < fov_y_degrees < 180 or viewport_pixels < 1:
        raise InvalidInputError(
            f"camera needs distance > 0, 0 < fov < 180 and viewport >= 1 pixel; got {distance}, "
            f"{fov_y_degrees}, {viewport_pixels}"
        )
    return 2.0 * distance * math.tan(math.radians(fov_y_degrees) / 2.0) / viewport_pixels


def level_for_pixel(spacing: Sequence[float], levels: int, pixel: float) -> int:
    """The coarsest level whose voxels (the largest spacing, times ``2**level``) are at
    most one pixel of world size ``pixel``."""
    if pixel <= 0:
        raise InvalidInputError(f"pixel size must be positive, got {pixel}")
    voxel = max(spacing)
    if pixel < voxel:
        return 0
    return max(0, min(levels, math.floor(math.log2(pixel / voxel) + 1e-9)))


def level_for_camera(spacing: Sequence[float], levels: int, *, distance: float, fov_y_degrees: float,
                     viewport_pixels: int) -> int:
    """:func:`level_for_pixel` for a perspective camera ``distance`` from the volume."""
    return level_for_pixel(spacing, levels, pixel_footprint(distance, fov_y_degrees, viewport_pixels))


def box_at_level(lo: Sequence[int], hi: Sequence[int], level: int, shape: Sequence[int]
                 ) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """The level-``level`` box covering full-resolution box ``[lo, hi)`` (spatial
    ``(z, y, x)``); ``shape`` is that level's spatial shape (ceil of the full shape by
    ``2**level``)."""
    scale = 1 << level
    z0, y0, x0 = (l // scale for l in lo)
    z1, y1, x1 = (min(-(-h // scale), n) for h, n in zip(hi, shape))
    return (z0, y0, x0), (z1, y1, x1)


def level_for_budget(lo: Sequence[int], hi: Sequence[int], levels: int, shapes: Sequence[Sequence[int]],
                     voxel_budget: int) -> int:
    """The finest level at which the box holds at most ``voxel_budget`` voxels;
    ``shapes[k]`` is level ``k``'s spatial shape."""
    if voxel_budget < 1:
        raise InvalidInputError(f"voxel budget must be at least 1, got {voxel_budget}")
    for level in range(levels + 1):
        a, b = box_at_level(lo, hi, level, shapes[level])
        if math.prod(max(0, y - x) for x, y in zip(a, b)) <= voxel_budget:
            return level
    return levels


def slice_indices(n: int, planes: int | None) -> NDArray[np.integer[Any]]:
    """Which of ``n`` slices a stack of ``planes`` shows: all of them (``None`` or at
    least ``n``), else ``planes`` evenly chosen, each the middle one of its share."""
    if planes is None or planes >= n:
        return np.arange(n)
    if planes < 1:
        raise InvalidInputError(f"the number of planes must be at least 1, got {planes}")
    chosen: NDArray[np.int64] = np.floor((np.arange(planes) + 0.5) * n / planes).astype(np.int64)
    return chosen

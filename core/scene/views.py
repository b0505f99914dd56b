"""Which level a scene view needs: viewport and camera views, the size of a pixel where
they meet the volume, the memory budget, and the region an object's bounding box marks."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError
from haarvol.scene.limits import GRID_VOXEL_BYTES
from haarvol.stream.lod import level_for_budget, level_for_pixel

VIEWPORT_SENSOR_MM = 72.0       # Blender's 3D viewport: a 36 mm sensor at zoom 2 (CAMERA_PARAM_ZOOM_INIT_PERSP)


@dataclass(frozen=True)
class ViewParams:
    """A view in scene (world) coordinates: what decides the level it needs."""

    eye: NDArray[np.float64]      # world xyz
    forward: NDArray[np.float64]  # unit view direction, world xyz
    fov: float                  # radians across ``pixels`` (perspective)
    pixels: int                 # pixels across the same image side
    orthographic: bool = False
    ortho_width: float = 0.0    # world units across ``pixels`` (orthographic)


def _matrix(m: Sequence[Sequence[float]]) -> NDArray[np.float64]:
    a = np.asarray(m, np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise InvalidInputError("expected a finite 4x4 matrix")
    return a


def _eye_forward(camera_to_world: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    eye = camera_to_world[:3, 3].copy()
    forward = -camera_to_world[:3, 2]  # cameras look down their -z
    norm = np.linalg.norm(forward)
    if norm == 0:
        raise InvalidInputError("the view matrix has no direction")
    return eye, forward / norm


def view_from_viewport(view_matrix: Sequence[Sequence[float]], *, perspective: bool, lens_mm: float,
                       view_distance: float, width: int, height: int) -> ViewParams:
    """A 3D viewport's view: Blender's ``region_3d.view_matrix`` (world -> view),
    ``is_perspective``, ``space_data.lens``, ``view_distance`` and the region size."""
    if not (lens_mm > 0 and width >= 1 and height >= 1):
        raise InvalidInputError(f"a viewport needs lens > 0 and a size >= 1 pixel, got {lens_mm}, {width}x{height}")
    eye, forward = _eye_forward(np.linalg.inv(_matrix(view_matrix)))
    pixels = int(max(width, height))
    fov = 2.0 * math.atan(VIEWPORT_SENSOR_MM / (2.0 * lens_mm))
    ortho = float(view_distance) * VIEWPORT_SENSOR_MM / lens_mm
    return ViewParams(eye, forward, fov, pixels, not perspective, ortho)


def view_from_camera(matrix_world: Sequence[Sequence[float]], *, orthographic: bool, angle: float,
                     ortho_scale: float, resolution_x: int, resolution_y: int, percentage: float = 100.0
                     ) -> ViewParams:
    """A scene camera for a final render: its ``matrix_world``, ``data.type == 'ORTHO'``,
    ``data.angle`` (radians, across the larger image side with sensor fit AUTO),
    ``data.ortho_scale`` and the render resolution and percentage."""
    eye, forward = _eye_forward(_matrix(matrix_world))
    pixels = int(max(1, round(max(resolution_x, resolution_y) * percentage / 100.0)))
    if not orthographic and not 0 < angle < math.pi:
        raise InvalidInputError(f"a perspective camera needs 0 < angle < pi, got {angle}")
    return ViewParams(eye, forward, float(angle), pixels, bool(orthographic), float(ortho_scale))


def pixel_size_at(view: ViewParams, frame_to_world: Sequence[Sequence[float]], box_min: Sequence[float],
                  box_max: Sequence[float]) -> float:
    """The frame-space size of one pixel where the view first meets the box ``[min, max]``
    (frame xyz). Perspective: at the box point nearest the eye (at least 1e-6 of the
    box's size away, so an eye inside the box asks for full resolution)."""
    m = _matrix(frame_to_world)
    linear = m[:3, :3]
    scale = float(abs(np.linalg.det(linear)) ** (1.0 / 3.0))
    if scale == 0:
        raise InvalidInputError("the object's matrix is singular")
    if view.orthographic:
        if not view.ortho_width > 0:
            raise InvalidInputError(f"an orthographic view needs a width > 0, got {view.ortho_width}")
        return view.ortho_width / view.pixels / scale
    eye_frame = np.linalg.solve(linear, np.asarray(view.eye, np.float64) - m[:3, 3])
    low, high = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    nearest = np.clip(eye_frame, low, high)
    distance = float(np.linalg.norm(eye_frame - nearest))
    distance = max(distance, 1e-6 * float(np.max(high - low)))
    return 2.0 * distance * math.tan(view.fov / 2.0) / view.pixels


def level_for_view(view: ViewParams, frame_to_world: Sequence[Sequence[float]], spacing: Sequence[float],
                   levels: int, box_min: Sequence[float], box_max: Sequence[float]) -> int:
    """The coarsest level whose voxels are no larger than a pixel where the view meets
    the region's box (frame xyz): what the view resolves, never finer."""
    return level_for_pixel(spacing, levels, pixel_size_at(view, frame_to_world, box_min, box_max))


def level_for_memory(lo: Sequence[int], hi: Sequence[int], levels: int, shapes: Sequence[Sequence[int]],
                     budget: int, bytes_per_voxel: float = GRID_VOXEL_BYTES) -> int:
    """The finest level at which the region ``[lo, hi)`` fits ``budget`` bytes."""
    if budget < 1:
        raise InvalidInputError(f"the memory budget must be positive, got {budget}")
    return level_for_budget(lo, hi, levels, shapes, max(1, int(budget // bytes_per_voxel)))


def automatic_level(view_level: int, memory_level: int, current: int | None = None) -> int:
    """The level automatic mode loads: what the view resolves, coarsened to fit the budget.
    Zooming out never coarsens what is loaded (``current``), it only stops refining."""
    level = max(int(view_level), int(memory_level))
    return level if current is None else min(level, int(current))


def roi_from_points_xyz(points: Sequence[Sequence[float]], shape: Sequence[int], spacing: Sequence[float]
                        ) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """The region ``((z0, z1), (y0, y1), (x0, x1))`` of full-resolution voxels whose cells
    meet the bounding box of frame points ``(x, y, z)`` (an object's corners in the
    volume's frame). Raises if the box misses the volume."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(p)) or len(p) == 0:
        raise InvalidInputError("the region's corners must be finite points")
    low, high = p.min(axis=0)[::-1], p.max(axis=0)[::-1]        # -> (z, y, x)
    s = np.asarray(spacing, np.float64)
    n = np.asarray(shape[:3], np.int64)
    # the cell of voxel i is [(i - 0.5) s, (i + 0.5) s)
    start = np.maximum(np.floor(low / s + 0.5), 0).astype(np.int64)
    stop = np.minimum(np.ceil(high / s + 0.5), n).astype(np.int64)
    if np.any(stop <= start):
        raise InvalidInputError("the region object's bounding box does not meet the volume")
    z0, y0, x0 = (int(a) for a in start)
    z1, y1, x1 = (int(b) for b in stop)
    return (z0, z1), (y0, y1), (x0, x1)

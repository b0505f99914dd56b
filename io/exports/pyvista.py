"""pyvista (VTK) export: a level as ``pyvista.ImageData``, and an off-screen volume render.

:func:`to_pyvista` puts a ``(z, y, x[, c])`` level block on an ``ImageData`` whose
points are the voxel centres: point ``(x, y, z)`` holds ``data[z, y, x]`` (VTK's point
order has x fastest, which is the C order of a ``(z, y, x)`` array, so no copy is made
for a C-contiguous block). Placement follows :mod:`haarvol.io.exports.openvdb`: a level
``k`` voxel is ``spacing * 2**k`` and sits at the centre of the ``2**k`` block it averages,
so every level of a store lands in the same world place; the ``ImageData``'s origin is the
world centre of its first voxel and its ``direction_matrix`` (columns: the world directions
of index x, y, z) the geometry's orientation, the identity for the unknown frame of a
spacing. VTK keeps the spacing and direction apart, so a sheared affine (directions not
orthogonal) is kept too.

:func:`render_volume` draws such a volume with VTK's own ray caster, off-screen through
EGL (no display; ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow``), as a second renderer,
independent of :mod:`haarvol.render`, to sanity-check it: the camera follows
``haarvol.render``'s orbit convention (azimuth in the x-y plane from +x towards +y,
elevation towards +z, image up +z), so the same angles give the same view.
:func:`coverage` and :func:`silhouette` turn images and volumes into masks to compare
(renderers agree on where a volume is long before they agree on pixel values).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError, MissingDependencyError
from haarvol.scene.frames import GeometryLike, as_geometry, index_directions, level_position
from haarvol.stream.requests import LevelResult

__all__ = ["level_geometry", "to_pyvista", "render_volume", "coverage", "silhouette", "iou"]


def _pyvista() -> Any:
    if not os.environ.get("DISPLAY"):
        # VTK picks its window class when the first window is made: EGL needs no X server
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    try:
        import pyvista
    except ImportError as exc:
        raise MissingDependencyError(
            f"pyvista export needs pyvista and vtk ({exc}): pip install 'haarvol[io]'") from exc
    return pyvista


def level_geometry(frame: GeometryLike, level: int = 0, origin: Sequence[float] | None = None,
                   lo: Sequence[int] = (0, 0, 0)) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(spacing, origin)`` of a level block in ``(z, y, x)`` order: its voxel size, and the
    world centre (``Z, Y, X``) of its first voxel (level index ``lo``). ``frame`` is the
    full-resolution geometry or spacing ``(dz, dy, dx)``; ``origin`` replaces the world
    centre of full-resolution voxel 0 (default: the geometry's)."""
    first = level_position(frame, level, origin, lo)   # checks the level, the frame and the origin
    return as_geometry(frame).level(level).spacing, tuple(float(v) for v in first[::-1])


def to_pyvista(data: ArrayLike | LevelResult, frame: GeometryLike = (1.0, 1.0, 1.0),
               origin: Sequence[float] | None = None, *, level: int | None = None,
               lo: Sequence[int] | None = None, name: str = "density") -> Any:
    """A ``pyvista.ImageData`` of a level block.

    ``data``: a ``(z, y, x[, c])`` array, or a :class:`haarvol.stream.refine.LevelResult` (its
    level and position are taken from it). ``frame``: the full-resolution geometry (a
    store's ``geometry``) or spacing ``(dz, dy, dx)`` (the unknown frame); ``origin`` (world
    ``(Z, Y, X)``) replaces the world centre of full-resolution voxel 0 (default: the
    frame's). ``level`` and ``lo`` default to 0, i.e. the frame is the block's own.
    Channels become one multi-component array ``name``, of the values as they are: no
    window is applied (:mod:`haarvol.io.exports.window`; VTK's transfer functions map them).
    """
    pyvista = _pyvista()
    if hasattr(data, "data") and hasattr(data, "level") and hasattr(data, "lo"):  # a LevelResult
        level = data.level if level is None else level
        lo = data.lo if lo is None else lo
        data = data.data
    array = np.asarray(data)
    if array.ndim not in (3, 4) or 0 in array.shape:
        raise InvalidInputError(f"to_pyvista needs a non-empty (z, y, x) or (z, y, x, c) array, got {array.shape}")
    if array.dtype.kind not in "uifb":
        raise InvalidInputError(f"to_pyvista cannot hold {array.dtype} voxels")
    level_spacing, level_origin = level_geometry(frame, level or 0, origin, lo or (0, 0, 0))
    nz, ny, nx = array.shape[:3]
    grid = pyvista.ImageData(dimensions=(nx, ny, nz), spacing=level_spacing[::-1], origin=level_origin[::-1])
    grid.direction_matrix = index_directions(as_geometry(frame))
    values = np.ascontiguousarray(array)
    grid.point_data[name] = values.reshape(nz * ny * nx, -1) if array.ndim == 4 else values.reshape(-1)
    grid.field_data["haarvol_level"] = np.array([level or 0])
    return grid


def _orbit(azimuth: float, elevation: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit vector towards the eye and the image's up vector, haarvol.render's convention."""
    az, el = math.radians(azimuth), math.radians(elevation)
    toward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    right = np.array([-math.sin(az), math.cos(az), 0.0])
    up = np.cross(right, -toward)
    return toward, up / np.linalg.norm(up)


def render_volume(
    volume: Any,
    spacing: Sequence[float] = (1.0, 1.0, 1.0),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    size: tuple[int, int] = (256, 256),
    azimuth: float = 30.0,
    elevation: float = 20.0,
    opacity: Sequence[tuple[float, float]] | None = None,
    unit: float | None = None,
    ortho_height: float | None = None,
    name: str = "density",
) -> NDArray[np.float32]:
    """Render ``volume`` (an array as for :func:`to_pyvista`, or an ``ImageData``) off
    screen; returns ``(height, width, 4)`` float32 RGBA in ``[0, 1]``, top row first,
    over a transparent background.

    ``opacity``: ``(value, alpha)`` points of a piecewise-linear opacity (default: a ramp
    from the data minimum to its maximum), alpha per ``unit`` world length (default the
    smallest spacing), white colour. The camera is orthographic, aimed at the volume's
    centre; ``ortho_height`` is the view height in world units (default the bounding
    sphere's diameter, so any angle fits).
    """
    pyvista = _pyvista()
    from vtkmodules.vtkCommonDataModel import vtkPiecewiseFunction
    from vtkmodules.vtkRenderingCore import vtkColorTransferFunction

    grid = volume if isinstance(volume, pyvista.ImageData) else to_pyvista(volume, spacing, origin, name=name)
    if name not in grid.point_data:
        raise InvalidInputError(f"the ImageData has no point array {name!r}")
    values = np.asarray(grid.point_data[name])
    if values.ndim != 1:
        raise InvalidInputError("render_volume draws a scalar volume; pick one channel first")
    width, height = int(size[0]), int(size[1])
    if min(width, height) < 1:
        raise InvalidInputError(f"image size must be at least 1x1, got {size}")
    low, high = float(values.min()), float(values.max())
    points = list(opacity) if opacity is not None else [(low, 0.0), (high if high > low else low + 1.0, 1.0)]
    if len(points) < 2 or any(not 0.0 <= a <= 1.0 for _, a in points):
        raise InvalidInputError(f"opacity needs at least two (value, alpha) points with alpha in [0, 1], got {points}")
    bounds = np.asarray(grid.bounds, np.float64).reshape(3, 2)
    centre = bounds.mean(axis=1)
    radius = float(np.linalg.norm(bounds[:, 1] - bounds[:, 0]) / 2.0) or 1.0
    step = float(min(grid.spacing))
    plotter = pyvista.Plotter(off_screen=True, window_size=(width, height))
    try:
        plotter.set_background("black")
        actor = plotter.add_volume(grid, scalars=name, shade=False, show_scalar_bar=False)
        # VTK's transfer functions are set directly: pyvista reads a 256-entry opacity
        # list as a uint8 table and renders nothing
        otf = vtkPiecewiseFunction()
        for value, alpha in points:
            otf.AddPoint(float(value), float(alpha))
        ctf = vtkColorTransferFunction()
        ctf.AddRGBPoint(low, 1.0, 1.0, 1.0)
        ctf.AddRGBPoint(high if high > low else low + 1.0, 1.0, 1.0, 1.0)
        prop = actor.GetProperty()
        prop.SetScalarOpacity(otf)
        prop.SetColor(ctf)
        prop.SetInterpolationTypeToLinear()
        prop.SetScalarOpacityUnitDistance(float(unit) if unit is not None else step)
        mapper = actor.GetMapper()
        mapper.SetAutoAdjustSampleDistances(False)  # the same image whatever the frame rate
        mapper.SetSampleDistance(step / 2.0)
        toward, up = _orbit(azimuth, elevation)
        camera = plotter.camera
        camera.SetParallelProjection(True)
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*(centre + 4.0 * radius * toward))
        camera.SetViewUp(*up)
        camera.SetParallelScale((ortho_height if ortho_height is not None else 2.0 * radius) / 2.0)
        plotter.renderer.ResetCameraClippingRange()
        image = plotter.screenshot(transparent_background=True, return_img=True)
    finally:
        plotter.close()
    rgba: NDArray[np.float32] = np.asarray(image, np.float32) / np.float32(255.0)
    return rgba


def coverage(image: ArrayLike, threshold: float = 0.05) -> NDArray[np.bool_]:
    """Where an ``(h, w, 4)`` RGBA image is covered: alpha above ``threshold``."""
    rgba = np.asarray(image)
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise InvalidInputError(f"coverage needs an (h, w, 4) RGBA image, got {rgba.shape}")
    return rgba[..., 3] > threshold


def silhouette(data: ArrayLike, axis: int, threshold: float) -> NDArray[np.bool_]:
    """Orthographic silhouette of ``data > threshold`` along array ``axis`` (0 = z,
    1 = y, 2 = x), oriented as :func:`render_volume` shows it from that axis' positive
    side (azimuth 0 for x, 90 for y, elevation 90 for z): rows top to bottom."""
    mask = np.asarray(data) > threshold
    if mask.ndim != 3:
        raise InvalidInputError(f"silhouette needs a (z, y, x) volume, got {mask.shape}")
    seen: NDArray[np.bool_]
    if axis == 2:    # looking down -x: columns +y, rows from +z down
        seen = mask.any(axis=2)[::-1, :]
    elif axis == 1:  # looking down -y from +y: right is -x, rows from +z down
        seen = mask.any(axis=1)[::-1, ::-1]
    elif axis == 0:  # looking down -z from above, azimuth 0: right is +y, up is -x (rows rise in x)
        seen = mask.any(axis=0).T
    else:
        raise InvalidInputError(f"axis must be 0, 1 or 2, got {axis}")
    return seen


def iou(a: ArrayLike, b: ArrayLike) -> float:
    """Intersection over union of two boolean masks of one shape (1 for two empty ones)."""
    x, y = np.asarray(a, bool), np.asarray(b, bool)
    if x.shape != y.shape:
        raise InvalidInputError(f"masks differ in shape: {x.shape} and {y.shape}")
    union = np.logical_or(x, y).sum()
    return 1.0 if union == 0 else float(np.logical_and(x, y).sum() / union)

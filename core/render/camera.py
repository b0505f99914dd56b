"""Cameras: orthographic or perspective, from azimuth/elevation/distance or a view matrix.

Positions passed in follow haarvol's ``(z, y, x)`` order, like spacing. Inside the
renderer, and in every 4x4 matrix, world points are GL's ``(x, y, z)``: voxel
``(z, y, x)`` of a volume with spacing ``(dz, dy, dx)`` has its centre at world
``((x + 0.5) dx, (y + 0.5) dy, (z + 0.5) dz)``, so the volume box is ``[0, extent]``
with its corner at the origin. Matrices use the column-vector convention
(``clip = P @ V @ (x, y, z, 1)``) and the eye looks down its ``-z``.

An orbit camera circles the box centre: the azimuth turns in the x-y plane from +x
towards +y, the elevation rises towards +z (array axis 0), which is the image's up.

Anatomical views (:data:`haarvol.scene.frames.VIEWS`, :func:`anatomical_orientation`)
look from one side of the patient towards the centre, in the RAS+ world of a volume's
geometry: from the ``left`` the eye is at -X looking towards +X, superior up (so anterior
is on the image's left); ``superior`` and ``inferior`` have anterior up. The camera holds
the view as an ``orientation`` of the box frame (towards the eye, image up), replacing the
orbit's angles; :mod:`haarvol.render.sheet` first turns the volume so that the box
frame's axes are the world's (:func:`haarvol.scene.frames.to_canonical`), so a volume
stored flipped or transposed gives the same image bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError
from haarvol.scene.frames import VIEWS, Vector

__all__ = ["Camera", "Frame", "anatomical_orientation", "look_at", "orthographic", "perspective"]

Projection = Literal["orthographic", "perspective"]


def anatomical_orientation(view: str, directions: ArrayLike) -> tuple[Vector, Vector]:
    """The ``orientation`` (towards the eye, image up; box frame xyz) of an anatomical view
    (:data:`haarvol.scene.frames.VIEWS`) of a box whose axes x, y, z run along the columns
    of ``directions`` (3x3, world RAS+ unit vectors; orthogonalised first, so a sheared
    affine is shown by its nearest rotation)."""
    if view not in VIEWS:
        raise InvalidInputError(f"view {view!r}: expected one of {', '.join(VIEWS)}")
    u, _, vt = np.linalg.svd(np.asarray(directions, np.float64))
    rotation = u @ vt                       # box -> world, orthonormal
    toward, up = (rotation.T @ np.asarray(v, np.float64) for v in VIEWS[view])
    tx, ty, tz = (float(v) for v in toward)
    ux, uy, uz = (float(v) for v in up)
    return (tx, ty, tz), (ux, uy, uz)


def look_at(eye: ArrayLike, forward: ArrayLike, up: ArrayLike) -> NDArray[np.float64]:
    """The view matrix of an eye at ``eye`` (world xyz) looking along ``forward``."""
    f = np.asarray(forward, np.float64)
    f = f / np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, np.float64))
    if np.linalg.norm(r) < 1e-12:
        raise InvalidInputError("the up vector is parallel to the view direction")
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = r, u, -f
    view[:3, 3] = -view[:3, :3] @ np.asarray(eye, np.float64)
    return view


def orthographic(half_width: float, half_height: float, near: float, far: float) -> NDArray[np.float64]:
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = 1.0 / half_width, 1.0 / half_height
    proj[2, 2], proj[2, 3] = -2.0 / (far - near), -(far + near) / (far - near)
    proj[3, 3] = 1.0
    return proj


def perspective(focal_x: float, focal_y: float, near: float, far: float) -> NDArray[np.float64]:
    """``focal_*`` = 1 / tan(half field of view) per image axis."""
    proj = np.zeros((4, 4))
    proj[0, 0], proj[1, 1] = focal_x, focal_y
    proj[2, 2], proj[2, 3] = -(far + near) / (far - near), -2.0 * far * near / (far - near)
    proj[3, 2] = -1.0
    return proj


@dataclass(frozen=True, eq=False)
class Frame:
    """A camera resolved for one box and image size: what both renderers draw with."""

    view: NDArray[np.float64]        # 4x4, world xyz -> eye
    projection: NDArray[np.float64]  # 4x4, eye -> clip
    eye: NDArray[np.float64]         # world xyz
    forward: NDArray[np.float64]     # unit view direction, world xyz
    orthographic: bool
    near: float
    far: float
    size: tuple[int, int]            # (width, height) in pixels

    @property
    def view_projection(self) -> NDArray[np.float64]:
        return self.projection @ self.view

    def depth(self, points: ArrayLike) -> NDArray[np.float64]:
        """Distance of world points in front of the eye, along ``forward``."""
        return (np.asarray(points, np.float64) - self.eye) @ self.forward

    def rays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Origins and unit directions ``(height, width, 3)`` through every pixel centre,
        row 0 at the top of the image (as the GL image is returned)."""
        width, height = self.size
        x = (2.0 * (np.arange(width) + 0.5) / width) - 1.0
        y = 1.0 - (2.0 * (np.arange(height) + 0.5) / height)
        ndc_x, ndc_y = np.meshgrid(x, y)
        inverse = np.linalg.inv(self.view_projection)

        def unproject(z: float) -> NDArray[np.float64]:
            clip = np.stack([ndc_x, ndc_y, np.full_like(ndc_x, z), np.ones_like(ndc_x)], axis=-1)
            world: NDArray[np.float64] = clip @ inverse.T
            return world[..., :3] / world[..., 3:]

        near, far = unproject(-1.0), unproject(1.0)
        direction = far - near
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        return near, direction


@dataclass(frozen=True)
class Camera:
    """An orbit camera (``azimuth``/``elevation`` in degrees, ``distance`` from
    ``target``), or a fixed ``view`` matrix; see the module docstring.

    ``orientation`` ``(toward, up)``: unit vectors of the box frame (xyz) from the target
    towards the eye and up the image, replacing ``azimuth``/``elevation`` (as
    :func:`anatomical_orientation` gives them); distance and target as for the orbit.

    ``distance`` ``None``: far enough that the box's bounding sphere fits the image.
    ``target`` ``None``: the box centre; else a world point in ``(z, y, x)`` order.
    ``zoom`` > 1 magnifies. ``ortho_height`` fixes the orthographic view height in world
    units (default: the bounding sphere's diameter, so any rotation fits).
    """

    azimuth: float = 30.0
    elevation: float = 20.0
    distance: float | None = None
    target: tuple[float, float, float] | None = None
    projection: Projection = "orthographic"
    fov_y: float = 30.0
    zoom: float = 1.0
    ortho_height: float | None = None
    view: NDArray[np.float64] | None = None
    orientation: tuple[Vector, Vector] | None = None

    def __post_init__(self) -> None:
        if self.projection not in ("orthographic", "perspective"):
            raise InvalidInputError(f"projection must be 'orthographic' or 'perspective', got {self.projection!r}")
        if not 0 < self.fov_y < 180:
            raise InvalidInputError(f"fov_y must be within (0, 180) degrees, got {self.fov_y}")
        if not self.zoom > 0:
            raise InvalidInputError(f"zoom must be positive, got {self.zoom}")
        if self.distance is not None and not self.distance > 0:
            raise InvalidInputError(f"distance must be positive, got {self.distance}")
        if self.view is not None:
            view = np.asarray(self.view, np.float64)
            if view.shape != (4, 4) or not np.all(np.isfinite(view)):
                raise InvalidInputError("a view matrix must be a finite 4x4 array")
            object.__setattr__(self, "view", view)
        if self.orientation is not None:
            toward, up = (np.asarray(v, np.float64) for v in self.orientation)
            if toward.shape != (3,) or up.shape != (3,) or abs(float(toward @ up)) > 1e-9 or not (
                    np.allclose([toward @ toward, up @ up], 1.0, atol=1e-9)):
                raise InvalidInputError(f"orientation must be two perpendicular unit vectors (toward, up), "
                                        f"got {self.orientation}")

    @classmethod
    def orbit(cls, azimuth: float = 30.0, elevation: float = 20.0, distance: float | None = None,
              **kwargs: Any) -> Camera:
        return cls(azimuth=azimuth, elevation=elevation, distance=distance, **kwargs)

    @classmethod
    def from_view_matrix(cls, view: ArrayLike, **kwargs: Any) -> Camera:
        return cls(view=np.asarray(view, np.float64), **kwargs)

    def frame(self, box: ArrayLike, size: tuple[int, int]) -> Frame:
        """Resolve for a volume box ``[0, box]`` (world xyz) and an image ``(width, height)``."""
        box = np.asarray(box, np.float64)
        width, height = int(size[0]), int(size[1])
        aspect = width / height
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64) * box
        if self.target is None:
            target = box / 2.0
        else:
            target = np.asarray(self.target, np.float64)[::-1]  # (z, y, x) -> xyz
        radius = float(np.max(np.linalg.norm(corners - target, axis=1))) or 1.0
        perspective_camera = self.projection == "perspective"
        half_fov = math.radians(self.fov_y) / 2.0
        if self.view is not None:
            view = self.view
            inv = np.linalg.inv(view)
            eye, forward = inv[:3, 3].copy(), -inv[:3, 2]
            forward /= np.linalg.norm(forward)
        else:
            if self.orientation is not None:
                toward_eye, up = (np.asarray(v, np.float64) for v in self.orientation)
            else:
                az, el = math.radians(self.azimuth), math.radians(self.elevation)
                toward_eye = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
                # the azimuthal tangent is never parallel to the view, even straight above
                up = np.cross(np.array([-math.sin(az), math.cos(az), 0.0]), -toward_eye)
            if self.distance is not None:
                distance = self.distance
            elif perspective_camera:
                # fit the bounding sphere in the narrower field of view
                narrow = min(half_fov, math.atan(math.tan(half_fov) * aspect))
                distance = radius / math.sin(narrow)
            else:
                distance = 2.0 * radius
            eye = target + distance * toward_eye
            forward = -toward_eye
            view = look_at(eye, forward, up)
        depths = (corners - eye) @ forward
        if perspective_camera:
            if depths.max() <= 0:
                raise InvalidInputError("the volume is behind the camera")
            near = max(float(depths.min()) * 0.99, float(depths.max()) * 1e-3)
            far = float(depths.max()) * 1.01
            focal_y = self.zoom / math.tan(half_fov)
            projection = perspective(focal_y / aspect, focal_y, near, far)
        else:
            margin = 0.01 * radius
            near, far = float(depths.min()) - margin, float(depths.max()) + margin
            if self.ortho_height is not None:
                half_h = self.ortho_height / 2.0 / self.zoom
            else:
                half_h = radius / self.zoom if aspect >= 1 else radius / (self.zoom * aspect)
            projection = orthographic(half_h * aspect, half_h, near, far)
        return Frame(view, projection, np.asarray(eye, np.float64), np.asarray(forward, np.float64),
                     not perspective_camera, near, far, (width, height))

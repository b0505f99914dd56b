"""Axis order, boxes and placements at the scene's edge: haarvol's ``(z, y, x)`` in a frame
whose axes are ``(x, y, z)``, and that frame in the world of a volume's geometry.

Axes: haarvol is ``(z, y, x)`` with spacing ``(dz, dy, dx)``; scenes (Blender, USD,
OpenVDB) are ``x`` right, ``y`` back, ``z`` up. Functions named ``*_xyz`` take or
return scene order; everything else is haarvol order. The conversion happens here
and in :mod:`haarvol.io.exports.openvdb`, nowhere else.

The *frame* of a loaded volume is the OpenVDB grid's object space (see
:mod:`haarvol.io.exports.openvdb`): the centre of full-resolution voxel ``(z, y, x)`` is at
``(x dx, y dy, z dz)``, a level-``k`` voxel is ``2**k`` voxels large and centred on its
block, so every level's box starts at ``-spacing / 2``. It is the world of the unknown
frame (:meth:`haarvol.volume.geometry.Geometry.from_spacing`); :func:`world_from_frame`
takes it into the world of any geometry (RAS+ millimetres for an oriented one).

Functions that place a level in the world take a *frame*: a
:class:`~haarvol.volume.geometry.Geometry`, or a spacing ``(dz, dy, dx)`` that stands for
its unknown frame (what every export did before world frames, bit for bit).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError
from haarvol.volume.geometry import Geometry

GeometryLike = Geometry | Sequence[float]   # a geometry, or the spacing (dz, dy, dx) of its unknown frame
Vector = tuple[float, float, float]
MILLIMETRE = 0.001   # metres: a geometry's unit (NIfTI, DICOM) in Blender's and USD's metre

# anatomical view -> (the RAS+ direction from the centre towards the eye, the image's up):
# from a side of the patient, superior up; from above or below, anterior up
VIEWS: dict[str, tuple[Vector, Vector]] = {
    "anterior": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "posterior": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "right": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "superior": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "inferior": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
}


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


def as_geometry(frame: GeometryLike) -> Geometry:
    """``frame`` itself, or the unknown frame of a spacing ``(dz, dy, dx)``."""
    if isinstance(frame, Geometry):
        return frame
    if np.any(xyz_from_zyx(frame, "spacing") <= 0):
        raise InvalidInputError(f"spacing must be positive, got {tuple(frame)}")
    return Geometry.from_spacing(frame)


def _moved(geometry: Geometry, position: NDArray[np.float64], origin: Sequence[float] | None) -> None:
    """Add to ``position`` (world ``X, Y, Z``, in place) what moves voxel 0 from the geometry's
    origin to ``origin`` (world ``(Z, Y, X)``; ``None``: nothing). Added after the level's own
    offset, so that an unknown frame's level lands where ``origin + offset`` always put it,
    to the last bit."""
    if origin is not None:
        position += xyz_from_zyx(origin, "origin") - np.asarray(geometry.origin, np.float64)


def level_transform(frame: GeometryLike, level: int = 0, origin: Sequence[float] | None = None
                    ) -> NDArray[np.float64]:
    """The 4x4 index-to-world matrix of a level, OpenVDB's row-vector layout
    (``world = [x, y, z, 1] @ M`` for level indices ``x, y, z``): the transpose of the level's
    full affine (:meth:`Geometry.level`, a level voxel centred on its block) in NIfTI's
    ``(x, y, z)`` index order. ``origin`` (world ``(Z, Y, X)``, haarvol's axis order) replaces
    the world position of voxel 0's centre; ``None`` keeps the frame's."""
    if level < 0:
        raise InvalidInputError(f"level must be >= 0, got {level}")
    geometry = as_geometry(frame)
    matrix: NDArray[np.float64] = geometry.level(level).nifti_affine().T
    _moved(geometry, matrix[3, :3], origin)
    return matrix


def level_position(frame: GeometryLike, level: int = 0, origin: Sequence[float] | None = None,
                   lo: Sequence[int] = (0, 0, 0)) -> NDArray[np.float64]:
    """World ``(X, Y, Z)`` of the centre of level voxel ``lo`` ``(z, y, x)``: full-resolution
    index ``2**level lo + (2**level - 1) / 2`` (the block it averages) through the frame's
    affine; ``origin`` as for :func:`level_transform`."""
    if level < 0:
        raise InvalidInputError(f"level must be >= 0, got {level}")
    geometry = as_geometry(frame)
    scale = float(1 << level)
    index = np.array([(scale - 1.0) / 2.0 + int(v) * scale for v in lo] + [1.0])
    position: NDArray[np.float64] = (geometry.matrix @ index)[:3]
    _moved(geometry, position, origin)
    return position


def level_box(shape: Sequence[int], frame: GeometryLike, level: int = 0, origin: Sequence[float] | None = None,
              lo: Sequence[int] = (0, 0, 0)) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World ``(min, max)`` corners, ``(x, y, z)``, of the voxel cells of a level block
    of ``shape`` ``(z, y, x)`` whose first voxel has level index ``lo`` ``(z, y, x)``: the
    axis-aligned box around them (an oblique frame turns the block in the world)."""
    matrix = level_transform(frame, level, origin)
    first = np.asarray(lo[:3], np.float64)[::-1] - 0.5
    last = first + np.asarray(shape[:3], np.float64)[::-1]
    corners = np.array(list(itertools.product(*zip(first, last))))
    world = corners @ matrix[:3, :3] + matrix[3, :3]
    return world.min(axis=0), world.max(axis=0)


def index_directions(geometry: Geometry) -> NDArray[np.float64]:
    """3x3, column ``i``: the world unit vector index axis ``i`` of ``(x, y, z)`` runs along
    (an unknown frame's is the identity, exactly)."""
    columns = geometry.nifti_affine()[:3, :3]
    directions: NDArray[np.float64] = columns / np.linalg.norm(columns, axis=0)
    return directions


def world_from_frame(geometry: Geometry) -> NDArray[np.float64]:
    """4x4 (column vectors) from the frame (see the module docstring; ``(x dx, y dy, z dz)``
    at voxel ``(z, y, x)``) to the geometry's world: :func:`index_directions` and the origin.
    Exact where the geometry's axes are orthogonal; a sheared affine's directions are not
    orthogonal, and the matrix keeps them."""
    matrix = np.eye(4)
    matrix[:3, :3] = index_directions(geometry)
    matrix[:3, 3] = geometry.origin
    return matrix


def canonical_axes(geometry: Geometry) -> tuple[tuple[int, int, int], tuple[bool, bool, bool]]:
    """How to turn a ``(z, y, x)`` array of ``geometry`` so that its axes increase towards
    superior, anterior and right (RAS+, the nearest axis of each; nibabel's closest
    canonical): ``(order, flips)`` for ``array.transpose(order)`` then flipping the axes
    where ``flips`` is True (see :func:`to_canonical`)."""
    codes = geometry.axis_codes()             # the world direction of index x, y, z
    world = {"R": 0, "L": 0, "A": 1, "P": 1, "S": 2, "I": 2}
    index_of = {world[c]: i for i, c in enumerate(codes)}          # world axis -> index axis (x 0, y 1, z 2)
    order = tuple(2 - index_of[w] for w in (2, 1, 0))              # array axes (z 0, y 1, x 2) for Z, Y, X
    flips = tuple(codes[index_of[w]] in "LPI" for w in (2, 1, 0))
    return (order[0], order[1], order[2]), (flips[0], flips[1], flips[2])


def to_canonical(data: NDArray[Any], geometry: Geometry) -> NDArray[Any]:
    """A view of ``data`` (``(z, y, x[, c])`` of ``geometry``) turned by :func:`canonical_axes`."""
    order, flips = canonical_axes(geometry)
    turned = data.transpose(order + tuple(range(3, data.ndim)))
    return turned[tuple(slice(None, None, -1) if f else slice(None) for f in flips)]


def canonical_geometry(geometry: Geometry, shape: Sequence[int]) -> Geometry:
    """The geometry of what :func:`to_canonical` gives for an array of ``shape`` ``(z, y, x)``:
    every voxel keeps its world position; the directions of its axes are the identity for
    an axis-aligned geometry (an oblique one keeps the rest of its rotation)."""
    order, flips = canonical_axes(geometry)
    to_stored = np.zeros((4, 4))          # canonical index (z, y, x, 1) -> stored index
    to_stored[3, 3] = 1.0
    for axis, (stored, flipped) in enumerate(zip(order, flips)):
        to_stored[stored, axis] = -1.0 if flipped else 1.0
        to_stored[stored, 3] = shape[stored] - 1.0 if flipped else 0.0
    affine = geometry.matrix @ to_stored
    rows = tuple((float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in affine.tolist())
    return replace(geometry, affine=rows)


def root_matrix(geometry: Geometry, shape: Sequence[int], size: float, metres_per_unit: float = 1.0
                ) -> NDArray[np.float64]:
    """The world matrix (column vectors, scene units) of the root of a loaded volume: its
    origin is the volume's centre, its children (in the frame) sit at ``-centre`` in its space.

    ``size > 0``: the volume's longest side is ``size`` scene units, its centre at the
    scene's origin, turned as the geometry lies (superior along +Z for a RAS+ frame; the
    unknown frame is not turned). ``size <= 0``: where the geometry puts it, in world
    millimetres, :data:`MILLIMETRE` metres each, in scene units of ``metres_per_unit``
    metres (Blender's unit scale)."""
    low, high = volume_box_xyz(shape, geometry.spacing)
    turn = world_from_frame(geometry)
    if size > 0:
        turn[:3, 3] = 0.0
        scale = fit_scale(shape, geometry.spacing, size)
    else:
        if not (np.isfinite(metres_per_unit) and metres_per_unit > 0):
            raise InvalidInputError(f"metres per scene unit must be positive, got {metres_per_unit}")
        turn[:3, 3] += turn[:3, :3] @ ((low + high) / 2.0)
        scale = MILLIMETRE / metres_per_unit
    matrix: NDArray[np.float64] = np.diag([scale, scale, scale, 1.0]) @ turn
    return matrix

"""What both renderers share: the volume as texels, and where the planes go.

:func:`prepare` turns a ``(z, y, x)`` (or ``(z, y, x, 4)`` RGBA) array of any dtype into
the texels the GL texture holds, bit for bit what the numpy reference samples:
integers whose range fits 16 bits become ``uint16`` offsets from the minimum
(``nu2`` textures, exact under linear filtering on llvmpipe, unlike 8-bit ones), other
data ``float32``. :func:`view_planes` places the view-aligned planes and
:func:`clip_planes` cuts each with the box into a convex polygon (a triangle fan);
:func:`stack_slices` picks the axis-aligned stack and its slices, back to front.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError, UnsupportedDtypeError
from haarvol.render.camera import Frame
from haarvol.render.transfer import auto_window
from haarvol.stream.lod import slice_indices
from haarvol.volume.stats import ValueStats, value_stats

__all__ = ["Prepared", "prepare", "view_planes", "clip_planes", "stack_axis", "stack_slices", "Slices", "METHODS",
           "JITTER_TILE", "jitter_pattern", "jitter_offsets"]

METHODS = ("planes3d", "stacks2d")

Texels: TypeAlias = "NDArray[np.uint16 | np.float32]"  # what a GL texture holds

# the 12 edges of the unit cube, as pairs of corner indices (corner i = bits x, y, z)
_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.abs(_CORNERS[a] - _CORNERS[b]).sum() == 1])


@dataclass(frozen=True, eq=False)
class Prepared:
    """A volume ready to texture: texels, their value mapping and the world box.

    ``value = offset + scale * s`` where ``s`` is the normalised texel (``u16 / 65535``
    for ``nu2``, the float itself for ``f4``). ``tex_extent`` is the world size the
    texture spans (shape times spacing, xyz); ``box`` the part drawn (at most that):
    a coarse level of an odd-length axis is half a voxel longer than the full volume,
    and is drawn at the full volume's size.
    """

    texels: Texels                     # (z, y, x) or (z, y, x, 4), uint16 or float32, C-contiguous
    gl_dtype: str                      # "nu2" or "f4"
    offset: float
    scale: float
    spacing: tuple[float, float, float]  # (dz, dy, dx)
    tex_extent: NDArray[np.float64]    # world xyz
    box: NDArray[np.float64]           # world xyz
    rgba: bool
    value_range: tuple[float, float]   # of the data (scalar volumes)
    _memo: dict[str, tuple[float, float]] = field(default_factory=dict, repr=False)
    _stats: list[ValueStats] = field(default_factory=list, repr=False)   # value_stats(), once computed

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        z, y, x = self.texels.shape[:3]
        return x, y, z

    @property
    def components(self) -> int:
        return 4 if self.rgba else 1

    def normalised(self) -> NDArray[np.float64]:
        """The texels as the sampler returns them, float64."""
        if self.gl_dtype == "nu2":
            return self.texels.astype(np.float64) / 65535.0
        return self.texels.astype(np.float64)

    def auto_window(self) -> tuple[float, float]:
        """:func:`haarvol.render.transfer.auto_window` of the texels' values, computed once."""
        if "auto" not in self._memo:
            texels = self.texels[::2, ::2, ::2] if self.texels.size > (1 << 21) else self.texels
            values = self.offset + self.scale * (texels.astype(np.float64) / 65535.0 if self.gl_dtype == "nu2"
                                                 else texels.astype(np.float64))
            self._memo["auto"] = auto_window(values)
        return self._memo["auto"]

    def value_stats(self) -> ValueStats:
        """The :class:`~haarvol.volume.stats.ValueStats` of the values the texels hold
        (``offset`` plus the texel: exact histograms for integer data), computed once."""
        if not self._stats:
            self._stats.append(value_stats(self.texels).shifted(self.offset))
        return self._stats[0]

    @property
    def min_spacing(self) -> float:
        return float(min(self.spacing))


def prepare(volume: ArrayLike, spacing: Sequence[float] = (1.0, 1.0, 1.0), *,
            extent: Sequence[float] | None = None) -> Prepared:
    """Texels of ``volume`` with ``spacing`` ``(dz, dy, dx)``; ``extent`` ``(z, y, x)``
    is the world size to draw (default ``shape * spacing``)."""
    data = np.asarray(volume)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim not in (3, 4) or (data.ndim == 4 and data.shape[3] != 4):
        raise InvalidInputError(f"render needs a (z, y, x) scalar or (z, y, x, 4) RGBA volume, got shape "
                                f"{data.shape}; pick channels first (e.g. volume[..., :4] or one channel)")
    if data.size == 0:
        raise InvalidInputError("cannot render an empty volume")
    if data.dtype.kind not in "uifb":
        raise UnsupportedDtypeError(f"cannot render a volume of dtype {data.dtype}")
    spacing = tuple(float(s) for s in spacing)
    if len(spacing) != 3 or not all(s > 0 and math.isfinite(s) for s in spacing):
        raise InvalidInputError(f"spacing must be three positive lengths (dz, dy, dx), got {spacing}")
    tex_extent = np.array(data.shape[:3][::-1], np.float64) * np.array(spacing[::-1])
    if extent is None:
        box = tex_extent.copy()
    else:
        box = np.asarray([float(e) for e in extent], np.float64)[::-1]
        if box.shape != (3,) or np.any(box <= 0):
            raise InvalidInputError(f"extent must be three positive lengths (z, y, x), got {extent}")
        box = np.minimum(box, tex_extent)
    rgba = data.ndim == 4
    if data.dtype.kind == "b":
        data = data.astype(np.uint8)
    if rgba:
        texels, gl_dtype, offset, scale, value_range = _rgba_texels(data)
    else:
        texels, gl_dtype, offset, scale, value_range = _scalar_texels(data)
    return Prepared(np.ascontiguousarray(texels), gl_dtype, offset, scale, spacing, tex_extent, box, rgba,
                    value_range)


def _scalar_texels(data: NDArray[Any]) -> tuple[Texels, str, float, float, tuple[float, float]]:
    if data.dtype.kind in "ui":
        low, high = int(data.min()), int(data.max())
        if high - low <= 65535:
            # exact: the offset from the minimum, normalised by the sampler; the cast and
            # the subtraction wrap modulo 2**16, and the true offset fits, so it is exact
            texels = data.astype(np.uint16)
            if low:
                texels -= np.uint16(low % 65536)
            return texels, "nu2", float(low), 65535.0, (float(low), float(high))
        texels = (data.astype(np.float64) - low).astype(np.float32)
        return texels, "f4", float(low), 1.0, (float(low), float(high))
    finite = np.isfinite(data)
    if not finite.any():
        raise InvalidInputError("the volume has no finite values")
    lowest, highest = float(data[finite].min()), float(data[finite].max())
    # non-finite voxels would poison the filtering of their neighbours: show them as the minimum
    texels = np.where(finite, data, lowest).astype(np.float32) if not finite.all() else data.astype(np.float32)
    return texels, "f4", 0.0, 1.0, (lowest, highest)


def _rgba_texels(data: NDArray[Any]) -> tuple[Texels, str, float, float, tuple[float, float]]:
    if data.dtype == np.uint8:
        return data.astype(np.uint16) * np.uint16(257), "nu2", 0.0, 1.0, (0.0, 1.0)
    if data.dtype == np.uint16:
        return data, "nu2", 0.0, 1.0, (0.0, 1.0)
    if data.dtype.kind == "f":
        return np.clip(np.nan_to_num(data, nan=0.0), 0.0, 1.0).astype(np.float32), "f4", 0.0, 1.0, (0.0, 1.0)
    raise UnsupportedDtypeError(f"RGBA volumes must be uint8, uint16 or float in [0, 1], got {data.dtype}")


def default_planes(frame: Frame, box: NDArray[np.float64], spacing: float) -> int:
    """One view-aligned plane per ``spacing`` (the smallest voxel spacing) of depth."""
    depths = frame.depth(_CORNERS * box)
    return max(1, math.ceil((float(depths.max()) - float(depths.min())) / spacing - 1e-9))


JITTER_TILE = 64   # the jitter pattern repeats every 64 pixels in x and y


def jitter_pattern() -> NDArray[np.float32]:
    """Per-pixel plane offsets in ``[0, 1)``, ``(64, 64)`` float32, indexed ``[y % 64, x % 64]``
    with ``(x, y)`` GL's window pixel (``y`` counted from the bottom row).

    Interleaved gradient noise (Jimenez 2014), ``fract(52.9829189 * fract(0.06711056 x +
    0.00583715 y))``: neighbouring pixels get offsets far apart, so the bands of fixed-depth
    planes break up into fine grain rather than a coarse noise. Evaluated once in float64 and
    stored as a float32 table, which the GL shader fetches texel by texel: both renderers
    use the very same offsets, and every render is reproducible.
    """
    y, x = np.mgrid[0:JITTER_TILE, 0:JITTER_TILE].astype(np.float64)
    inner = np.modf(0.06711056 * x + 0.00583715 * y)[0]
    pattern: NDArray[np.float32] = np.modf(52.9829189 * inner)[0].astype(np.float32)   # max 0.99986: below 1
    return pattern


def jitter_offsets(size: tuple[int, int], step: float) -> NDArray[np.float64]:
    """The shift along the planes' normal of every pixel's samples, ``(height, width)``
    (row 0 at the top), in world units: ``(pattern - 0.5) * step``, so each sample stays
    inside its own slab of depth and the slabs still tile the box."""
    width, height = size
    rows = (height - 1 - np.arange(height)) % JITTER_TILE    # GL counts window rows from the bottom
    cols = np.arange(width) % JITTER_TILE
    offsets: NDArray[np.float64] = (jitter_pattern()[rows[:, None], cols[None, :]].astype(np.float64) - 0.5) * step
    return offsets


def view_planes(frame: Frame, box: NDArray[np.float64], planes: int) -> tuple[NDArray[np.float64], float]:
    """Depths (along ``frame.forward``, from the eye) of ``planes`` evenly spaced planes
    through the box, back to front, and their spacing. Each plane sits in the middle of
    its slab of depth, so ``planes`` slabs tile the box exactly."""
    if planes < 1:
        raise InvalidInputError(f"the number of planes must be at least 1, got {planes}")
    depths = frame.depth(_CORNERS * box)
    low, high = float(depths.min()), float(depths.max())
    step = (high - low) / planes
    centres = low + (np.arange(planes)[::-1] + 0.5) * step
    if not frame.orthographic:
        centres = centres[centres > frame.near]  # planes behind the near plane would be clipped
    return centres, step


def clip_planes(frame: Frame, box: NDArray[np.float64], depths: NDArray[np.float64]) -> NDArray[np.float64]:
    """Triangles ``(n, 3, 3)`` (world xyz, float64) of the planes ``depth = d`` cut by
    the box ``[0, box]``, plane after plane in the order of ``depths``."""
    corners = _CORNERS * box
    f = frame.forward
    # signed distance of every corner from every plane: (planes, 8)
    signed = (corners - frame.eye) @ f - depths[:, None]
    sa, sb = signed[:, _EDGES[:, 0]], signed[:, _EDGES[:, 1]]
    # half-open test: an edge crossing at a corner is counted once, not by its two edges
    crossing = ((sa <= 0) & (sb > 0)) | ((sb <= 0) & (sa > 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crossing, sa / (sa - sb), 0.0)
    a, b = corners[_EDGES[:, 0]], corners[_EDGES[:, 1]]
    points = a[None] + t[..., None] * (b - a)[None]            # (planes, 12, 3)
    count = crossing.sum(axis=1)
    keep = count >= 3
    points, crossing, count = points[keep], crossing[keep], count[keep]
    if len(points) == 0:
        return np.zeros((0, 3, 3))
    # order each polygon's vertices by angle around their centroid, in the plane's basis
    centroid = (points * crossing[..., None]).sum(axis=1) / count[:, None]
    right = frame.view[0, :3]
    up = frame.view[1, :3]
    rel = points - centroid[:, None]
    angle = np.arctan2(rel @ up, rel @ right)
    angle = np.where(crossing, angle, np.inf)
    order = np.argsort(angle, axis=1, kind="stable")
    ordered = np.take_along_axis(points, order[..., None], axis=1)[:, :6]   # at most 6 vertices
    fans = []
    for k in range(1, 5):          # triangles (0, k, k + 1) of the fan, while the polygon has them
        has = count > k + 1
        tri = np.stack([ordered[:, 0], ordered[:, k], ordered[:, k + 1]], axis=1)
        fans.append(np.where(has[:, None, None], tri, np.nan))
    triangles: NDArray[np.float64] = np.stack(fans, axis=1).reshape(-1, 3, 3)  # plane-major: drawing order is kept
    drawn: NDArray[np.float64] = triangles[~np.isnan(triangles[:, 0, 0])]
    return drawn


def stack_axis(frame: Frame) -> int:
    """The world axis (0 x, 1 y, 2 z) whose stack faces the viewer most."""
    return int(np.argmax(np.abs(frame.forward)))


@dataclass(frozen=True)
class Slices:
    """The slices of the stack facing the viewer, as :func:`stack_slices` picks them."""

    axis: int                           # world axis, 0 x, 1 y, 2 z
    indices: NDArray[np.integer[Any]]   # texel layers drawn, back to front
    positions: NDArray[np.float64]      # their world coordinate along the axis
    step: float               # world distance between drawn slices


def stack_slices(frame: Frame, prepared: Prepared, planes: int | None = None) -> Slices:
    """The stack facing the viewer: its slices through voxel centres inside the box
    (``planes`` of them, evenly chosen, if fewer than all), back to front."""
    axis = stack_axis(frame)
    n = prepared.shape_xyz[axis]
    pitch = prepared.tex_extent[axis] / n
    centres = (np.arange(n) + 0.5) * pitch
    valid = int(np.count_nonzero(centres <= prepared.box[axis] + 1e-9 * pitch)) or 1
    indices = slice_indices(valid, planes)
    step = pitch * valid / len(indices)
    positions = centres[indices]
    if frame.orthographic:
        key = -positions * np.sign(frame.forward[axis] or 1.0)   # far side first
    else:
        key = -np.abs(positions - frame.eye[axis])
    order = np.argsort(key, kind="stable")
    return Slices(axis, indices[order], positions[order], float(step))

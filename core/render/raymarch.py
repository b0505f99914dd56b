"""An independent ray-marched reference: what the slice renderers approximate.

:func:`ray_march` shares nothing with the slicing code but the camera (the view) and the
transfer function (the classification): each pixel's ray is clipped to the box by the
slab method, sampled every ``step`` world units (each sample in the middle of its
segment, the last segment shortened to end at the exit), the raw data values are
interpolated trilinearly in voxel space (voxel ``(z, y, x)`` centred at
``((x + 0.5) dx, ...)``, clamped at the border), classified, corrected for the segment
length and composited front to back in float64. At a step well below the voxel size it
converges to the emission-absorption integral, so images of the slice renderers can be
scored against it: the bands fixed-depth planes cut into a surface are error against it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError
from haarvol.render.camera import Camera
from haarvol.render.transfer import TransferFunction, correct_opacity

__all__ = ["ray_march"]


def _interpolate(data: NDArray[np.float64], voxel: NDArray[np.float64]) -> NDArray[np.float64]:
    """Trilinear values of ``data`` ``(z, y, x)`` at continuous voxel indices ``voxel`` ``(n, 3)`` (zyx)."""
    shape = np.array(data.shape)
    base = np.floor(voxel)
    frac = voxel - base
    lo = np.clip(base.astype(np.int64), 0, shape - 1)
    hi = np.clip(base.astype(np.int64) + 1, 0, shape - 1)
    out = np.zeros(len(voxel))
    for corner in range(8):
        pick = [(corner >> k) & 1 for k in range(3)]
        index = tuple(np.where(pick[k], hi[:, k], lo[:, k]) for k in range(3))
        weight = np.prod([frac[:, k] if pick[k] else 1.0 - frac[:, k] for k in range(3)], axis=0)
        out += weight * data[index]
    return out


def ray_march(volume: ArrayLike, spacing: Sequence[float], transfer: TransferFunction, *,
              camera: Camera | None = None, size: tuple[int, int] = (64, 64), step: float = 0.25,
              extent: Sequence[float] | None = None) -> NDArray[np.float64]:
    """Premultiplied RGBA ``(height, width, 4)`` float64, row 0 at the top, of the scalar
    ``volume`` ``(z, y, x)`` with ``spacing`` ``(dz, dy, dx)``, seen by ``camera`` and
    classified by ``transfer`` (its window and opacity unit set, as a renderer resolved
    it: ``Renderer.last["transfer"]``); ``extent`` ``(z, y, x)`` is the world box drawn
    (default ``shape * spacing``), ``step`` the sampling distance in world units."""
    data = np.asarray(volume, np.float64)
    if data.ndim != 3:
        raise InvalidInputError(f"ray_march needs a (z, y, x) scalar volume, got shape {data.shape}")
    if not transfer.resolved_window or transfer.unit is None:
        raise InvalidInputError(f"transfer function {transfer.name!r} needs its window and opacity unit set "
                                "(use the one a renderer resolved)")
    if not step > 0:
        raise InvalidInputError(f"ray_march step must be a positive length, got {step}")
    zyx = np.asarray([float(s) for s in spacing])
    box = (np.asarray([float(e) for e in extent]) if extent is not None else zyx * data.shape)[::-1]   # xyz
    frame = (camera or Camera()).frame(box, size)
    origins, directions = frame.rays()
    origins, directions = origins.reshape(-1, 3), directions.reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (0.0 - origins) / directions
        t1 = (box - origins) / directions
    near = np.nan_to_num(np.minimum(t0, t1), nan=-np.inf).max(axis=1)
    far = np.nan_to_num(np.maximum(t0, t1), nan=np.inf).min(axis=1)
    hit = np.flatnonzero(far > np.maximum(near, 0.0))
    rgba = np.zeros((len(origins), 4))
    colour, alpha = np.zeros((len(hit), 3)), np.zeros(len(hit))
    entry, length = np.maximum(near[hit], 0.0), far[hit] - np.maximum(near[hit], 0.0)
    ratio_full = step / transfer.unit
    for k in range(int(np.ceil(length.max() / step)) if len(hit) else 0):
        live = np.flatnonzero((length > k * step) & (alpha < 1.0 - 1e-9))   # still inside, not yet opaque
        if len(live) == 0:
            break
        seg = np.minimum(step, length[live] - k * step)
        t = entry[live] + k * step + 0.5 * seg
        world = origins[hit[live]] + t[:, None] * directions[hit[live]]
        values = _interpolate(data, world[:, ::-1] / zyx - 0.5)
        rgb_a = transfer.lookup(values)
        a = correct_opacity(rgb_a[:, 3], ratio_full * seg / step)
        weight = (1.0 - alpha[live]) * a
        colour[live] += weight[:, None] * rgb_a[:, :3]
        alpha[live] += weight
    rgba[hit, :3], rgba[hit, 3] = colour, alpha
    image: NDArray[Any] = rgba.reshape(size[1], size[0], 4)
    return image

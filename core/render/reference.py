"""The numpy reference: the GL renderer's compositing, ray by ray, in float64.

For every pixel centre the ray is intersected with each plane the GL renderer draws
(the same depths and slices, from :mod:`haarvol.render.geometry`); where the hit lies in
the box the texture is sampled as GL samples it (trilinear, clamp to edge, texel centres
at ``(i + 0.5) / n``; a ``stacks2d`` slice is sampled bilinearly, and a jittered one
between its two neighbouring layers, which is the same trilinear formula), the transfer
function is applied, the opacity corrected for the ray's length through the
slab between planes, and the samples are composited back to front with premultiplied
"over". With ``jitter`` (the default) every pixel's samples move along its ray by its
offset from :func:`~haarvol.render.geometry.jitter_offsets`, within the slab.
:func:`composite_along_axis` is the plain slice compositing of an axis-aligned
orthographic view, one pixel per voxel, with no resampling at all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError
from haarvol.render.camera import Camera
from haarvol.render.geometry import (
    METHODS,
    Prepared,
    default_planes,
    jitter_offsets,
    prepare,
    stack_slices,
    view_planes,
)
from haarvol.render.transfer import AUTO, TransferFunction, auto_transfer, correct_opacity, preset
from haarvol.volume.stats import Modality, ValueStats, guess_modality

__all__ = ["render_reference", "composite_along_axis", "resolve_transfer", "classify"]


def resolve_transfer(transfer: TransferFunction | str | None, prepared: Prepared,
                     window: tuple[float, float] | None = None, *, stats: ValueStats | None = None,
                     modality: Modality | None = None, hint: str | None = None) -> TransferFunction:
    """A transfer function with a concrete window and opacity unit for this volume.

    ``None`` or ``"auto"`` is :func:`~haarvol.render.transfer.auto_transfer` of ``modality``
    (None: guessed from the source's ``hint`` and the stats) and ``stats`` (None: those of
    the texels' values); ``window`` (width, centre) then replaces its window. A window left
    open is taken from the texels' values, so GL and the reference, given the same volume,
    always resolve to the same function.
    """
    if transfer is None or (isinstance(transfer, str) and transfer.lower() == AUTO):
        values = stats if stats is not None else prepared.value_stats()
        transfer = auto_transfer(modality if modality is not None else guess_modality(hint, values), values)
    elif isinstance(transfer, str):
        transfer = preset(transfer)
    if window is not None:
        transfer = transfer.with_window(*window)
    if not prepared.rgba and not transfer.resolved_window:
        transfer = transfer.resolved(value_range=prepared.auto_window())
    if transfer.unit is None:
        transfer = transfer.with_unit(prepared.min_spacing)
    return transfer


def classify(prepared: Prepared, transfer: TransferFunction, samples: NDArray[np.float64]) -> NDArray[np.float64]:
    """Non-premultiplied RGBA of normalised texel samples (``(..., 1)`` or ``(..., 4)``)."""
    if prepared.rgba:
        return samples
    return transfer.lookup(prepared.offset + prepared.scale * samples[..., 0])


def _linear(coord: NDArray[np.float64], n: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """GL linear filtering along one axis: the two texels and the weight of the second."""
    x = coord * n - 0.5
    floor = np.floor(x)
    w = x - floor
    i0 = floor.astype(np.int64)
    return np.clip(i0, 0, n - 1), np.clip(i0 + 1, 0, n - 1), w


def trilinear(texels: NDArray[np.float64], tex: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sample ``texels`` ``(z, y, x[, c])`` at texture coordinates ``tex`` ``(..., 3)`` (xyz)."""
    values = texels if texels.ndim == 4 else texels[..., None]
    nz, ny, nx = values.shape[:3]
    x0, x1, wx = _linear(tex[..., 0], nx)
    y0, y1, wy = _linear(tex[..., 1], ny)
    z0, z1, wz = _linear(tex[..., 2], nz)
    wx, wy, wz = wx[..., None], wy[..., None], wz[..., None]

    def at(z: NDArray[np.int64], y: NDArray[np.int64]) -> NDArray[np.float64]:
        along_x: NDArray[np.float64] = values[z, y, x0] * (1 - wx) + values[z, y, x1] * wx
        return along_x

    sample: NDArray[np.float64] = ((at(z0, y0) * (1 - wy) + at(z0, y1) * wy) * (1 - wz)
                                   + (at(z1, y0) * (1 - wy) + at(z1, y1) * wy) * wz)
    return sample


def render_reference(volume: NDArray[Any] | Prepared, spacing: Sequence[float] = (1.0, 1.0, 1.0), *,
                     transfer: TransferFunction | str | None = None, camera: Camera | None = None,
                     size: tuple[int, int] = (64, 64), method: str = "planes3d", planes: int | None = None,
                     extent: Sequence[float] | None = None, jitter: bool = True, margin: float = 0.0
                     ) -> NDArray[np.float64]:
    """The image ``(height, width, 4)`` (premultiplied RGBA, float64, row 0 at the top)
    the GL renderer draws for the same arguments; see :meth:`Renderer.render`.

    ``margin`` (world units) grows the box for the inside test only (negative: shrinks
    it). Tests render with ``+m`` and ``-m`` to find the pixels whose centres lie on a
    polygon edge, where coverage is the rasteriser's call (llvmpipe snaps vertices to
    1/256 pixel) and one sample more or fewer is no error.
    """
    if method not in METHODS:
        raise InvalidInputError(f"method must be one of {METHODS}, got {method!r}")
    prepared = volume if isinstance(volume, Prepared) else prepare(volume, spacing, extent=extent)
    tf = resolve_transfer(transfer, prepared)
    unit = tf.unit
    assert unit is not None  # resolve_transfer always sets it
    frame = (camera or Camera()).frame(prepared.box, size)
    origins, directions = frame.rays()
    texels = prepared.normalised()
    image = np.zeros(origins.shape[:2] + (4,))
    box = prepared.box
    if method == "planes3d":
        count = planes if planes is not None else default_planes(frame, box, prepared.min_spacing)
        depths, step = view_planes(frame, box, count)
        along = directions @ frame.forward                         # cos of the ray to the planes' normal
        start = (origins - frame.eye) @ frame.forward
        crossings = [(depth - start) / along for depth in depths]
    else:
        slices = stack_slices(frame, prepared, planes)
        step = slices.step
        along = directions[..., slices.axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            crossings = [(position - origins[..., slices.axis]) / along for position in slices.positions]
    # the sample moves along the ray so that its depth across the planes moves by the offset
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = (jitter_offsets(size, step) / along if jitter else np.zeros(along.shape))[..., None] * directions
    ratio = step / (unit * np.abs(along))
    for t in crossings:
        points = origins + t[..., None] * directions
        if method == "planes3d":
            inside = np.all((points >= -margin) & (points <= box + margin), axis=-1)
        else:
            inside = np.isfinite(t) & _in_plane(points, box, slices.axis, margin)
        if not inside.any():
            continue
        samples = trilinear(texels, (points[inside] + shift[inside]) / prepared.tex_extent)
        _over(image, inside, classify(prepared, tf, samples), ratio[inside])
    return image


def _in_plane(points: NDArray[np.float64], box: NDArray[np.float64], axis: int, margin: float
              ) -> NDArray[np.bool_]:
    """Inside the box's cross-section (the slice's own coordinate is on the plane by construction)."""
    others = [k for k in range(3) if k != axis]
    inside: NDArray[np.bool_] = np.all((points[..., others] >= -margin) & (points[..., others] <= box[others] + margin),
                                       axis=-1)
    return inside


def _over(image: NDArray[np.float64], where: NDArray[np.bool_], rgba: NDArray[np.float64], ratio: NDArray[np.float64]
          ) -> None:
    """Composite ``rgba`` (non-premultiplied, per unit length) over ``image[where]``."""
    alpha = correct_opacity(rgba[:, 3], ratio)
    source = np.concatenate([rgba[:, :3] * alpha[:, None], alpha[:, None]], axis=1)
    image[where] = source + (1.0 - alpha[:, None]) * image[where]


def composite_along_axis(volume: NDArray[Any], spacing: Sequence[float], transfer: TransferFunction, *,
                         axis: int = 0, towards_higher: bool = False) -> NDArray[np.float64]:
    """Premultiplied RGBA of every ray through voxel centres along array ``axis``
    (``(z, y, x)`` numbering), without resampling. The viewer sits on the high side of
    the axis (``towards_higher=False``: looking towards index 0) or the low side; the
    result keeps the other two array axes in their order."""
    prepared = prepare(volume, spacing)
    tf = resolve_transfer(transfer, prepared)
    assert tf.unit is not None  # resolve_transfer always sets it
    rgba = classify(prepared, tf, prepared.normalised()[..., None] if not prepared.rgba else prepared.normalised())
    ratio = float(spacing[axis]) / tf.unit
    slabs = np.moveaxis(rgba, axis, 0)
    order = range(len(slabs)) if not towards_higher else range(len(slabs) - 1, -1, -1)  # far slices first
    out = np.zeros(slabs.shape[1:3] + (4,))
    for k in order:
        alpha = correct_opacity(slabs[k][..., 3], ratio)
        source = np.concatenate([slabs[k][..., :3] * alpha[..., None], alpha[..., None]], axis=-1)
        out = source + (1.0 - alpha[..., None]) * out
    return out

"""Stacks of planes for a volume drawn as images: which stack faces a view, where its planes
go, and the texture atlases that hold their slices."""

from __future__ import annotations

import math
import mmap
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError
from haarvol.scene.limits import MAX_TEXTURE_SIDE
from haarvol.stream.lod import slice_indices


def facing_axis(forward_frame: Sequence[float]) -> int:
    """The haarvol axis (0 z, 1 y, 2 x) whose stack of planes faces a view looking along
    ``forward_frame`` (frame xyz) most: the thesis' switch between three stacks."""
    f = np.abs(np.asarray(forward_frame, np.float64))
    if f.shape != (3,) or not np.any(f > 0):
        raise InvalidInputError(f"a view direction must be three numbers, not all zero, got {tuple(forward_frame)}")
    return 2 - int(np.argmax(f))  # xyz index -> zyx axis


@dataclass(frozen=True)
class StackLayout:
    """Planes of a stack along haarvol axis ``axis`` through a level block."""

    axis: int                   # 0 z, 1 y, 2 x
    indices: NDArray[np.float64]  # the block slice each plane shows: between two, interpolated
    positions: NDArray[np.float64]     # frame coordinate of each plane along the axis (a voxel centre)
    step: float                 # frame distance between neighbouring planes
    u_axis: int                 # haarvol axis along the image's width
    v_axis: int                 # haarvol axis along the image's height
    u_range: tuple[float, float]  # frame extent of the quads (voxel cell edges)
    v_range: tuple[float, float]


def stack_layout(axis: int, block_shape: Sequence[int], spacing: Sequence[float], level: int,
                 lo: Sequence[int] = (0, 0, 0), planes: int | None = None) -> StackLayout:
    """Where the planes of a stack go: through the centres of the block's slices along
    ``axis`` (all of them, or ``planes`` evenly chosen), or, for more ``planes`` than
    slices, evenly through the block's depth, each showing the slices linearly
    interpolated at its depth (the first and last half spacing show the edge slices);
    each plane a quad over the cells of the other two axes. The image width follows x (y
    for the x stack), its height z (y for the z stack), so the quads' frame axes are
    x/y, x/z and y/z."""
    if axis not in (0, 1, 2):
        raise InvalidInputError(f"axis must be 0 (z), 1 (y) or 2 (x), got {axis}")
    shape = [int(n) for n in block_shape[:3]]
    n = shape[axis]
    scale = float(1 << level)
    s = [float(v) * scale for v in spacing]
    offset = [(scale - 1.0) / 2.0 * float(v) for v in spacing]

    def centre(ax: int, i: ArrayLike) -> NDArray[np.float64]:
        return offset[ax] + (int(lo[ax]) + np.asarray(i, np.float64)) * s[ax]

    def edge(ax: int) -> tuple[float, float]:
        return float(centre(ax, 0) - s[ax] / 2), float(centre(ax, shape[ax] - 1) + s[ax] / 2)

    if planes is not None and planes > n:
        depths = (np.arange(planes) + 0.5) * n / planes - 0.5
        indices = np.clip(depths, 0.0, n - 1.0)
        positions = centre(axis, depths)
    else:
        indices = slice_indices(n, planes).astype(np.float64)
        positions = centre(axis, indices)
    step = s[axis] * n / len(indices)
    u_axis, v_axis = {0: (2, 1), 1: (2, 0), 2: (1, 0)}[axis]
    return StackLayout(axis, indices, positions, float(step), u_axis, v_axis, edge(u_axis), edge(v_axis))


@dataclass(frozen=True)
class AtlasPage:
    """One texture holding tiles of slices, ``cols`` by ``rows``, each padded by one
    pixel on every side (a copy of its edge) so that linear filtering never bleeds."""

    tiles: tuple[int, ...]      # the planes (indices into the stack) on this page, row-major from the bottom
    cols: int
    rows: int
    tile_w: int                 # slice pixels, without padding
    tile_h: int
    width: int
    height: int

    def uv(self, slot: int) -> tuple[float, float, float, float]:
        """``(u0, v0, u1, v1)`` of the slice (inside its padding) in tile ``slot``."""
        col, row = slot % self.cols, slot // self.cols
        x0, y0 = col * (self.tile_w + 2) + 1, row * (self.tile_h + 2) + 1
        return (x0 / self.width, y0 / self.height, (x0 + self.tile_w) / self.width, (y0 + self.tile_h) / self.height)


def atlas_pages(planes: int, tile_w: int, tile_h: int, max_side: int = MAX_TEXTURE_SIDE) -> list[AtlasPage]:
    """Pack ``planes`` tiles of ``tile_w x tile_h`` slice pixels into as few nearly square
    pages as keep each side at most ``max_side``."""
    pw, ph = tile_w + 2, tile_h + 2
    if planes < 1 or tile_w < 1 or tile_h < 1:
        raise InvalidInputError(f"an atlas needs planes and tiles of at least 1, got {planes}, {tile_w}x{tile_h}")
    if pw > max_side or ph > max_side:
        raise InvalidInputError(f"a {tile_w}x{tile_h} slice does not fit a {max_side}-pixel texture: load a "
                                "coarser level or a region, or use the volume target")
    max_cols, max_rows = max_side // pw, max_side // ph
    per_page = max_cols * max_rows
    pages = []
    for start in range(0, planes, per_page):
        count = min(per_page, planes - start)
        cols = min(max_cols, max(1, math.ceil(math.sqrt(count * ph / pw))))
        rows = -(-count // cols)
        if rows > max_rows:
            rows = max_rows
            cols = -(-count // rows)
        pages.append(AtlasPage(tuple(range(start, start + count)), cols, rows, tile_w, tile_h, cols * pw, rows * ph))
    return pages


def slice_image(block: NDArray[Any], layout: StackLayout, plane: int) -> NDArray[Any]:
    """The ``(height, width)`` image of one plane: rows follow ``v_axis`` upward (row 0
    at the bottom, as Blender stores pixels), columns ``u_axis``."""
    depth = float(layout.indices[plane])
    index = int(np.floor(depth))
    taken = np.take(block, index, axis=layout.axis)          # the two remaining axes, in zyx order
    weight = depth - index
    if weight > 0:  # between two slices
        taken = (1.0 - weight) * taken.astype(np.float32) + weight * np.take(block, index + 1, axis=layout.axis)
    remaining = [a for a in (0, 1, 2) if a != layout.axis]
    # taken's axes are (remaining[0], remaining[1]); rows must be v_axis, columns u_axis
    image: NDArray[Any] = taken if (remaining[0], remaining[1]) == (layout.v_axis, layout.u_axis) else taken.T
    return image


def mapped_zeros(shape: tuple[int, ...]) -> NDArray[np.float32]:
    """float32 zeros in an anonymous memory map of their own, unmapped when the array goes.
    Pages are freed one by one on Blender's main thread once copied into their images; from
    malloc's heap, the last free of a level returned the whole heap top to the system in one
    call (28-72 ms measured for a 512^3 level's 29 pages of a stack), a map only its own
    pages (about a millisecond for 10 MB)."""
    count = math.prod(shape)
    return np.frombuffer(mmap.mmap(-1, max(4 * count, 1)), np.float32, count).reshape(shape)


def atlas_pixels(block: ArrayLike, layout: StackLayout, page: AtlasPage) -> NDArray[np.float32]:
    """The page's pixels, ``(height, width, 4)`` float32 rows bottom-up, tiles padded by
    their edges: each tile's plane in R, the next plane of the stack in G and the one
    before in B (the first and last plane stand in for missing neighbours, as a clamped
    texture does), alpha 1. The neighbours let a material sample between two planes, at a
    jittered depth. Values unchanged, float32."""
    data = np.asarray(block)
    out = mapped_zeros((page.height, page.width, 4))
    out[..., 3] = 1.0
    last = len(layout.indices) - 1
    images: dict[int, NDArray[np.float32]] = {}

    def padded(plane: int) -> NDArray[np.float32]:
        if plane not in images:
            image = slice_image(data, layout, plane).astype(np.float32)
            if image.shape != (page.tile_h, page.tile_w):
                raise InvalidInputError(f"slice {plane} is {image.shape}, the page expects "
                                        f"{(page.tile_h, page.tile_w)}")
            images[plane] = np.pad(image, 1, mode="edge")
        return images[plane]

    for slot, plane in enumerate(page.tiles):
        col, row = slot % page.cols, slot // page.cols
        y0, x0 = row * (page.tile_h + 2), col * (page.tile_w + 2)
        tile = out[y0:y0 + page.tile_h + 2, x0:x0 + page.tile_w + 2]
        for channel, neighbour in enumerate((plane, min(plane + 1, last), max(plane - 1, 0))):
            tile[..., channel] = padded(neighbour)
    return out

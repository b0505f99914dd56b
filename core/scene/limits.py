"""What a scene can hold: grid and texture sizes, plane counts, the memory budget, and the
bricks a block is cut into to stay within them."""

from __future__ import annotations

import math
from collections.abc import Sequence

from haarvol.errors import InvalidInputError
from haarvol.stream.lod import box_at_level
from haarvol.volume.paged import default_budget

MAX_GRID_AXIS = 2048            # voxels per axis of one grid: more fails on some GPUs and crashes some builds


BLENDER_MEMORY_LIMIT = 4 << 30  # bytes of grids above which Blender becomes unresponsive outside Cycles


MAX_TEXTURE_SIDE = 16384        # pixels per side of one image a GPU viewport still draws


MAX_PLANES = 512                # planes per stack by default (the largest level axis, at most this)


# planes per stack at least, by default: a coarse level's few slices are interpolated
# between (depth supersampling), so its planes no longer show as wood-grain rings
MIN_PLANES = 128


PLANE_PIXEL_BYTES = 16         # float RGBA images


GRID_VOXEL_BYTES = 4           # float32 grids


def default_memory_budget(total_ram: int | None = None) -> int:
    """Bytes a loaded level may take in the scene: an eighth of the RAM (haarvol's
    page-cache rule), at least 64 MiB, and never more than Blender's ~4 GiB limit."""
    if total_ram is None:
        return min(default_budget(), BLENDER_MEMORY_LIMIT)
    return int(min(max(total_ram // 8, 64 << 20), BLENDER_MEMORY_LIMIT))


def split_bricks(lo: Sequence[int], hi: Sequence[int], max_axis: int = MAX_GRID_AXIS
                 ) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """The block ``[lo, hi)`` (level indices, z y x) cut into as few bricks as keep every
    axis at most ``max_axis`` voxels, nearly equal, in z-major order. The bricks tile
    the block exactly: neighbours share a face, never a voxel."""
    if max_axis < 1:
        raise InvalidInputError(f"max_axis must be at least 1, got {max_axis}")
    cuts = []
    for a, b in zip(lo, hi):
        n = int(b) - int(a)
        if n < 1:
            raise InvalidInputError(f"an empty block [{tuple(lo)}, {tuple(hi)})")
        parts = -(-n // max_axis)
        edges = [int(a) + (n * i) // parts for i in range(parts + 1)]
        cuts.append(list(zip(edges[:-1], edges[1:])))
    return [((z0, y0, x0), (z1, y1, x1)) for z0, z1 in cuts[0] for y0, y1 in cuts[1] for x0, x1 in cuts[2]]


def volume_bytes(lo: Sequence[int], hi: Sequence[int], level: int, level_shape: Sequence[int]) -> int:
    """Bytes of float32 grids for the region ``[lo, hi)`` (full resolution) at ``level``."""
    a, b = box_at_level(lo, hi, level, level_shape[:3])
    return GRID_VOXEL_BYTES * math.prod(y - x for x, y in zip(a, b))


def default_planes(n: int) -> int | None:
    """Planes of a stack across ``n`` slices by default: one per slice (None), at least
    :data:`MIN_PLANES` (between slices, interpolated) and at most :data:`MAX_PLANES`."""
    if n < MIN_PLANES:
        return MIN_PLANES
    return None if n <= MAX_PLANES else MAX_PLANES


def planes_bytes(block_shape: Sequence[int], axes: Sequence[int] = (0, 1, 2)) -> int:
    """Bytes of float RGBA textures for plane stacks along ``axes`` (0 z, 1 y, 2 x)
    through a block of ``block_shape`` (z, y, x), as many planes as :func:`default_planes`."""
    shape = [int(n) for n in block_shape[:3]]
    total = 0
    for axis in axes:
        others = [shape[i] for i in range(3) if i != axis]
        total += (default_planes(shape[axis]) or shape[axis]) * (others[0] + 2) * (others[1] + 2)
    return total * PLANE_PIXEL_BYTES


def transparent_bounces(planes: int, current: int = 0) -> int:
    """Cycles' ``transparent_max_bounces`` a stack of ``planes`` needs (planes + 8, or
    the scene's own when larger): fewer render black where rays give up."""
    return max(int(current), int(planes) + 8)

"""How an encode cuts a volume: its levels, the brick edge, the bricks' boxes and the
chunks (fine, written by bricks; coarse, written by the coordinator) each level has."""

from __future__ import annotations

import math
from collections.abc import Sequence

from haarvol.errors import InvalidInputError
from haarvol.store.manifest import chunk_key as array_chunk_key
from haarvol.store.meta import StoreMeta, array_path
from haarvol.transform.plan import max_levels, plan, subband_keys

MIN_FINE_CHUNK = 16


COARSE_CHUNK = 64


PREVIEW_EDGE = 32


def default_levels(shape: Sequence[int]) -> int:
    """Cycles until the coarsest level is at most :data:`PREVIEW_EDGE` voxels per axis."""
    longest = max(shape[:3])
    return min(max_levels(shape[:3]), max(0, math.ceil(math.log2(longest / PREVIEW_EDGE)))) if longest > 1 else 0


def choose_brick(levels: int, voxel_bytes: int, budget: int, chunk: int | None = None) -> int:
    """Brick edge ``S`` (a multiple of ``2**levels``) whose working set fits ``budget``.

    A brick's working set is about 8 times its bytes (data, coefficients at up to 8
    bytes per voxel for 32-bit data, the expanded approximations for the error figures);
    the source's page cache takes another quarter of the budget. ``chunk``, the level-1
    chunk edge, fixes ``S = 2 * chunk``.
    """
    bricks_budget = budget - budget // 4
    unit = 1 << levels
    if chunk is not None:
        brick = 2 * chunk
        if chunk < 1 or brick % unit:
            raise InvalidInputError(f"--chunk {chunk}: the level-1 chunk must be a multiple of 2**(levels-1) = "
                                    f"{unit // 2 or 1} for {levels} levels")
    else:
        brick = max(unit, 64)
        while brick * 2 <= 256 and (brick * 2) ** 3 * voxel_bytes * 8 <= bricks_budget:
            brick *= 2
    needed = brick**3 * voxel_bytes * 8
    if needed > bricks_budget:
        raise InvalidInputError(
            f"{levels} levels need bricks of {brick}^3 voxels, about {needed / 2**20:.0f} MiB of working memory; "
            f"the memory budget is {budget / 2**20:.0f} MiB: raise --memory-budget or lower --levels"
        )
    return brick


def bricks_in_flight(brick: int, voxel_bytes: int, budget: int, threads: int) -> int:
    """Bricks one process transforms at once: one per thread, as many as the budget holds
    (each brick's working set as :func:`choose_brick` counts it), at least one."""
    return max(1, min(threads, (budget - budget // 4) // (brick**3 * voxel_bytes * 8)))


def brick_boxes(spatial: Sequence[int], brick: int) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """The bricks' ``(lo, hi)`` spatial boxes in C order."""
    ranges = [range(0, n, brick) for n in spatial]
    boxes: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
    for z in ranges[0]:
        for y in ranges[1]:
            for x in ranges[2]:
                lo = (z, y, x)
                boxes.append((lo, tuple(min(a + brick, n) for a, n in zip(lo, spatial))))
    return boxes


def brick_chunk_keys(meta: StoreMeta, fine: Sequence[bool], lo: Sequence[int], hi: Sequence[int]) -> list[str]:
    """Keys of the fine-level chunks the brick ``[lo, hi)`` writes (one per array and channel)."""
    box = tuple(b - a for a, b in zip(lo, hi)) + ((meta.channels,) if meta.channels > 1 else ())
    p = plan(box, meta.levels, meta.dtype, mode=meta.mode, channel_axis=-1 if meta.channels > 1 else None,
             allow_excess=True)
    pieces: list[tuple[int, str | None, tuple[int, ...]]] = [(meta.levels, None, p.approx_shape(meta.levels))]
    pieces += [(k, key, shape) for k in range(1, meta.levels + 1) for key, shape in p.subband_shapes(k).items()]
    channels = [(c,) for c in range(meta.channels)] if meta.channels > 1 else [()]
    keys = []
    for level, key, shape in pieces:
        if not (fine[-1] if key is None else fine[level - 1]) or not math.prod(shape):
            continue
        edge = meta.chunk_shape(level, key)
        index = tuple((a >> level) // c for a, c in zip(lo, edge[:3]))
        keys += [chunk_key(level, key, index + c) for c in channels]
    return keys


def chunk_key(level: int, key: str | None, index: Sequence[int]) -> str:
    """The store key of chunk ``index`` of the approximation (``key=None``) or a subband."""
    return array_chunk_key(array_path(level, key), index)


JOURNAL = ".haarvol-encode"  # inside the store while it is incomplete; not a zarr node


def coarse_arrays(meta: StoreMeta, fine: tuple[bool, ...]) -> list[tuple[int, str | None]]:
    keys = [(meta.levels, None)] + [(k, key) for k in range(1, meta.levels + 1) for key in subband_keys(3)]
    return [(level, key) for level, key in keys if not (fine[-1] if key is None else fine[level - 1])]

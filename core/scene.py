"""Scene decisions for 3-D applications (the Blender add-on), with no Blender in them.

Everything the add-on decides that is not a call into ``bpy`` lives here, so it is
tested without Blender: where a level goes in a scene, which level a view needs (from
a view or camera matrix, a lens and a pixel count), the region of interest from an
object's bounding box, the memory budget and Blender's size limits, bricks for axes
longer than a GPU texture, file names that are never reused for other content, plane
stacks (which stack faces the view, where its planes go, texture atlases) and the
transfer function as a colour ramp with the opacity a volume or a plane stack needs.

Axes: haarvol is ``(z, y, x)`` with spacing ``(dz, dy, dx)``; scenes (Blender, USD,
OpenVDB) are ``x`` right, ``y`` back, ``z`` up. Functions named ``*_xyz`` take or
return scene order; everything else is haarvol order. The conversion happens here
and in :mod:`haarvol.io.openvdb`, nowhere else.

The *frame* of a loaded volume is the OpenVDB grid's object space (see
:mod:`haarvol.io.openvdb`): the centre of full-resolution voxel ``(z, y, x)`` is at
``(x dx, y dy, z dz)``, a level-``k`` voxel is ``2**k`` voxels large and centred on its
block, so every level's box starts at ``-spacing / 2``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .errors import InvalidInputError
from .lod import box_at_level, level_for_budget, level_for_pixel, slice_indices
from .paged import default_budget

__all__ = [
    "MAX_GRID_AXIS", "BLENDER_MEMORY_LIMIT", "MAX_TEXTURE_SIDE", "MAX_PLANES", "VIEWPORT_SENSOR_MM",
    "zyx_to_xyz", "xyz_to_zyx", "level_box_xyz", "volume_box_xyz", "default_memory_budget",
    "ViewParams", "view_from_viewport", "view_from_camera", "pixel_size_at", "level_for_view",
    "level_for_memory", "automatic_level", "roi_from_points_xyz", "split_bricks", "region_key",
    "level_file_stem", "facing_axis", "StackLayout", "stack_layout", "AtlasPage", "atlas_pages",
    "atlas_pixels", "ramp_points", "extinction_scale", "plane_opacity_exponent", "fit_scale",
    "planes_bytes", "volume_bytes", "transparent_bounces", "slice_image", "is_store", "LevelSummary",
    "SourceInfo", "inspect_source", "cached_store_path", "ensure_store", "orbit_camera",
]

MAX_GRID_AXIS = 2048            # voxels per axis of one grid: more fails on some GPUs and crashes some builds
BLENDER_MEMORY_LIMIT = 4 << 30  # bytes of grids above which Blender becomes unresponsive outside Cycles
MAX_TEXTURE_SIDE = 16384        # pixels per side of one image a GPU viewport still draws
MAX_PLANES = 512                # planes per stack by default (the largest level axis, at most this)
VIEWPORT_SENSOR_MM = 72.0       # Blender's 3D viewport: a 36 mm sensor at zoom 2 (CAMERA_PARAM_ZOOM_INIT_PERSP)
_PLANE_PIXEL_BYTES = 16         # float RGBA images
_GRID_VOXEL_BYTES = 4           # float32 grids


def zyx_to_xyz(values: Sequence[float]) -> tuple:
    """``(z, y, x)`` -> ``(x, y, z)`` (the one axis swap at the scene's edge)."""
    v = tuple(values)
    if len(v) != 3:
        raise InvalidInputError(f"expected three values (z, y, x), got {v}")
    return v[::-1]


def xyz_to_zyx(values: Sequence[float]) -> tuple:
    """``(x, y, z)`` -> ``(z, y, x)``."""
    v = tuple(values)
    if len(v) != 3:
        raise InvalidInputError(f"expected three values (x, y, z), got {v}")
    return v[::-1]


def level_box_xyz(shape: Sequence[int], spacing: Sequence[float], level: int = 0,
                  lo: Sequence[int] = (0, 0, 0)) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``(min, max)`` corners ``(x, y, z)`` of a level block of ``shape`` ``(z, y, x)``
    whose first voxel has level index ``lo``: the voxel cells, as the grid draws them."""
    from .io.openvdb import level_box  # numpy only: openvdb itself loads when a file is written

    return level_box(shape, spacing, level, (0.0, 0.0, 0.0), lo)


def volume_box_xyz(shape: Sequence[int], spacing: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The full-resolution volume's box in its frame, ``(x, y, z)``."""
    return level_box_xyz(shape[:3], spacing, 0)


def fit_scale(shape: Sequence[int], spacing: Sequence[float], size: float) -> float:
    """Scene units per frame unit that make the volume's longest side ``size`` long
    (``size <= 0``: 1, the spacing's own units)."""
    if not size > 0:
        return 1.0
    low, high = volume_box_xyz(shape, spacing)
    return float(size / max(high - low))


def default_memory_budget(total_ram: int | None = None) -> int:
    """Bytes a loaded level may take in the scene: an eighth of the RAM (haarvol's
    page-cache rule), at least 64 MiB, and never more than Blender's ~4 GiB limit."""
    if total_ram is None:
        return min(default_budget(), BLENDER_MEMORY_LIMIT)
    return int(min(max(total_ram // 8, 64 << 20), BLENDER_MEMORY_LIMIT))


# --- views -------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewParams:
    """A view in scene (world) coordinates: what decides the level it needs."""

    eye: np.ndarray             # world xyz
    forward: np.ndarray         # unit view direction, world xyz
    fov: float                  # radians across ``pixels`` (perspective)
    pixels: int                 # pixels across the same image side
    orthographic: bool = False
    ortho_width: float = 0.0    # world units across ``pixels`` (orthographic)


def _matrix(m: Sequence[Sequence[float]]) -> np.ndarray:
    a = np.asarray(m, np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise InvalidInputError("expected a finite 4x4 matrix")
    return a


def _eye_forward(camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    scale = abs(np.linalg.det(linear)) ** (1.0 / 3.0)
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
                     budget: int, bytes_per_voxel: float = _GRID_VOXEL_BYTES) -> int:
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
    return tuple((int(a), int(b)) for a, b in zip(start, stop))  # type: ignore[return-value]


# --- limits and bricks ----------------------------------------------------------------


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
    return _GRID_VOXEL_BYTES * math.prod(y - x for x, y in zip(a, b))


def planes_bytes(block_shape: Sequence[int], axes: Sequence[int] = (0, 1, 2), max_planes: int = MAX_PLANES) -> int:
    """Bytes of float RGBA textures for plane stacks along ``axes`` (0 z, 1 y, 2 x)
    through a block of ``block_shape`` (z, y, x), one plane per slice up to ``max_planes``."""
    shape = [int(n) for n in block_shape[:3]]
    total = 0
    for axis in axes:
        others = [shape[i] for i in range(3) if i != axis]
        total += min(shape[axis], max_planes) * (others[0] + 2) * (others[1] + 2)
    return total * _PLANE_PIXEL_BYTES


def transparent_bounces(planes: int, current: int = 0) -> int:
    """Cycles' ``transparent_max_bounces`` a stack of ``planes`` needs (planes + 8, or
    the scene's own when larger): fewer render black where rays give up."""
    return max(int(current), int(planes) + 8)


# --- names ------------------------------------------------------------------------------


def region_key(source: str, lo: Sequence[int], hi: Sequence[int], *extra: object) -> str:
    """A short hash of what decides a level file's content: the store, the region and
    anything else given (the brick size...). Same key, same voxels."""
    text = "|".join([str(source), ",".join(map(str, lo)), ",".join(map(str, hi))] + [str(e) for e in extra])
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def level_file_stem(name: str, key: str, brick: int = 0, bricks: int = 1) -> str:
    """The stem :func:`haarvol.io.openvdb.level_file_name` numbers per level:
    ``name_key`` (``name_key_b003`` for one of several bricks). With the level's
    sequence number appended, a file name means one content only, so Blender, which
    never reloads a file rewritten in place, always sees the level it is given."""
    safe = "".join(c if c.isalnum() or c in "-." else "_" for c in name).strip("._") or "volume"
    stem = f"{safe}_{key}"
    return stem if bricks <= 1 else f"{stem}_b{brick:03d}"


# --- plane stacks -----------------------------------------------------------------------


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
    indices: np.ndarray         # the block slice each plane shows
    positions: np.ndarray       # frame coordinate of each plane along the axis (a voxel centre)
    step: float                 # frame distance between neighbouring planes
    u_axis: int                 # haarvol axis along the image's width
    v_axis: int                 # haarvol axis along the image's height
    u_range: tuple[float, float]  # frame extent of the quads (voxel cell edges)
    v_range: tuple[float, float]


def stack_layout(axis: int, block_shape: Sequence[int], spacing: Sequence[float], level: int,
                 lo: Sequence[int] = (0, 0, 0), planes: int | None = None) -> StackLayout:
    """Where the planes of a stack go: through the centres of the block's slices along
    ``axis`` (all of them, or ``planes`` evenly chosen), each a quad over the cells of
    the other two axes. The image width follows x (y for the x stack), its height z
    (y for the z stack), so the quads' frame axes are x/y, x/z and y/z."""
    if axis not in (0, 1, 2):
        raise InvalidInputError(f"axis must be 0 (z), 1 (y) or 2 (x), got {axis}")
    shape = [int(n) for n in block_shape[:3]]
    n = shape[axis]
    indices = slice_indices(n, planes)
    scale = float(1 << level)
    s = [float(v) * scale for v in spacing]
    offset = [(scale - 1.0) / 2.0 * float(v) for v in spacing]
    centre = lambda ax, i: offset[ax] + (int(lo[ax]) + np.asarray(i, np.float64)) * s[ax]  # noqa: E731
    positions = centre(axis, indices)
    step = s[axis] * n / len(indices)
    u_axis, v_axis = {0: (2, 1), 1: (2, 0), 2: (1, 0)}[axis]
    edge = lambda ax: (float(centre(ax, 0) - s[ax] / 2), float(centre(ax, shape[ax] - 1) + s[ax] / 2))  # noqa: E731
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


def slice_image(block: np.ndarray, layout: StackLayout, plane: int) -> np.ndarray:
    """The ``(height, width)`` image of one plane: rows follow ``v_axis`` upward (row 0
    at the bottom, as Blender stores pixels), columns ``u_axis``."""
    index = int(layout.indices[plane])
    taken = np.take(block, index, axis=layout.axis)          # the two remaining axes, in zyx order
    remaining = [a for a in (0, 1, 2) if a != layout.axis]
    # taken's axes are (remaining[0], remaining[1]); rows must be v_axis, columns u_axis
    return taken if (remaining[0], remaining[1]) == (layout.v_axis, layout.u_axis) else taken.T


def atlas_pixels(block: np.ndarray, layout: StackLayout, page: AtlasPage) -> np.ndarray:
    """The page's pixels, ``(height, width, 4)`` float32 rows bottom-up: each slice's
    values (unchanged, float32) in R, G and B, alpha 1, tiles padded by their edges."""
    data = np.asarray(block)
    out = np.zeros((page.height, page.width, 4), np.float32)
    out[..., 3] = 1.0
    for slot, plane in enumerate(page.tiles):
        image = slice_image(data, layout, plane).astype(np.float32)
        if image.shape != (page.tile_h, page.tile_w):
            raise InvalidInputError(f"slice {plane} is {image.shape}, the page expects {(page.tile_h, page.tile_w)}")
        padded = np.pad(image, 1, mode="edge")
        col, row = slot % page.cols, slot // page.cols
        y0, x0 = row * (page.tile_h + 2), col * (page.tile_w + 2)
        out[y0:y0 + page.tile_h + 2, x0:x0 + page.tile_w + 2, :3] = padded[..., None]
    return out


# --- transfer functions in a shader ----------------------------------------------------


def ramp_points(table: np.ndarray, max_points: int = 32, tolerance: float = 1e-4) -> list[tuple[float, ...]]:
    """Control points ``(t, r, g, b, a)`` of a piecewise-linear colour ramp (Blender's holds
    at most 32) that reproduces the transfer ``table`` (n x 4, evenly spaced over ``t``
    in ``[0, 1]``) within ``tolerance`` where it can: the table's corners, then the
    points that most reduce the error until ``max_points``."""
    table = np.asarray(table, np.float64)
    if table.ndim != 2 or table.shape[1] != 4 or len(table) < 2:
        raise InvalidInputError(f"a transfer table must be (n >= 2, 4), got {table.shape}")
    if max_points < 2:
        raise InvalidInputError(f"a ramp needs at least 2 points, got {max_points}")
    n = len(table)
    t = np.linspace(0.0, 1.0, n)
    keep = {0, n - 1}
    while len(keep) < max_points:
        idx = sorted(keep)
        approx = np.stack([np.interp(t, t[idx], table[idx, c]) for c in range(4)], axis=1)
        error = np.abs(approx - table).max(axis=1)
        worst = int(np.argmax(error))
        if error[worst] <= tolerance:
            break
        keep.add(worst)
    return [(float(t[i]), *(float(v) for v in table[i])) for i in sorted(keep)]


def extinction_scale(alpha: np.ndarray | float, unit: float) -> np.ndarray:
    """Extinction (per frame unit) of a medium whose slab ``unit`` thick has opacity
    ``alpha``: ``-ln(1 - alpha) / unit`` (alpha kept below 1)."""
    if not unit > 0:
        raise InvalidInputError(f"the opacity unit must be positive, got {unit}")
    a = np.clip(np.asarray(alpha, np.float64), 0.0, 0.9999)
    return -np.log1p(-a) / unit


def plane_opacity_exponent(step: float, unit: float) -> float:
    """``step / unit``: a plane standing for a slab ``step`` thick has opacity
    ``1 - (1 - alpha) ** (step / unit)`` (:func:`haarvol.render.transfer.correct_opacity`)."""
    if not (step > 0 and unit > 0):
        raise InvalidInputError(f"plane step and opacity unit must be positive, got {step}, {unit}")
    return float(step / unit)


# --- sources ---------------------------------------------------------------------------


def is_store(source: str) -> bool:
    """A URL (``http(s)://``, ``s3://``...) or a folder with a ``zarr.json``: a store;
    anything else is a volume file to encode first."""
    text = str(source)
    if "://" in text and not text.startswith("file://"):
        return True
    return (Path(text.removeprefix("file://")) / "zarr.json").is_file()


@dataclass(frozen=True)
class LevelSummary:
    level: int
    shape: tuple[int, ...]
    stored_bytes: int | None
    psnr: float | None
    rmse: float | None


@dataclass(frozen=True)
class SourceInfo:
    """What a source is, for a panel: shape ``(z, y, x)``, spacing, dtype, levels, and for a
    store each level's stored bytes and error against full resolution."""

    source: str
    kind: str                   # "store" or the file format
    shape: tuple[int, ...]
    spacing: tuple[float, float, float]
    dtype: str
    levels: int
    per_level: tuple[LevelSummary, ...]   # coarsest first; bytes and error only for a store

    def lines(self) -> list[str]:
        z, y, x = self.shape[:3]
        dz, dy, dx = self.spacing
        out = [f"{self.kind}: {x} x {y} x {z} voxels (x, y, z), {self.dtype}",
               f"spacing {dx:g} x {dy:g} x {dz:g}, {self.levels} levels"]
        for item in self.per_level:
            text = f"L{item.level}: {item.shape[2]}x{item.shape[1]}x{item.shape[0]}"
            if item.stored_bytes is not None:
                psnr = "exact" if item.psnr is not None and math.isinf(item.psnr) else f"{item.psnr:.1f} dB"
                text += f", {_human(item.stored_bytes)}, PSNR {psnr}"
            out.append(text)
        return out


def _human(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} GB"


def inspect_source(source: str) -> SourceInfo:
    """Read a store's metadata or a volume file's header (no voxels)."""
    from .plan import plan

    text = str(source)
    if is_store(text):
        from .stream import open_store

        store = open_store(text)
        per_level = tuple(LevelSummary(i.level, tuple(i.shape), i.stored_bytes, i.psnr, i.rmse)
                          for i in store.meta.level_info)
        return SourceInfo(text, "store", tuple(store.shape), tuple(store.spacing), str(store.meta.dtype),
                          store.levels, per_level)
    from .encoder import default_levels
    from .io.registry import open_source

    src = open_source(text)
    try:
        shape, spacing, dtype = tuple(src.shape), tuple(float(s) for s in src.spacing), str(src.dtype)
        kind = str(getattr(src, "format", "") or Path(text).suffix.lstrip(".") or "volume")
    finally:
        src.close()
    levels = default_levels(shape[:3])
    p = plan(shape, levels, dtype, channel_axis=-1 if len(shape) == 4 else None)
    per_level = tuple(LevelSummary(k, tuple(p.approx_shape(k)), None, None, None) for k in range(levels, -1, -1))
    return SourceInfo(text, kind, shape, spacing, dtype, levels, per_level)  # type: ignore[arg-type]


def cached_store_path(source: str, cache_dir: str | Path) -> Path:
    """Where the store encoded from a volume file goes in a cache folder: the file's
    name and a hash of its absolute path, size and modification time, so an edited
    file is encoded again."""
    text = str(source)
    path = Path(text)
    if path.exists():
        st = path.stat()
        ident = f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}"
        stem = path.name.split(".")[0] or "volume"
    else:
        ident, stem = text, "".join(c if c.isalnum() else "_" for c in text)
    key = hashlib.sha1(ident.encode()).hexdigest()[:10]
    return Path(cache_dir) / "stores" / f"{stem}_{key}.zarr"


def ensure_store(source: str, cache_dir: str | Path, *, levels: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> str:
    """The store to read ``source`` from: itself if it is one, else a store encoded once
    into the cache folder (reused while the file is unchanged)."""
    if is_store(str(source)):
        return str(source)
    from .encoder import encode
    from .errors import FormatError, HaarvolError
    from .stream import open_store

    target = cached_store_path(source, cache_dir)
    options = {} if levels is None else {"levels": levels}
    if (target / "zarr.json").is_file():
        try:
            open_store(str(target))
            return str(target)
        except FormatError:
            pass
        try:  # an interrupted encode (Blender closed, a crash): finish what it wrote
            encode(source, target, resume=True, progress=progress, **options)
            return str(target)
        except HaarvolError:
            pass  # damaged, or other options: encode again
    target.parent.mkdir(parents=True, exist_ok=True)
    encode(source, target, overwrite=True, progress=progress, **options)
    return str(target)


# --- cameras for headless renders -------------------------------------------------------


def orbit_camera(box_min: Sequence[float], box_max: Sequence[float], *, azimuth: float = 60.0,
                 elevation: float = 15.0, fov: float = math.radians(40.0), margin: float = 1.05) -> np.ndarray:
    """A camera-to-world matrix (Blender's: the camera looks down its -z, +y up) that
    frames the world box ``[min, max]`` (xyz) from ``azimuth`` (degrees, in the x-y plane
    from +x towards +y) and ``elevation`` (degrees towards +z), as haarvol's renderer
    orbits; the box's bounding sphere fits the field of view ``fov`` (radians)."""
    low, high = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    target = (low + high) / 2.0
    radius = float(np.linalg.norm(high - low)) / 2.0 or 1.0
    az, el = math.radians(azimuth), math.radians(elevation)
    toward_eye = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    eye = target + margin * radius / math.sin(fov / 2.0) * toward_eye
    back = toward_eye                       # the camera's +z points away from what it sees
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    if np.linalg.norm(right) < 1e-9:        # straight above or below
        right = np.array([-math.sin(az), math.cos(az), 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, back, eye
    return m

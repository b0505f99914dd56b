"""The add-on's decisions, without Blender (haarvol.scene)."""

from __future__ import annotations

import math
import mmap
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.exports.openvdb import level_file_name, sequence_number
from haarvol.render.transfer import correct_opacity, preset
from haarvol.scene.cameras import orbit_camera
from haarvol.scene.frames import fit_scale, level_box_xyz, volume_box_xyz, xyz_to_zyx, zyx_to_xyz
from haarvol.scene.limits import (
    BLENDER_MEMORY_LIMIT,
    MAX_PLANES,
    MAX_TEXTURE_SIDE,
    MIN_PLANES,
    default_memory_budget,
    default_planes,
    planes_bytes,
    split_bricks,
    transparent_bounces,
    volume_bytes,
)
from haarvol.scene.names import level_file_stem, region_key
from haarvol.scene.shading import extinction_scale, plane_opacity_exponent, ramp_points
from haarvol.scene.sources import cached_store_path, ensure_store, inspect_source, is_store
from haarvol.scene.stacks import atlas_pages, atlas_pixels, facing_axis, slice_image, stack_layout
from haarvol.scene.views import (
    ViewParams,
    automatic_level,
    level_for_memory,
    level_for_view,
    pixel_size_at,
    roi_from_points_xyz,
    view_from_camera,
    view_from_viewport,
)

SHAPE = (20, 28, 36)
SPACING = (2.0, 1.5, 1.0)


def test_importing_haarvol_and_its_scene_logic_does_not_load_bpy() -> None:
    code = ("import sys, haarvol, haarvol.io, haarvol.scene.limits, haarvol.scene.levels, haarvol.scene.cache, "
            "haarvol.render.transfer, haarvol.io.exports.openvdb\n"
            "haarvol.scene.limits.split_bricks((0, 0, 0), (4, 4, 4))\n"
            "bad = [m for m in ('bpy', 'mathutils', 'openvdb', 'zarr') if m in sys.modules]\n"
            "assert not bad, bad\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_the_axis_swap_happens_once_and_both_ways() -> None:
    assert zyx_to_xyz((20, 28, 36)) == (36, 28, 20)
    assert xyz_to_zyx(zyx_to_xyz(SPACING)) == SPACING
    low, high = volume_box_xyz(SHAPE, SPACING)
    # x spans 36 voxels of 1, y 28 of 1.5, z 20 of 2: three different lengths
    assert list(high - low) == pytest.approx([36.0, 42.0, 40.0])
    assert list(low) == pytest.approx([-0.5, -0.75, -1.0])
    with pytest.raises(InvalidInputError):
        zyx_to_xyz((1, 2))


def test_fit_scale_makes_the_longest_side_the_size() -> None:
    s = fit_scale(SHAPE, SPACING, 2.0)
    assert s * 42.0 == pytest.approx(2.0)
    assert fit_scale(SHAPE, SPACING, 0.0) == 1.0


def test_bricks_tile_the_block_and_respect_the_limit() -> None:
    lo, hi = (3, 0, 10), (4100, 50, 2100)
    bricks = split_bricks(lo, hi, 2048)
    assert len(bricks) == 3 * 1 * 2
    for blo, bhi in bricks:
        assert all(b - a <= 2048 for a, b in zip(blo, bhi))
        assert all(l_ <= a < b <= h for a, b, l_, h in zip(blo, bhi, lo, hi))
    # exact tiling: per axis, the cuts chain from lo to hi
    for axis in range(3):
        edges = sorted({(b[0][axis], b[1][axis]) for b in bricks})
        assert edges[0][0] == lo[axis] and edges[-1][1] == hi[axis]
        assert all(a[1] == b[0] for a, b in zip(edges, edges[1:]))
    volume = sum(math.prod(b - a for a, b in zip(blo, bhi)) for blo, bhi in bricks)
    assert volume == math.prod(b - a for a, b in zip(lo, hi))
    assert split_bricks((0, 0, 0), (5, 6, 7)) == [((0, 0, 0), (5, 6, 7))]
    with pytest.raises(InvalidInputError):
        split_bricks((0, 0, 0), (0, 1, 1))


def test_the_default_budget_stays_inside_blenders_limit() -> None:
    assert default_memory_budget(8 << 30) == 1 << 30
    assert default_memory_budget(1 << 40) == BLENDER_MEMORY_LIMIT
    assert default_memory_budget(1 << 20) == 64 << 20
    assert 64 << 20 <= default_memory_budget() <= BLENDER_MEMORY_LIMIT


def test_memory_picks_the_finest_level_that_fits() -> None:
    shapes = [tuple(-(-n // 2 ** k) for n in SHAPE) for k in range(3)]
    lo, hi = (0, 0, 0), SHAPE
    full = volume_bytes(lo, hi, 0, shapes[0])
    assert full == 4 * math.prod(SHAPE)
    assert level_for_memory(lo, hi, 2, shapes, full) == 0
    assert level_for_memory(lo, hi, 2, shapes, full - 1) == 1
    assert level_for_memory(lo, hi, 2, shapes, 1) == 2
    # every axis of SHAPE is below MIN_PLANES: that many planes per stack
    assert planes_bytes(SHAPE) == 16 * MIN_PLANES * (30 * 38 + 22 * 38 + 22 * 30)
    assert planes_bytes(SHAPE, axes=(0,)) == 16 * MIN_PLANES * 30 * 38
    assert planes_bytes((600, 200, 300), axes=(0, 1)) == 16 * (MAX_PLANES * 202 * 302 + 200 * 602 * 302)


def test_viewport_and_camera_views() -> None:
    # a viewport looking down -z from z = 100 (the view matrix is world -> view)
    view_matrix = np.eye(4)
    view_matrix[2, 3] = -100.0
    view = view_from_viewport(view_matrix, perspective=True, lens_mm=50.0, view_distance=100.0, width=1000,
                              height=600)
    assert list(view.eye) == pytest.approx([0, 0, 100]) and list(view.forward) == pytest.approx([0, 0, -1])
    assert view.pixels == 1000
    assert view.fov == pytest.approx(2 * math.atan(36.0 / 50.0))   # Blender's 72 mm viewport sensor
    camera = np.eye(4)
    camera[:3, 3] = (0, -50, 0)
    camera[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]    # rotated 90 degrees about x: looks along +y
    cam = view_from_camera(camera, orthographic=False, angle=math.radians(40), ortho_scale=7.0,
                           resolution_x=1920, resolution_y=1080, percentage=50)
    assert list(cam.forward) == pytest.approx([0, 1, 0]) and cam.pixels == 960


def test_the_level_follows_the_distance_and_the_frame_scale() -> None:
    low, high = volume_box_xyz(SHAPE, SPACING)
    frame = np.eye(4)

    def at(distance, pixels=512, scale=1.0):
        m = np.diag([scale, scale, scale, 1.0])
        eye = np.array([0.0, 0.0, high[2] + distance]) * scale
        v = ViewParams(eye, np.array([0.0, 0.0, -1.0]), math.radians(40.0), pixels)
        return pixel_size_at(v, m, low, high), level_for_view(v, m, SPACING, 2, low, high)

    pixel, level = at(100.0)
    assert pixel == pytest.approx(2 * 100.0 * math.tan(math.radians(20.0)) / 512)
    assert level == 0                                  # 0.28 per pixel: finer than any voxel
    # the largest voxel (dz = 2) sets the level: 2 ** k * 2 <= pixel
    assert at(2500.0)[1] == 0 and at(3000.0)[1] == 1 and at(6000.0)[1] == 2 and at(10 ** 6)[1] == 2
    assert at(3000.0, pixels=4096)[1] == 0
    # the same view of a volume scaled down 100 times into the scene: the same level
    assert at(3000.0, scale=0.01)[0] == pytest.approx(at(3000.0)[0])
    # an eye inside the box needs full resolution
    inside = ViewParams(np.zeros(3), np.array([1.0, 0, 0]), math.radians(40.0), 64)
    assert level_for_view(inside, frame, SPACING, 2, low, high) == 0
    ortho = ViewParams(np.zeros(3), np.array([0, 0, -1.0]), 0.0, 100, True, 800.0)
    assert pixel_size_at(ortho, frame, low, high) == pytest.approx(8.0)


def test_automatic_level_combines_view_and_budget_and_never_coarsens() -> None:
    assert automatic_level(0, 2) == 2
    assert automatic_level(3, 1) == 3
    assert automatic_level(3, 1, current=2) == 2


def test_the_region_comes_from_corners_in_the_frame() -> None:
    # the cells of x voxels 3..5, y voxels 2..4, z voxels 1..2, as an object's corners would give
    corners = [(x, y, z) for x in (2.6, 5.4) for y in (1.6 * 1.5, 4.4 * 1.5) for z in (0.6 * 2, 2.4 * 2)]
    roi = roi_from_points_xyz(corners, SHAPE, SPACING)
    assert roi == ((1, 3), (2, 5), (3, 6))
    assert roi_from_points_xyz([(-100, -100, -100), (1000, 1000, 1000)], SHAPE, SPACING) == \
        ((0, 20), (0, 28), (0, 36))
    with pytest.raises(InvalidInputError):
        roi_from_points_xyz([(100, 100, 100), (200, 200, 200)], SHAPE, SPACING)


def test_level_files_never_share_a_name() -> None:
    key = region_key("/data/a.zarr", (0, 0, 0), SHAPE)
    assert key != region_key("/data/a.zarr", (0, 0, 1), SHAPE)
    assert key != region_key("/data/b.zarr", (0, 0, 0), SHAPE)
    assert key != region_key("/data/a.zarr", (0, 0, 0), SHAPE, 16)
    names = {level_file_name(level_file_stem("head.001", key, b, 4), sequence_number(3, k))
             for k in range(4) for b in range(4)}
    assert len(names) == 16
    assert level_file_name(level_file_stem("head", key), sequence_number(3, 3)) == f"head_{key}_0001.vdb"
    assert "/" not in level_file_stem("a/b c", key)


def test_the_facing_stack_is_the_largest_view_component() -> None:
    assert facing_axis((1.0, 0.2, -0.3)) == 2          # looking along x: the x stack (haarvol axis 2)
    assert facing_axis((0.1, -0.9, 0.3)) == 1
    assert facing_axis((0.0, 0.0, -1.0)) == 0
    with pytest.raises(InvalidInputError):
        facing_axis((0.0, 0.0, 0.0))


def test_stack_planes_sit_on_voxel_centres_of_the_level() -> None:
    level, lo = 1, (2, 3, 4)
    block = (10, 14, 18)
    layout = stack_layout(0, block, SPACING, level, lo)
    # level-1 voxel j of z has its centre at (0.5 + j * 2) * dz
    assert list(layout.positions) == pytest.approx([(0.5 + (2 + j) * 2) * 2.0 for j in range(10)])
    assert layout.step == pytest.approx(4.0)
    assert (layout.u_axis, layout.v_axis) == (2, 1)
    low, high = level_box_xyz(block, SPACING, level, lo)
    assert layout.u_range == pytest.approx((low[0], high[0]))     # x
    assert layout.v_range == pytest.approx((low[1], high[1]))     # y
    fewer = stack_layout(2, block, SPACING, 0, planes=6)
    assert list(fewer.indices) == [1, 4, 7, 10, 13, 16] and fewer.step == pytest.approx(3.0)
    assert (fewer.u_axis, fewer.v_axis) == (1, 0)


def test_more_planes_than_slices_fill_the_depth_and_interpolate_between_slices() -> None:
    """Depth supersampling: planes evenly through the block's cells, opacity step the
    finer spacing, each image the slices linearly interpolated at its depth."""
    data = np.arange(4 * 3 * 5, dtype=np.int16).reshape(4, 3, 5) * 7
    layout = stack_layout(0, data.shape, SPACING, 0, planes=16)
    assert len(layout.indices) == 16 and layout.step == pytest.approx(SPACING[0] * 4 / 16)
    low, high = -0.5 * SPACING[0], 3.5 * SPACING[0]   # the cells of the 4 slices, in frame units
    assert layout.positions == pytest.approx(low + (np.arange(16) + 0.5) * (high - low) / 16)
    depths = (np.arange(16) + 0.5) / 4 - 0.5
    assert list(layout.indices) == pytest.approx(list(np.clip(depths, 0, 3)))
    for plane, depth in enumerate(np.clip(depths, 0, 3)):
        i = min(int(depth), 2)
        w = depth - i
        expected = (1 - w) * data[i].astype(np.float64) + w * data[i + 1]
        assert slice_image(data, layout, plane) == pytest.approx(expected, abs=1e-4), plane
    assert default_planes(10) == MIN_PLANES and default_planes(300) is None and default_planes(900) == MAX_PLANES


def test_atlas_pages_fit_and_pixels_keep_orientation() -> None:
    z, y, x = np.mgrid[0:5, 0:6, 0:7]
    data = (100 * z + 10 * y + x).astype(np.int16)
    for axis in (0, 1, 2):
        layout = stack_layout(axis, data.shape, (1, 1, 1), 0)
        (page,) = atlas_pages(len(layout.indices), data.shape[layout.u_axis], data.shape[layout.v_axis])
        pixels = atlas_pixels(data, layout, page)
        assert pixels.shape == (page.height, page.width, 4) and np.all(pixels[..., 3] == 1)
        for slot, plane in enumerate(page.tiles):
            u0, v0, u1, v1 = page.uv(slot)
            col0, row0 = round(u0 * page.width), round(v0 * page.height)
            tile = pixels[row0:row0 + page.tile_h, col0:col0 + page.tile_w, 0]
            expected = slice_image(data, layout, plane)
            assert np.array_equal(tile, expected)
            # rows run up the v axis, columns along the u axis, through slice `plane` of `axis`
            index = [0, 0, 0]
            index[axis], index[layout.v_axis], index[layout.u_axis] = plane, 1, 2
            assert tile[1, 2] == data[tuple(index)]
            # the padding repeats the edge
            assert np.array_equal(pixels[row0 - 1, col0:col0 + page.tile_w, 0], expected[0])
    pages = atlas_pages(2000, 500, 400, max_side=MAX_TEXTURE_SIDE)   # 32 x 40 tiles fit one page
    assert sum(len(p.tiles) for p in pages) == 2000 and len(pages) == 2
    assert [len(p.tiles) for p in pages] == [1280, 720]
    assert all(p.width <= MAX_TEXTURE_SIDE and p.height <= MAX_TEXTURE_SIDE for p in pages)
    with pytest.raises(InvalidInputError):
        atlas_pages(1, 20000, 10)


def test_atlas_pixels_hold_each_planes_neighbours_for_the_jitter() -> None:
    """G holds the next plane and B the one before (the stack's ends stand in for missing
    neighbours), across page boundaries, interpolated planes included."""
    z, y, x = np.mgrid[0:6, 0:5, 0:4]
    data = (100 * z + 10 * y + x).astype(np.int16)
    for planes in (None, 16):
        layout = stack_layout(0, data.shape, (1, 1, 1), 0, planes=planes)
        n = len(layout.indices)
        pages = atlas_pages(n, data.shape[2], data.shape[1], max_side=2 * (data.shape[2] + 2))   # two tiles a page
        assert len(pages) > 1
        for page in pages:
            pixels = atlas_pixels(data, layout, page)
            for slot, plane in enumerate(page.tiles):
                u0, v0, _, _ = page.uv(slot)
                col0, row0 = round(u0 * page.width) - 1, round(v0 * page.height) - 1   # with the padding
                tile = pixels[row0:row0 + page.tile_h + 2, col0:col0 + page.tile_w + 2]
                for channel, neighbour in ((0, plane), (1, min(plane + 1, n - 1)), (2, max(plane - 1, 0))):
                    expected = np.pad(slice_image(data, layout, neighbour).astype(np.float32), 1, mode="edge")
                    assert np.array_equal(tile[..., channel], expected), (planes, plane, channel)


def test_atlas_pages_are_zeros_in_memory_maps_of_their_own() -> None:
    """Each page's pixels own an anonymous map (freeing one on Blender's main thread unmaps
    only it, never a heap's top), are zero where no tile lies and writable."""
    pixels = atlas_pixels(np.ones((3, 5, 4), np.int16), stack_layout(0, (3, 5, 4), (1, 1, 1), 0),
                          atlas_pages(3, 4, 5, max_side=20)[0])
    base = pixels
    while isinstance(base, np.ndarray) and base.base is not None:
        base = base.base
    owner = base.obj if isinstance(base, memoryview) else base
    assert isinstance(owner, mmap.mmap) and len(owner) == pixels.nbytes
    assert pixels.flags.writeable and pixels.flags.c_contiguous
    covered = pixels[..., 0] == 1.0
    assert 0 < covered.sum() < covered.size                        # padding and tiles, the rest empty
    assert np.all(pixels[~covered][:, :3] == 0.0) and np.all(pixels[..., 3] == 1.0)


@pytest.mark.parametrize("name", ["ct", "mri"])
def test_ramp_points_reproduce_the_presets_in_32_points(name) -> None:
    table = preset(name).table
    points = ramp_points(table)
    assert 2 <= len(points) <= 32 and points[0][0] == 0.0 and points[-1][0] == 1.0
    t = np.linspace(0, 1, len(table))
    pts = np.array(points)
    approx = np.stack([np.interp(t, pts[:, 0], pts[:, 1 + c]) for c in range(4)], axis=1)
    assert np.abs(approx - table).max() <= 1e-4


def test_volume_and_planes_mean_the_same_opacity() -> None:
    alpha = np.array([0.0, 0.01, 0.1, 0.5, 0.9])
    unit, step = 1.5, 3.0
    sigma = extinction_scale(alpha, unit)
    assert np.allclose(1 - np.exp(-sigma * step), correct_opacity(alpha, plane_opacity_exponent(step, unit)))
    assert transparent_bounces(181) == 189 and transparent_bounces(10, 64) == 64


def test_orbit_camera_looks_at_the_box(tmp_path: Path) -> None:
    low, high = np.array([-1.0, -2.0, -0.5]), np.array([1.0, 2.0, 0.5])
    m = orbit_camera(low, high, azimuth=60, elevation=15, fov=math.radians(40))
    forward = -m[:3, 2]
    to_centre = (low + high) / 2 - m[:3, 3]
    assert np.allclose(forward, to_centre / np.linalg.norm(to_centre))
    assert m[2, 1] > 0                                   # the image's up points up
    assert np.allclose(m[:3, :3].T @ m[:3, :3], np.eye(3))
    # the bounding sphere fits the field of view
    radius = np.linalg.norm(high - low) / 2
    assert np.linalg.norm(to_centre) * math.sin(math.radians(20)) >= radius


def test_sources_are_inspected_and_encoded_once(tmp_path: Path) -> None:
    data = (np.arange(8 * 9 * 10) % 251).astype(np.uint8).reshape(8, 9, 10)
    path = tmp_path / "cube.npy"
    np.save(path, data)
    assert not is_store(str(path)) and is_store("http://example.org/x.zarr")
    info = inspect_source(str(path))
    assert info.kind and info.shape == (8, 9, 10) and info.per_level[-1].shape == (8, 9, 10)
    assert info.per_level[0].stored_bytes is None
    cache = tmp_path / "cache"
    url = ensure_store(str(path), cache, levels=1)
    assert Path(url) == cached_store_path(str(path), cache) and is_store(url)
    stamp = (Path(url) / "zarr.json").stat().st_mtime_ns
    assert ensure_store(str(path), cache) == url
    assert (Path(url) / "zarr.json").stat().st_mtime_ns == stamp      # reused, not encoded again
    stored = inspect_source(url)
    assert stored.kind == "store" and stored.levels == 1 and stored.per_level[0].stored_bytes > 0
    assert any("PSNR exact" in line for line in stored.lines())
    assert np.array_equal(haarvol.open(url).read(0), data)
    time.sleep(0.01)
    np.save(path, data[::-1].copy())                     # the file changed: another cache entry
    os.utime(path, None)
    assert ensure_store(str(path), cache, levels=1) != url
    with pytest.raises(FormatError, match="missing.nii: no such file"):
        inspect_source(str(tmp_path / "missing.nii"))


def test_an_interrupted_cache_encode_is_resumed_not_redone(tmp_path: Path) -> None:
    """Blender closed (here: SIGKILL) while it encoded a source into its cache: the next
    ensure_store finishes that store in place (the same folder) instead of starting over."""
    import signal

    from haarvol.encoder.journal import JOURNAL

    rng = np.random.default_rng(4)
    shape = (48, 48, 2560)  # ten bricks of 256 along x, whatever the machine's memory budget
    z, y, x = np.ogrid[: shape[0], : shape[1], : shape[2]]
    data = ((x // 7 + y + z) % 200 + rng.integers(0, 4, shape)).astype(np.uint8)
    path = tmp_path / "volume.npy"
    np.save(path, data)
    cache = tmp_path / "cache"
    target = cached_store_path(str(path), cache)
    journal = target / JOURNAL / "bricks"
    child = subprocess.Popen([sys.executable, "-c", "import sys, haarvol.scene.sources as s; "
                              "s.ensure_store(sys.argv[1], sys.argv[2], levels=2)", str(path), str(cache)],
                             stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while child.poll() is None and time.monotonic() < deadline:
        if journal.is_dir() and len(list(journal.glob("*.npz"))) >= 2:
            break
        time.sleep(0.001)
    assert child.poll() is None, f"the encode ended before it could be killed: {child.stderr.read().decode()}"
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=60)
    child.stderr.close()
    assert haarvol.verify(str(target)).status == "incomplete"
    folder = target.stat().st_ino
    assert ensure_store(str(path), cache, levels=2) == str(target)
    assert target.stat().st_ino == folder          # finished in place: resumed, not encoded again
    assert haarvol.verify(str(target)).status == "ok"
    assert np.array_equal(haarvol.open(str(target)).read(0), data)

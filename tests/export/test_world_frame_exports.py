"""Exports in the store's world frame (issue 15): the same head stored neurologically (x
towards the patient's right) and radiologically (the array flipped along x, the affine's x
column negated) must land in the same world place in every export, and render the same
from an anatomical view; an oblique affine keeps its full matrix; a store with the unknown
frame writes exactly the files it wrote before world frames (``golden/unknown_frame``).

The head is the Colin27 template of Debian's mricron-data, cropped to 32x40x24 (NIfTI
i, j, k) and dimmed to at most 100, with a marker: a 4x4x4 block of 200 aligned with the
level-2 blocks, its voxel ``PEAK`` 255, towards the patient's right, anterior and superior
side, so the brightest voxel of every level is the marker's and no flip can hide. World
positions are checked against nibabel's affine, never against haarvol alone; they are
exact (the template's affine is integers, every level's offset a multiple of 1/2).
"""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom

import haarvol
from haarvol.cli import main
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import level_transform, read_vdb, write_vdb
from haarvol.io.exports.pyvista import to_pyvista
from haarvol.io.sources.formats import open_source
from haarvol.volume.geometry import Geometry, geometry_of

from .golden_unknown_frame import legacy_outputs, normalised_vdb, unknown_frame_nifti

CH2 = Path("/usr/share/mricron/templates/ch2.nii.gz")  # apt mricron-data (tests/run.sh installs it)
GOLDEN = Path(__file__).resolve().parent / "golden" / "unknown_frame"
CROP = (slice(58, 90), slice(80, 120), slice(60, 84))     # NIfTI (i, j, k): 32 x 40 x 24
BLOCK = (slice(20, 24), slice(28, 32), slice(16, 20))     # of the crop: right, anterior, superior
PEAK = (21, 30, 17)                                       # (i, j, k) of the crop, inside BLOCK
LEVELS = 2


def _head() -> tuple[np.ndarray, np.ndarray]:
    """The cropped, dimmed and marked template (NIfTI ``(i, j, k)`` order) and its affine."""
    image = nib.load(str(CH2))
    data = (np.asarray(image.dataobj)[CROP].astype(np.float64) * (100.0 / 255.0)).astype(np.uint8)
    data[BLOCK] = 200
    data[PEAK] = 255
    start = [s.start for s in CROP]
    affine = image.affine.copy()
    affine[:3, 3] = affine[:3] @ np.array([*start, 1.0])
    return data, affine


def _radiological(data: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same head with the array flipped along i and the affine's i column negated."""
    flipped = affine.copy()
    flipped[:3, 3] = affine[:3] @ np.array([data.shape[0] - 1, 0.0, 0.0, 1.0])
    flipped[:3, 0] = -affine[:3, 0]
    return np.ascontiguousarray(data[::-1]), flipped


def _oblique(affine: np.ndarray) -> np.ndarray:
    """``affine`` turned 25 degrees about X and 10 about Z, voxels 0.9 x 1.1 x 1.3 mm."""
    a, c = np.radians(25.0), np.radians(10.0)
    about_x = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    about_z = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    out = affine.copy()
    out[:3, :3] = about_z @ about_x @ np.diag([0.9, 1.1, 1.3])
    return out


def _store(folder: Path, name: str, data: np.ndarray, affine: np.ndarray) -> tuple[str, np.ndarray]:
    """Encode ``data`` with ``affine`` (sform and qform, code 1) through a NIfTI; the store's
    URL and the affine as the file holds it (float32 rows), which is the reference."""
    image = nib.Nifti1Image(data, affine)
    image.set_sform(affine, code=1)
    image.set_qform(affine, code=1)
    path = folder / f"{name}.nii"
    nib.save(image, str(path))
    store = folder / f"{name}.zarr"
    haarvol.encode(path, store, levels=LEVELS)
    return str(store), nib.load(str(path)).affine


@pytest.fixture(scope="module")
def heads(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[str, np.ndarray]]:
    """``{"neuro", "radio", "oblique"}`` -> (store, the NIfTI affine of its file)."""
    folder = tmp_path_factory.mktemp("heads")
    data, affine = _head()
    flipped, flipped_affine = _radiological(data, affine)
    return {"neuro": _store(folder, "neuro", data, affine),
            "radio": _store(folder, "radio", flipped, flipped_affine),
            "oblique": _store(folder, "oblique", data, _oblique(affine))}


def _peak(array: np.ndarray) -> tuple[int, int, int]:
    """The ``(z, y, x)`` index of the single brightest voxel."""
    flat = np.flatnonzero(array == array.max())
    assert len(flat) == 1, f"{len(flat)} voxels share the maximum"
    z, y, x = np.unravel_index(int(flat[0]), array.shape)
    return int(z), int(y), int(x)


def _level_centre(affine: np.ndarray, level: int, ijk) -> np.ndarray:
    """World centre (nibabel's affine) of level voxel ``ijk``: the mean of the centres of
    the ``2**level`` full-resolution voxels it averages."""
    scale = 2**level
    full = np.array([[i * scale + t for t in range(scale)] for i in ijk], np.float64).mean(axis=1)
    return (affine @ np.array([*full, 1.0]))[:3]


def test_a_store_keeps_the_frame_of_its_nifti(heads) -> None:
    for name, (url, affine) in heads.items():
        geometry = haarvol.open(url).geometry
        assert geometry.frame == "RAS", name
        assert np.array_equal(geometry.nifti_affine(), affine), name
    assert haarvol.open(heads["neuro"][0]).geometry.axis_codes() == "RAS"
    assert haarvol.open(heads["radio"][0]).geometry.axis_codes() == "LAS"
    assert haarvol.open(heads["oblique"][0]).geometry.oblique


def test_unknown_frame_writes_todays_files(tmp_path: Path) -> None:
    """The exports of a store without a frame, byte for byte the files of commit c6d7d2c."""
    source = open_source(unknown_frame_nifti(tmp_path / "check.nii"))
    assert geometry_of(source).frame == "unknown"
    legacy_outputs(tmp_path / "now")
    expected = sorted(p.relative_to(GOLDEN) for p in GOLDEN.rglob("*") if p.is_file())
    written = sorted(p.relative_to(tmp_path / "now") for p in (tmp_path / "now").rglob("*") if p.is_file())
    assert written == expected
    for relative in expected:
        old, new = GOLDEN / relative, tmp_path / "now" / relative
        if relative.suffix == ".vdb":
            assert normalised_vdb(new) == normalised_vdb(old), relative
        else:
            assert new.read_bytes() == old.read_bytes(), relative
    # the same bytes when the unknown frame is given as a geometry instead of a spacing
    spacing = (2.1, 1.3, 0.7)
    block = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    for level, lo, origin in ((0, (0, 0, 0), None), (2, (1, 2, 3), (1.5, -2.25, 3.0))):
        by_spacing = write_vdb(tmp_path / "s.vdb", block, spacing=spacing, level=level, lo=lo, origin=origin)
        by_geometry = write_vdb(tmp_path / "g.vdb", block, geometry=Geometry.from_spacing(spacing), level=level,
                                lo=lo, origin=origin)
        assert normalised_vdb(by_spacing.path) == normalised_vdb(by_geometry.path)


def test_vdb_puts_the_marker_at_one_world_point(tmp_path: Path, heads) -> None:
    seen: dict[str, dict[int, tuple[float, ...]]] = {}
    for name in ("neuro", "radio"):
        url, affine = heads[name]
        report = export(url, all_levels=True, vdb=tmp_path / name, name="head")
        seen[name] = {}
        for item in report.levels:
            grid = read_vdb(item.vdb.path)["density"]
            z, y, x = _peak(grid.data)
            index = (x + grid.lo[2], y + grid.lo[1], z + grid.lo[0])
            world = grid.index_to_world(index)
            assert np.array_equal(world, _level_centre(affine, item.level, index)), (name, item.level)
            assert json.loads(grid.metadata["haarvol_geometry"])["frame"] == "RAS"
            seen[name][item.level] = world
    assert seen["neuro"] == seen["radio"]
    expected = _level_centre(heads["neuro"][1], 0, PEAK)
    assert np.array_equal(seen["radio"][0], expected)        # the marker's own voxel, where nibabel puts it


def _usd_marker(stage_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """The marker's world position through the stage: the volume prim's local-to-world
    applied to the level-0 grid's index-to-world; the extent; the prim's customData."""
    stage = Usd.Stage.Open(str(stage_path))
    prim = stage.GetDefaultPrim()
    prim.GetVariantSets().GetVariantSet("lod").SetVariantSelection("level0")
    asset = stage.GetPrimAtPath(f"{prim.GetPath()}/density").GetAttribute("filePath").Get()
    grid = read_vdb(Path(asset.resolvedPath))["density"]
    z, y, x = _peak(grid.data)
    local = Gf.Vec3d(*grid.index_to_world((x + grid.lo[2], y + grid.lo[1], z + grid.lo[0])))
    to_world = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    extent = np.array(UsdGeom.Boundable(prim).GetExtentAttr().Get(), np.float64)
    return np.array(to_world.Transform(local)), extent[0], extent[1], dict(prim.GetCustomDataByKey("haarvol"))


def test_usd_puts_the_marker_at_one_world_point(tmp_path: Path, heads) -> None:
    found = {}
    for name in ("neuro", "radio"):
        url, affine = heads[name]
        export(url, all_levels=True, usd=tmp_path / name / "head.usda")
        found[name] = _usd_marker(tmp_path / name / "head.usda")
        marker, low, high, custom = found[name]
        peak = PEAK if name == "neuro" else (31 - PEAK[0], *PEAK[1:])      # the radiological array is flipped
        assert np.array_equal(marker, _level_centre(affine, 0, peak))
        assert np.all(low <= marker) and np.all(marker <= high)
        assert custom == {"frame": "RAS", "sourceFrame": "NIfTI sform (code 1, scanner)"}
    assert np.array_equal(found["neuro"][0], found["radio"][0])
    np.testing.assert_array_equal(found["neuro"][1], found["radio"][1])     # the same extent (float32)
    np.testing.assert_array_equal(found["neuro"][2], found["radio"][2])
    # the extent is the head's box of voxel cells: the first and the last voxel's outer corners
    affine = heads["neuro"][1]
    corners = affine @ np.array([[-0.5, -0.5, -0.5, 1.0], [31.5, 39.5, 23.5, 1.0]]).T
    np.testing.assert_allclose(found["neuro"][1], corners[:3, 0], atol=1e-4)
    np.testing.assert_allclose(found["neuro"][2], corners[:3, 1], atol=1e-4)


def test_pyvista_puts_the_marker_at_one_world_point(heads) -> None:
    points = {}
    for name in ("neuro", "radio"):
        url, affine = heads[name]
        store = haarvol.open(url)
        points[name] = {}
        for result in store.refine(store.request(0)):
            grid = to_pyvista(result, store.geometry)
            z, y, x = _peak(result.data)
            nz, ny, nx = result.data.shape
            point = np.asarray(grid.points[x + nx * (y + ny * z)], np.float64)
            index = (x + result.lo[2], y + result.lo[1], z + result.lo[0])
            assert np.array_equal(point, _level_centre(affine, result.level, index)), (name, result.level)
            points[name][result.level] = tuple(point)
        assert np.array_equal(grid.direction_matrix, np.diag([1.0 if name == "neuro" else -1.0, 1.0, 1.0]))
    assert points["neuro"] == points["radio"]


def test_an_oblique_affine_keeps_its_full_matrix(tmp_path: Path, heads) -> None:
    url, affine = heads["oblique"]
    store = haarvol.open(url)
    report = export(url, all_levels=True, usd=tmp_path / "oblique.usda")
    for item in report.levels:
        grid = read_vdb(item.vdb.path)["density"]
        scale = 2**item.level
        level_affine = affine @ np.array([[scale, 0, 0, (scale - 1) / 2], [0, scale, 0, (scale - 1) / 2],
                                          [0, 0, scale, (scale - 1) / 2], [0, 0, 0, 1]])
        for index in [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (3, 5, 2)]:
            expected = level_affine @ np.array([*index, 1.0])
            np.testing.assert_allclose(grid.index_to_world(index), expected[:3], rtol=0, atol=1e-9)
        assert np.array_equal(level_transform(store.geometry, item.level), level_affine.T)
        assert Geometry.from_dict(json.loads(grid.metadata["haarvol_geometry"])) == store.geometry
    # pyvista: the direction matrix is the affine's, column by column, and the points follow it
    result = next(iter(store.refine(store.request(0))))
    mesh = to_pyvista(result, store.geometry)
    zooms = np.linalg.norm(affine[:3, :3], axis=0)
    np.testing.assert_allclose(mesh.direction_matrix, affine[:3, :3] / zooms, rtol=0, atol=1e-12)
    nz, ny, nx = result.data.shape
    scale = 2**result.level
    for z, y, x in [(0, 0, 0), (nz - 1, 1, 2), (1, ny - 1, nx - 1)]:
        expected = _level_centre(affine, result.level, (x, y, z))
        np.testing.assert_allclose(mesh.points[x + nx * (y + ny * z)], expected, rtol=0, atol=1e-9 * scale)
    # USD: the extent is the turned box's axis-aligned bounds, not the grid's unturned box
    _, low, high, _ = _usd_marker(tmp_path / "oblique.usda")
    cells = np.array([[i, j, k, 1.0] for i in (-0.5, 31.5) for j in (-0.5, 39.5) for k in (-0.5, 23.5)]) @ affine.T
    np.testing.assert_allclose(low, cells[:, :3].min(axis=0), atol=1e-4)
    np.testing.assert_allclose(high, cells[:, :3].max(axis=0), atol=1e-4)


def _png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


@pytest.mark.gpu
def test_the_left_view_renders_the_same_image(tmp_path: Path, heads, capsys) -> None:
    """``haarvol render --view left`` of both stores: the same PNG, bit for bit, and the
    float images of the renderer too; the marker is where each view must show it; the
    unknown frame is refused."""
    from haarvol.render.gl import NoGLContextError, Renderer
    from haarvol.render.sheet import render_levels

    try:
        renderer = Renderer((64, 48))
    except NoGLContextError as exc:
        pytest.skip(f"no OpenGL context: {exc}")
    images = {}
    with renderer:
        for name in ("neuro", "radio"):
            out = tmp_path / f"{name}.png"
            assert main(["render", heads[name][0], "--view", "left", "--size", "64x48", "--preset", "mri",
                         "-o", str(out)]) == 0
            images[name] = _png(out)
            (floats,) = render_levels(heads[name][0], renderer, transfer="mri", every=False, view="left")
            images[f"{name} float"] = floats.image
        # a window that hides the head (at most 100) and shows the marker (200, 255) alone
        marker = {view: render_levels(heads["neuro"][0], renderer, transfer="mri", every=False, view=view,
                                      window=(60.0, 180.0))[0].image for view in ("left", "right", "superior")}
    assert np.array_equal(images["neuro"], images["radio"])
    assert np.array_equal(images["neuro float"], images["radio float"])
    assert not np.array_equal(images["neuro float"], marker["left"])

    def centre(image: np.ndarray) -> tuple[float, float]:
        """(row, column) of the drawn marker's centroid, as fractions of the image's height and width."""
        rows, columns = np.nonzero(image[..., 3] > 0.05)
        assert len(rows), "the marker is not drawn"
        return rows.mean() / image.shape[0], columns.mean() / image.shape[1]

    # the marker lies anterior, superior and to the right: from the patient's left, anterior is
    # on the image's left and superior up; from the right, anterior is on the image's right;
    # from above (anterior up), the patient's right is on the image's right
    row, column = centre(marker["left"])
    assert row < 0.45 and column < 0.45, (row, column)
    row, column = centre(marker["right"])
    assert row < 0.45 and column > 0.55, (row, column)
    row, column = centre(marker["superior"])
    assert row < 0.45 and column > 0.55, (row, column)
    unknown = tmp_path / "unknown.zarr"
    haarvol.encode(unknown_frame_nifti(tmp_path / "unknown.nii"), unknown, levels=1)
    capsys.readouterr()
    assert main(["render", str(unknown), "--view", "left", "-o", str(tmp_path / "no.png")]) == 2
    error = capsys.readouterr().err
    assert "--view left: " in error and "has no anatomical orientation (its world frame is unknown" in error, error
    assert not (tmp_path / "no.png").exists()


def test_any_stored_orientation_turns_to_the_same_canonical_array() -> None:
    """Axes transposed and flipped in storage (a sagittal or LPS acquisition) come back to
    RAS+ order, bit for bit, every voxel where it was in the world and the axes along the
    world's: what the views render."""
    from haarvol.scene.frames import canonical_geometry, index_directions, to_canonical

    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)            # (z, y, x), RAS+
    ras = Geometry(((0.0, 0.0, 0.5, 10.0), (0.0, 2.0, 0.0, -3.0), (1.5, 0.0, 0.0, 7.0), (0.0, 0.0, 0.0, 1.0)),
                   "RAS", "test")
    for order in [(0, 1, 2), (2, 0, 1), (1, 2, 0), (2, 1, 0)]:
        for flips in [(False, False, False), (True, False, True), (False, True, False)]:
            stored = data.transpose(order)[tuple(slice(None, None, -1) if f else slice(None) for f in flips)]
            # stored index e -> data index d: d[order[q]] = e[q], or its mirror where flipped
            to_data = np.zeros((4, 4))
            to_data[3, 3] = 1.0
            for q, axis in enumerate(order):
                n = data.shape[axis]
                to_data[axis, q] = -1.0 if flips[q] else 1.0
                to_data[axis, 3] = n - 1.0 if flips[q] else 0.0
            geometry = Geometry(tuple(map(tuple, ras.matrix @ to_data)), "RAS", "test")
            assert np.array_equal(to_canonical(stored, geometry), data), (order, flips)
            turned = canonical_geometry(geometry, stored.shape)
            assert turned.affine == ras.affine, (order, flips)
            assert np.array_equal(index_directions(turned), np.eye(3))


def test_the_root_places_the_frame_in_world_millimetres(heads) -> None:
    """The Blender root's matrix (bpy-free): the frame point of every voxel centre lands at
    the affine's world position (scene units of metres: 1 mm = 0.001), the same for both
    storages; fit to a size keeps the unknown frame as it was (a plain scale)."""
    from haarvol.scene.frames import fit_scale, root_matrix, volume_box_xyz

    for name in ("neuro", "radio"):
        url, affine = heads[name]
        store = haarvol.open(url)
        low, high = volume_box_xyz(store.shape, store.spacing)
        to_world = root_matrix(store.geometry, store.shape, 0.0) @ np.block(
            [[np.eye(3), -((low + high) / 2)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
        for ijk in [(0, 0, 0), (31, 0, 0), (5, 39, 23), PEAK]:
            frame_point = np.array([*(np.array(ijk) * np.array(store.spacing[::-1])), 1.0])
            np.testing.assert_allclose(to_world @ frame_point, np.array([*(affine @ [*ijk, 1.0])[:3] * 0.001, 1.0]),
                                       rtol=0, atol=1e-12)
        fitted = root_matrix(store.geometry, store.shape, 2.0)
        scale = fit_scale(store.shape, store.spacing, 2.0)
        assert np.allclose(np.abs(fitted[:3, :3]), np.eye(3) * scale) and not fitted[:3, 3].any()
    unknown = Geometry.from_spacing((2.0, 1.5, 1.0))
    assert np.array_equal(root_matrix(unknown, (20, 28, 36), 2.0), np.diag([2.0 / 42] * 3 + [1.0]))  # 28 x 1.5
    assert np.array_equal(root_matrix(unknown, (20, 28, 36), 0.0, 0.001)[:3, :3], np.eye(3))

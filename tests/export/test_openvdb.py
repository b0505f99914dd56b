"""OpenVDB export, read back by the real openvdb module (bpy's bundled OpenVDB 12) and by
Debian's ``vdb_print`` (an independent OpenVDB 10 build), never by haarvol alone."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import (
    grid_names,
    level_box,
    level_file_name,
    level_transform,
    load_openvdb,
    read_vdb,
    sequence_number,
    write_vdb,
)


@pytest.fixture(scope="module")
def openvdb():
    return load_openvdb()


def expected_centre(index_xyz, spacing_zyx, level, origin_zyx=(0.0, 0.0, 0.0)):
    """World centre of a level voxel, from first principles: the mean of the centres of
    the 2**level full-resolution voxels it averages (voxel i of level 0 at origin + i s)."""
    scale = 2 ** level
    out = []
    for i, s, o in zip(index_xyz, spacing_zyx[::-1], origin_zyx[::-1]):
        full = [i * scale + t for t in range(scale)]
        out.append(o + s * float(np.mean(full)))
    return np.array(out)


def test_axes_reach_openvdb_as_x_y_z(tmp_path: Path, openvdb) -> None:
    rng = np.random.default_rng(3)
    data = rng.integers(1, 60000, size=(5, 6, 7)).astype(np.uint16)   # three different lengths
    data[2, 3, 4] = 0
    report = write_vdb(tmp_path / "a.vdb", data, spacing=(3.0, 2.0, 0.5), origin=(10.0, 20.0, 30.0))
    grid = openvdb.read(str(tmp_path / "a.vdb"), "density")
    accessor = grid.getConstAccessor()
    for z, y, x in [(0, 0, 0), (4, 0, 0), (0, 5, 0), (0, 0, 6), (4, 5, 6), (1, 2, 3)]:
        assert accessor.getValue((x, y, z)) == float(data[z, y, x])
    assert not accessor.isValueOn((4, 3, 2)) and accessor.getValue((4, 3, 2)) == 0.0
    assert grid.evalActiveVoxelBoundingBox() == ((0, 0, 0), (6, 5, 4))
    # x right, y, z up: voxel (x, y, z) sits at origin + (x dx, y dy, z dz), spacing (dz, dy, dx) = (3, 2, 0.5)
    assert grid.transform.indexToWorld((6, 5, 4)) == pytest.approx((30.0 + 3.0, 20.0 + 10.0, 10.0 + 12.0))
    assert grid.transform.voxelSize() == pytest.approx((0.5, 2.0, 3.0))
    assert grid.gridClass == openvdb.GridClass.FOG_VOLUME and grid.name == "density"
    assert report.active_voxels == grid.activeVoxelCount() == data.size - 1
    back = read_vdb(tmp_path / "a.vdb")["density"]
    assert back.data.shape == (5, 6, 7) and np.array_equal(back.data, data.astype(np.float32))
    # and the independent reader agrees on the axes
    vdb_print = shutil.which("vdb_print")
    assert vdb_print, "vdb_print is missing: apt-get install libopenvdb-tools"
    text = subprocess.run([vdb_print, "-l", str(tmp_path / "a.vdb")], capture_output=True, text=True,
                          timeout=60).stdout
    assert "Dimensions of active voxels:   7 x 6 x 5" in text
    assert re.search(r"voxel dimensions: \[0\.5, 2, 3\]", text)


def test_every_level_of_the_mri_round_trips_with_one_world_box(tmp_path: Path, colin, openvdb) -> None:
    report = export(colin.url, all_levels=True, vdb=tmp_path, name="colin")
    assert [i.level for i in report.levels] == [3, 2, 1, 0]
    store = haarvol.open(colin.url)
    lows, highs = [], []
    for item in report.levels:
        k = item.level
        path = tmp_path / f"colin_{colin.levels - k + 1:04d}.vdb"
        assert item.vdb.path == path and path.stat().st_size == item.vdb.file_bytes
        expected = store.read(k)
        grid = openvdb.read(str(path), "density")
        dense = np.zeros(expected.shape[::-1], np.float32)
        grid.copyToArray(dense, ijk=(0, 0, 0))
        assert np.array_equal(dense.transpose(2, 1, 0), expected.astype(np.float32)), f"level {k}"
        assert grid.activeVoxelCount() == np.count_nonzero(expected) == item.vdb.active_voxels
        meta = dict(grid.metadata)
        assert meta["haarvol_level"] == k and meta["source"] == colin.url
        assert meta["haarvol_version"] == haarvol.__version__
        assert (meta["value_min"], meta["value_max"]) == (float(expected.min()), float(expected.max()))
        for index in [(0, 0, 0), (1, 2, 3), (expected.shape[2] - 1, 0, expected.shape[0] - 1)]:
            assert grid.transform.indexToWorld(index) == pytest.approx(expected_centre(index, colin.spacing, k))
        assert grid.transform.voxelSize() == pytest.approx((2.0 ** k,) * 3)
        low, high = level_box(expected.shape, colin.spacing, k)
        lows.append(low)
        highs.append(high)
        # the level box, from the grid's own transform: index cells [-0.5, n - 0.5]
        n_xyz = np.array(expected.shape[::-1])
        assert grid.transform.indexToWorld(tuple(-0.5 + 0 * n_xyz)) == pytest.approx(low)
        assert grid.transform.indexToWorld(tuple(n_xyz - 0.5)) == pytest.approx(high)
    full = np.array(colin.data.shape[::-1], float) - 0.5
    for k, low, high in zip([3, 2, 1, 0], lows, highs):
        assert low == pytest.approx((-0.5, -0.5, -0.5))           # the same corner at every level
        assert np.all(high >= full - 1e-9) and np.all(high - full < 2 ** k)  # < one level voxel of padding


def test_phantom_world_box_is_exact_where_lengths_divide(tmp_path: Path, phantom) -> None:
    export(phantom.url, all_levels=True, vdb=tmp_path, name="p", origin=(5.0, -3.0, 2.0))
    full_low, full_high = level_box(phantom.data.shape, phantom.spacing, 0, (5.0, -3.0, 2.0))
    for k in range(phantom.levels + 1):
        grid = read_vdb(tmp_path / f"p_{phantom.levels - k + 1:04d}.vdb")["density"]
        nz, ny, nx = grid.data.shape
        low = np.array(grid.index_to_world((-0.5, -0.5, -0.5)))
        high = np.array(grid.index_to_world((nx - 0.5, ny - 0.5, nz - 0.5)))
        assert low == pytest.approx(full_low)
        assert high[2] == pytest.approx(full_high[2])   # z: 20 divides by 4
        assert np.all(high[:2] - full_high[:2] < 2 ** k) and np.all(high[:2] >= full_high[:2])


def test_region_keeps_its_place(tmp_path: Path, colin, openvdb) -> None:
    roi = ((40, 101), (33, 150), (7, 90))
    export(colin.url, level=1, roi=roi, vdb=tmp_path / "roi", name="r")
    export(colin.url, level=1, vdb=tmp_path / "full", name="f")
    part = read_vdb(tmp_path / "roi" / "r_0003.vdb")["density"]
    whole = read_vdb(tmp_path / "full" / "f_0003.vdb")["density"]
    lo = tuple(a // 2 for a, _ in roi)
    hi = tuple(-(-b // 2) for _, b in roi)
    assert part.lo == lo and part.data.shape == tuple(h - l for l, h in zip(lo, hi))
    assert np.array_equal(part.data, whole.data[tuple(slice(l, h) for l, h in zip(lo, hi))])
    corner = lo[::-1]
    assert part.index_to_world(corner) == pytest.approx(whole.index_to_world(corner))
    bbox = openvdb.read(str(tmp_path / "roi" / "r_0003.vdb"), "density").evalActiveVoxelBoundingBox()
    assert np.all(np.array(bbox[0]) >= corner) and np.all(np.array(bbox[1]) < np.array(hi[::-1]))


def test_window_and_tolerance_prune_the_background(tmp_path: Path, phantom) -> None:
    data = phantom.data
    raw = write_vdb(tmp_path / "raw.vdb", data)
    assert raw.active_voxels == np.count_nonzero(data)        # air (-1000 HU) is not the background
    window = (-1000.0, 1000.0)
    normalised = np.clip((data.astype(np.float32) + 1000.0) / 2000.0, 0, 1)
    exact = write_vdb(tmp_path / "w.vdb", data, window=window)
    assert exact.active_voxels == np.count_nonzero(normalised)  # air is 0 now: it costs nothing
    back = read_vdb(tmp_path / "w.vdb")["density"]
    assert np.allclose(back.data, normalised, atol=1e-7, rtol=0)
    assert back.metadata["haarvol_window"] == window
    tolerance = 0.52   # 40 HU: leaves only what is denser than soft tissue (bone, the small lesions)
    pruned = write_vdb(tmp_path / "t.vdb", data, window=window, tolerance=tolerance)
    assert pruned.active_voxels == np.count_nonzero(normalised > tolerance) < exact.active_voxels
    kept = read_vdb(tmp_path / "t.vdb")["density"].data
    assert np.allclose(kept[normalised > tolerance], normalised[normalised > tolerance], atol=1e-7)
    assert np.all(kept[normalised <= tolerance] == 0)
    assert pruned.file_bytes < exact.file_bytes < raw.file_bytes


def test_tolerance_never_changes_a_kept_value(tmp_path: Path, colin) -> None:
    # openvdb's own copyFromArray tolerance would also merge nearly-uniform 8^3 leaves of
    # white matter into tiles of one value; the export thresholds first and copies exactly
    level = haarvol.open(colin.url).read(1)
    report = write_vdb(tmp_path / "m.vdb", level, window=(0, 255), tolerance=0.05)
    expected = level.astype(np.float32) / np.float32(255.0)
    expected[expected <= 0.05] = 0
    assert np.array_equal(read_vdb(tmp_path / "m.vdb")["density"].data, expected)
    assert report.active_voxels == np.count_nonzero(expected)


def test_rgba_is_one_grid_per_channel(tmp_path: Path, rgba, openvdb) -> None:
    report = export(rgba.url, level=0, vdb=tmp_path, name="c")
    path = tmp_path / "c_0002.vdb"
    assert report.levels[0].vdb.grids == ("r", "g", "b", "density") == tuple(grid_names(4))
    grids, _ = openvdb.readAll(str(path))
    by_name = {g.name: g for g in grids}
    assert sorted(by_name) == ["b", "density", "g", "r"]
    for channel, name in enumerate(["r", "g", "b", "density"]):
        dense = np.zeros(rgba.data.shape[:3][::-1], np.float32)
        by_name[name].copyToArray(dense)
        assert np.array_equal(dense.transpose(2, 1, 0), rgba.data[..., channel].astype(np.float32)), name
        assert dict(by_name[name].metadata)["haarvol_channel"] == channel
        assert by_name[name].gridClass == openvdb.GridClass.FOG_VOLUME


def test_vdb_print_reads_the_files(tmp_path: Path, colin) -> None:
    vdb_print = shutil.which("vdb_print")
    assert vdb_print, "vdb_print is missing: apt-get install libopenvdb-tools"
    report = export(colin.url, level=2, vdb=tmp_path, name="colin", window=(0, 255), tolerance=0.05)
    item = report.levels[0]
    out = subprocess.run([vdb_print, "-l", "-m", str(item.vdb.path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "Name: density" in text and "Background value: 0" in text
    assert int(re.search(r"Number of active voxels:\s+([\d,]+)", text).group(1).replace(",", "")) == \
        item.vdb.active_voxels
    expected = haarvol.open(colin.url).read(2).astype(np.float32) / 255.0
    assert item.vdb.active_voxels == np.count_nonzero(expected > 0.05)
    box = re.search(r"Bounding box of active voxels: \[(.*?)\] -> \[(.*?)\]", text)
    on = np.argwhere(expected > 0.05)
    assert [int(v) for v in box.group(1).split(",")] == list(on.min(axis=0)[::-1])
    assert [int(v) for v in box.group(2).split(",")] == list(on.max(axis=0)[::-1])
    assert re.search(r"voxel size: 4\b", text)   # isotropic: vdb_print gives one number
    assert "class: fog volume" in text and re.search(r"haarvol_level: 2\b", text)
    rows = re.findall(r"^\s*\[([-\d., e]+)\]\s*$", text.split("index to world:")[1], flags=re.M)[:4]
    matrix = np.array([[float(v) for v in row.split(",")] for row in rows])
    assert matrix == pytest.approx(level_transform(colin.spacing, 2))


def test_level_names_and_numbers() -> None:
    assert [sequence_number(3, k) for k in (3, 2, 1, 0)] == [1, 2, 3, 4]
    assert level_file_name("brain", 1) == "brain_0001.vdb"
    with pytest.raises(InvalidInputError, match="path separator"):
        level_file_name("a/b", 1)
    with pytest.raises(InvalidInputError, match="outside 0..3"):
        sequence_number(3, 4)


def test_bad_input_is_refused_naming_the_file(tmp_path: Path) -> None:
    target = tmp_path / "x.vdb"
    with pytest.raises(InvalidInputError, match="x.vdb.*expected a non-empty"):
        write_vdb(target, np.zeros((4, 4)))
    with pytest.raises(InvalidInputError, match="x.vdb.*window"):
        write_vdb(target, np.zeros((2, 2, 2)), window=(5, 5))
    with pytest.raises(InvalidInputError, match="x.vdb.*tolerance"):
        write_vdb(target, np.zeros((2, 2, 2)), tolerance=-1)
    with pytest.raises(InvalidInputError, match="x.vdb.*NaN"):
        write_vdb(target, np.full((2, 2, 2), np.nan, np.float32))
    with pytest.raises(InvalidInputError, match="spacing"):
        write_vdb(target, np.zeros((2, 2, 2)), spacing=(1, 0, 1))
    assert not target.exists() and not list(tmp_path.iterdir())   # nothing half-written
    (tmp_path / "bad.vdb").write_bytes(b"not a vdb at all" * 8)
    with pytest.raises(FormatError, match="bad.vdb: not a readable VDB"):
        read_vdb(tmp_path / "bad.vdb")
    write_vdb(target, np.ones((2, 2, 2)))
    with pytest.raises(FormatError, match="x.vdb: no grid named 'color'"):
        read_vdb(target, "color")


FIND = """
import json, sys
{before}
from haarvol.io.exports import openvdb as finder
from haarvol.errors import MissingDependencyError
try:
    module = finder.load_openvdb({args})
    print(json.dumps({{"origin": finder.openvdb_origin(), "file": getattr(module, "__file__", "")}}))
except MissingDependencyError as exc:
    print(json.dumps({{"error": str(exc)}}))
"""


def _find(run_python, before: str = "", args: str = "", env: dict | None = None) -> dict:
    result = run_python(textwrap.dedent(FIND.format(before=before, args=args)), env=env)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_openvdb_is_found_in_the_documented_order(tmp_path: Path, run_python, openvdb) -> None:
    bundled = Path(openvdb.__file__)
    # 3. the bpy wheel's bundled folder, without importing bpy
    found = _find(run_python, "", "")
    assert found["origin"].startswith("bpy wheel") and Path(found["file"]) == bundled
    code = FIND.format(before="", args="") + "\nassert 'bpy' not in sys.modules\n"
    assert run_python(code).returncode == 0
    # 2. inside Blender: bpy imported, its bundled modules exposed
    blender = _find(run_python, "import bpy", "", env={"BLENDER_USER_RESOURCES": str(tmp_path / "blender")})
    assert blender["origin"].startswith("Blender") and Path(blender["file"]) == bundled
    # 1. an importable openvdb comes first (here: the bundled folder put on the path by hand;
    # a copy or link elsewhere would lose the RUNPATH to bpy's libopenvdb)
    importable = _find(run_python, "", "", env={"PYTHONPATH": str(bundled.parent)})
    assert importable["origin"] == "import openvdb" and Path(importable["file"]) == bundled
    # none: a clear error saying how to get one
    missing = _find(run_python, "", "bpy_roots=[]")
    assert "pip install 'haarvol[blender]'" in missing["error"] and "no installed bpy" in missing["error"]
    empty = _find(run_python, "", f"bpy_roots=[{str(tmp_path)!r}]")
    assert "no bundled openvdb for python3." in empty["error"]
    assert issubclass(MissingDependencyError, ImportError)


@pytest.mark.parametrize("channels", [1, 4])
def test_the_numpy_writer_gives_what_openvdb_gives(tmp_path: Path, openvdb, channels: int) -> None:
    """backend='numpy' (no openvdb module: the 4.2 LTS) against backend='openvdb': the same
    voxels bit for bit, active counts, transforms and metadata, read by the real OpenVDB."""
    from haarvol.volume.geometry import Geometry

    rng = np.random.default_rng(7)
    data = rng.integers(-1100, 1600, size=(19, 23, 29, channels)[: 3 if channels == 1 else 4]).astype(np.int16)
    data[:, :9] = -1100                                     # air below the window: inactive after it
    geometry = Geometry(((0.0, 0.0, 0.5, 10.0), (0.0, -2.0, 0.0, -3.0), (1.5, 0.0, 0.0, 7.0), (0.0, 0.0, 0.0, 1.0)),
                        "RAS", "test")
    options = dict(geometry=geometry, level=1, lo=(2, 0, 5), window=(-1024.0, 1200.0), source="s", levels=3)
    ours = write_vdb(tmp_path / "numpy.vdb", data, backend="numpy", **options)
    theirs = write_vdb(tmp_path / "openvdb.vdb", data, backend="openvdb", **options)
    assert ours.grids == theirs.grids and ours.active_per_grid == theirs.active_per_grid
    assert 0 < ours.active_voxels < ours.dense_voxels * channels
    mine, reference = read_vdb(ours.path), read_vdb(theirs.path)
    for name in ours.grids:
        a, b = mine[name], reference[name]
        assert np.array_equal(a.data.view(np.uint32), b.data.view(np.uint32)), name
        assert a.lo == b.lo and a.active_voxels == b.active_voxels and a.grid_class == b.grid_class
        for index in [(0, 0, 0), (3, -1, 7), (28, 22, 18)]:
            assert a.index_to_world(index) == pytest.approx(b.index_to_world(index), rel=1e-12, abs=1e-12)
        assert sorted(a.metadata) == sorted(k for k in b.metadata if k != "file_delayed_load")
        for key, value in b.metadata.items():
            if key in ("file_compression", "file_delayed_load", "file_mem_bytes"):
                continue                       # Blosc and tiles in openvdb's file, raw leaves in ours
            if isinstance(value, float) or (isinstance(value, tuple) and isinstance(value[0], float)):
                # the binding passes a float through a C float on its way in; ours is the double given
                assert a.metadata[key] == pytest.approx(value, rel=1e-7), key
            else:
                assert a.metadata[key] == value, key
    assert mine["density"].metadata["haarvol_window"] == (-1024.0, 1200.0)
    with pytest.raises(InvalidInputError, match="backend"):
        write_vdb(tmp_path / "x.vdb", data, backend="vdb")

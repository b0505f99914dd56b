"""USD stages: checked by usd-core (structure, pxr.UsdValidation) in this process and
imported by Blender (bpy.ops.wm.usd_import) in another one: bpy bundles its own pxr,
which must never share a process with usd-core's."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdVol

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import level_box, level_transform
from haarvol.io.exports.usd import UsdLevel, validate_stage, write_usd_stage


def _stage_file(stage_path: Path, attr) -> str:
    value = attr.Get()
    return str((stage_path.parent / value.path).resolve()) if value is not None else ""


def test_stage_has_levels_as_time_samples_and_variants(tmp_path: Path, colin) -> None:
    usd = tmp_path / "scene" / "brain.usda"
    report = export(colin.url, all_levels=True, usd=usd)
    assert report.usd == usd
    files = {i.level: i.vdb.path for i in report.levels}
    assert {k: p.name for k, p in files.items()} == {3: "brain_0001.vdb", 2: "brain_0002.vdb",
                                                     1: "brain_0003.vdb", 0: "brain_0004.vdb"}
    assert all(p.parent == usd.parent for p in files.values())     # beside the stage without --vdb
    errors, warnings = validate_stage(usd)
    assert errors == [], errors
    stage = Usd.Stage.Open(str(usd))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(0.001)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1, 4)
    prim = stage.GetDefaultPrim()
    assert prim.GetPath() == Sdf.Path("/brain") and prim.IsA(UsdVol.Volume)
    volume = UsdVol.Volume(prim)
    assert volume.GetFieldPaths() == {"density": Sdf.Path("/brain/density")}
    field = UsdVol.OpenVDBAsset(stage.GetPrimAtPath("/brain/density"))
    assert field.GetFieldNameAttr().Get() == "density"
    assert field.GetFieldClassAttr().Get() == UsdVol.Tokens.fogVolume
    lod = prim.GetVariantSets().GetVariantSet("lod")
    assert lod.GetVariantSelection() == "progressive"
    assert sorted(lod.GetVariantNames()) == ["level0", "level1", "level2", "level3", "progressive"]
    attr = field.GetFilePathAttr()
    assert attr.GetTimeSamples() == [1.0, 2.0, 3.0, 4.0]
    for number, level in zip([1, 2, 3, 4], [3, 2, 1, 0]):
        value = attr.Get(Usd.TimeCode(number))
        assert value.path == f"./brain_{number:04d}.vdb" and Path(value.resolvedPath) == files[level]
    for level in range(4):
        lod.SetVariantSelection(f"level{level}")
        attr = UsdVol.OpenVDBAsset(stage.GetPrimAtPath("/brain/density")).GetFilePathAttr()
        assert attr.GetNumTimeSamples() == 0
        assert Path(attr.Get().resolvedPath) == files[level]
    # extent: every level's box (the coarsest pads odd lengths)
    extent = np.array(volume.GetExtentAttr().Get())
    boxes = [level_box(haarvol_shape(colin, k), colin.spacing, k) for k in range(4)]
    assert extent[0] == pytest.approx(np.min([b[0] for b in boxes], axis=0))
    assert extent[1] == pytest.approx(np.max([b[1] for b in boxes], axis=0))
    assert extent[0] == pytest.approx((-0.5, -0.5, -0.5))
    # no transform of its own: the grids carry spacing and origin (see haarvol.io.exports.usd)
    assert UsdGeom.Xformable(prim).GetOrderedXformOps() == []


def haarvol_shape(store, level: int) -> tuple[int, ...]:
    import haarvol

    return haarvol.open(store.url).level_shape(level)


def test_binary_stage_with_vdb_folder_elsewhere_validates(tmp_path: Path, phantom) -> None:
    usd = tmp_path / "stage" / "p.usdc"
    export(phantom.url, all_levels=True, usd=usd, vdb=tmp_path / "grids", window=(-1000, 1000))
    assert usd.read_bytes()[:8] == b"PXR-USDC"
    errors, _ = validate_stage(usd)
    assert errors == [], errors
    stage = Usd.Stage.Open(str(usd))
    attr = UsdVol.OpenVDBAsset(stage.GetPrimAtPath("/p/density")).GetFilePathAttr()
    assert attr.Get(Usd.TimeCode(1)).path == "../grids/p_0001.vdb"
    assert Path(attr.Get(Usd.TimeCode(3)).resolvedPath) == (tmp_path / "grids" / "p_0003.vdb").resolve()


def test_validation_catches_a_missing_level_file(tmp_path: Path, phantom) -> None:
    usd = tmp_path / "p.usda"
    report = export(phantom.url, all_levels=True, usd=usd)
    report.levels[0].vdb.path.unlink()
    errors, _ = validate_stage(usd)
    assert errors and all("p_0001.vdb" in e for e in errors), errors
    with pytest.raises(FormatError, match="nothing.usda: USD cannot open"):
        validate_stage(tmp_path / "nothing.usda")


def test_single_level_stage(tmp_path: Path, rgba) -> None:
    usd = tmp_path / "one.usda"
    export(rgba.url, level=0, usd=usd, name="cube")
    assert validate_stage(usd)[0] == []
    stage = Usd.Stage.Open(str(usd))
    volume = UsdVol.Volume(stage.GetPrimAtPath("/cube"))
    assert sorted(volume.GetFieldPaths()) == ["b", "density", "g", "r"]   # RGBA: a field per grid
    for name in ("r", "g", "b", "density"):
        asset = UsdVol.OpenVDBAsset(stage.GetPrimAtPath(f"/cube/{name}"))
        assert asset.GetFieldNameAttr().Get() == name
        assert asset.GetFilePathAttr().Get(Usd.TimeCode(2)).path == "./cube_0002.vdb"
    assert sorted(stage.GetDefaultPrim().GetVariantSets().GetVariantSet("lod").GetVariantNames()) == \
        ["level0", "progressive"]


def test_stage_arguments_are_checked(tmp_path: Path) -> None:
    vdb = tmp_path / "a_0001.vdb"
    vdb.write_bytes(b"x")
    level = UsdLevel(0, 1, vdb, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    with pytest.raises(InvalidInputError, match="s.txt: a USD stage is"):
        write_usd_stage(tmp_path / "s.txt", [level])
    with pytest.raises(InvalidInputError, match="no levels"):
        write_usd_stage(tmp_path / "s.usda", [])
    with pytest.raises(InvalidInputError, match="distinct"):
        write_usd_stage(tmp_path / "s.usda", [level, UsdLevel(1, 1, vdb, (0, 0, 0), (1, 1, 1))])
    with pytest.raises(FormatError, match="level 2 file .*b_0002.vdb does not exist"):
        write_usd_stage(tmp_path / "s.usda", [UsdLevel(2, 1, tmp_path / "b_0002.vdb", (0, 0, 0), (1, 1, 1))])
    assert not (tmp_path / "s.usda").exists()


BLENDER_IMPORT = """
import json, os, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
assert bpy.ops.wm.usd_import(filepath=sys.argv[1]) == {"FINISHED"}
out = []
for ob in bpy.data.objects:
    if ob.type != "VOLUME":
        continue
    v = ob.data
    frames = []
    for f in range(v.frame_start, v.frame_start + v.frame_duration):
        bpy.context.scene.frame_set(f)
        v.grids.load()
        frames.append({"frame": f, "file": bpy.path.abspath(v.grids.frame_filepath),
                       "grids": sorted(g.name for g in v.grids),
                       "matrix": [list(row) for row in v.grids["density"].matrix_object]})
    out.append({"name": ob.name, "is_sequence": bool(v.is_sequence), "frame_start": v.frame_start,
                "frame_duration": v.frame_duration, "scale": list(ob.matrix_world.to_scale()), "frames": frames})
print("RESULT " + json.dumps(out))
"""


def test_blender_imports_the_levels_as_a_volume_sequence(tmp_path: Path, phantom, run_python) -> None:
    usd = tmp_path / "ct.usda"
    origin = (5.0, -3.0, 2.0)
    report = export(phantom.url, all_levels=True, usd=usd, window=(-1000, 1000), origin=origin)
    script = tmp_path / "import_usd.py"
    script.write_text(textwrap.dedent(BLENDER_IMPORT))
    code = (f"import sys; sys.argv = [{str(script)!r}, {str(usd)!r}]; "
            f"exec(compile(open({str(script)!r}).read(), {str(script)!r}, 'exec'))")
    result = run_python(code, env={"BLENDER_USER_RESOURCES": str(tmp_path / "blender")}, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    line = next(ln for ln in result.stdout.splitlines() if ln.startswith("RESULT "))
    volumes = json.loads(line[len("RESULT "):])
    assert len(volumes) == 1, volumes
    volume = volumes[0]
    assert volume["name"] == "ct" and volume["is_sequence"]
    assert (volume["frame_start"], volume["frame_duration"]) == (1, phantom.levels + 1)
    assert volume["scale"] == pytest.approx([0.001] * 3)                  # metersPerUnit, mm -> m
    by_number = {phantom.levels - i.level + 1: i for i in report.levels}
    for frame in volume["frames"]:
        item = by_number[frame["frame"]]
        assert Path(frame["file"]) == item.vdb.path.resolve()           # each frame plays its own level
        assert frame["grids"] == ["density"]
        # Blender's matrix (column vectors) is the transpose of OpenVDB's row-vector layout
        expected = level_transform(phantom.spacing, item.level, origin).T
        assert np.array(frame["matrix"]) == pytest.approx(expected)


INSIDE_BLENDER = """
import json, sys
import bpy
from haarvol.io.exports.levels import export
from haarvol.io.exports import openvdb
from haarvol.io.exports.usd import validate_stage
report = export(sys.argv[1], all_levels=True, usd=sys.argv[2])
import pxr
print("RESULT " + json.dumps({"pxr": pxr.__file__, "openvdb": openvdb.openvdb_origin(),
                              "errors": validate_stage(sys.argv[2])[0], "levels": len(report.levels)}))
"""


def test_export_inside_blender_uses_blenders_own_libraries(tmp_path: Path, phantom, run_python) -> None:
    usd = tmp_path / "in_blender.usda"
    code = f"import sys; sys.argv = ['x', {phantom.url!r}, {str(usd)!r}]\n" + textwrap.dedent(INSIDE_BLENDER)
    result = run_python(code, env={"BLENDER_USER_RESOURCES": str(tmp_path / "blender")}, timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    found = json.loads(next(ln for ln in result.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    assert "/bpy/" in found["pxr"] and found["openvdb"].startswith("Blender")
    assert found["errors"] == [] and found["levels"] == phantom.levels + 1

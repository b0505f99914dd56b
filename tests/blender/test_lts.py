"""What differs on the Blender LTS releases (tests/run.sh runs the add-on's bpy tests
again on bpy 4.2 and 4.5, and this file on every bpy): the ``bpy`` wheels before 4.4
bundle no openvdb module, so there the volume target writes its files with haarvol's
numpy writer, and Blender's own OpenVDB reads them; from 4.4 on it writes with openvdb."""

from __future__ import annotations


def test_the_volume_target_streams_with_openvdb_or_the_numpy_writer(bpy_case, aniso) -> None:
    out = bpy_case("volume_or_reason", store=aniso.url)
    assert out["message"] == "" and out["level"] == aniso.levels and out["children"] == ["VOLUME"], out
    assert out["openvdb"] == (tuple(out["version"]) >= (4, 4, 0)), out
    # Blender read the file: its grid, and the evaluated object's box, which Blender takes
    # from the tree's active voxels (a file Blender cannot read gives an empty box)
    assert out["grids"] == ["density"] and out["grid_error"] == "", out
    assert min(out["box_size"]) > 0.0, out

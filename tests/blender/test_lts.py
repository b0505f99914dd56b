"""What differs on the Blender LTS releases (tests/run.sh runs the add-on's bpy tests
again on bpy 4.2 and 4.5, and this file on every bpy): the ``bpy`` wheels before 4.4
bundle no openvdb module, so there the volume target must say so in one line and leave
nothing behind, while from 4.4 on it streams."""

from __future__ import annotations


def test_the_volume_target_streams_or_names_the_blender_that_has_openvdb(bpy_case, aniso) -> None:
    out = bpy_case("volume_or_reason", store=aniso.url)
    if tuple(out["version"]) >= (4, 4, 0):
        assert out["message"] == "" and out["level"] == aniso.levels and out["children"] == ["VOLUME"]
    else:
        message = out["message"]
        assert "openvdb" in message and "4.4" in message and "plane target" in message, message
        assert "Traceback" not in message and len(message.strip().splitlines()) == 1, message
        assert out["level"] is None and out["objects"] == []          # the failed load removed its root

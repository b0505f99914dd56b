"""Air is nothing: a CT in the volume target shows no box (real bpy, a process per case)."""

from __future__ import annotations

import numpy as np

from haarvol.render.transfer import preset
from haarvol.scene.shading import air_value, grid_air

# Cycles noise at 8 samples and the two targets' sampling (a continuous medium against
# slices on voxel centres) move the silhouette by about a pixel: at 64 pixels that is a few
# per cent of the box; the tinted box the grid showed before covered the whole of it.
COVERAGE_BOUND = 0.1


def test_the_air_is_where_the_ramp_is_still_transparent() -> None:
    ct = preset("ct").with_range(-1000.0, 2000.0)
    air = air_value(ct, np.dtype(np.int16))
    assert air is not None and air == int(air)
    assert ct.lookup([air])[0, 3] == 0.0 and ct.lookup([air + 1.0])[0, 3] > 0.0
    opaque = type(ct)(np.full((4, 4), 0.5, np.float32), -1.0, 1.0)   # shows everything
    assert air_value(opaque) is None
    assert grid_air(opaque, np.dtype(np.int16), -1024.0) == -1025.0


def test_a_ct_renders_without_a_box_in_the_volume_target(bpy_case, aniso) -> None:
    out = bpy_case("air_coverage", store=aniso.url)
    grid = out["grid"]
    assert grid["background"] == 0.0                       # the background is air ...
    assert grid["material_air"] == grid["air"] and grid["alpha_at_air"] == 0.0 < grid["alpha_above_air"]
    assert grid["minimum"] < grid["air"]                   # ... the phantom has air around it
    assert grid["active"] == grid["above_air"] < grid["voxels"]   # and air voxels are inactive
    # both targets sample smoothly: linear terraces of a coarse level showed as rings
    assert out["volume_interpolation"] == "CUBIC" and out["image_interpolation"] == ["Cubic"], out
    volume, planes = out["VOLUME"]["coverage"], out["PLANES"]["coverage"]
    assert 0.05 < planes < 0.95                            # the head, not the box
    assert abs(volume - planes) <= COVERAGE_BOUND, out

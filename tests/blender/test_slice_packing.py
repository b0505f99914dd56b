"""A timer call runs the next staging unit only when the time that units of its kind took
so far says it still fits the slice: a cheap unit (a material's) followed by a costly one
(a page's image) must not overrun it (``blender_addon.units.UnitTimes``). The units' costs
are on a clock of the test's own, so the calls' lengths are exact, not measured."""

from __future__ import annotations

SLICE = 0.05
# a page's image costs most of a slice, its fill less than half, its material nothing: after
# fill and material, the call is 20 ms in; the last unit's length (0) says another 40 ms
# image fits, the image's own says it does not
COSTS = {"stage_image": 0.040, "fill_image": 0.020, "stage_material": 0.0, "stage_mesh": 0.001}


def test_no_call_starts_a_unit_that_its_kind_says_overruns_the_slice(bpy_case, aniso) -> None:
    out = bpy_case("slice_packing", store=aniso.url, costs=COSTS, slice_seconds=SLICE)
    assert out["level"] == 0
    ticks = out["ticks"]
    assert sum(t["units"].count("stage_image") for t in ticks) >= 3 * (aniso.levels + 1)   # every stack's pages
    for t in ticks:
        assert t["seconds"] <= SLICE + 1e-9 or len(t["units"]) == 1, t
    # and calls are still filled: a fill and the next material share one
    assert any(t["units"][:2] == ["fill_image", "stage_material"] for t in ticks), ticks

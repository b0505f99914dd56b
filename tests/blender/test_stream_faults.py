"""A running stream meets the outside world (issue #9, point 7): it is cancelled, its
object is deleted, another .blend is opened, the home file is read. Each leaves no
exception (none logged from the timer callback either), no timer, no running session,
and objects that show one whole level of the store (or are gone with their file)."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("target", ["VOLUME", "PLANES"])
def test_cancel_delete_and_file_loads_leave_no_timer_no_error_no_half_level(bpy_case, aniso, target) -> None:
    out = bpy_case("stream_faults", store=aniso.url, target=target)
    assert sorted(out) == ["cancel", "delete", "open_mainfile", "read_homefile"]
    for fault, seen in out.items():
        assert seen["state_before"] == "refining", (fault, seen)
        assert seen["shown_before"] == aniso.levels - 1, (fault, seen)   # level 1 in, level 0 under way
        assert "Traceback" not in seen["log"] and "Error" not in seen["log"], (fault, seen["log"])
        assert seen["timer"] is False, fault
        assert seen["running"] == 0, fault
        assert seen["state"] == "cancelled", (fault, seen)
    check = "max_abs" if target == "VOLUME" else "stack_levels"
    expected = 0.0 if target == "VOLUME" else [aniso.levels - 1]

    cancel = out["cancel"]   # the scene keeps level 1, whole, and the panel still shows the session
    assert cancel["object_left"] and cancel["shown_after"] == aniso.levels - 1
    assert cancel[check] == expected
    assert len(cancel["registry"]) == 1

    delete = out["delete"]   # the session ends quietly; the parts left show level 1, whole
    assert not delete["object_left"] and delete["registry"] == []
    assert "was deleted" in delete["warning"]
    assert delete["parts_left"] and delete[check] == expected

    for fault in ("open_mainfile", "read_homefile"):   # the old scene's objects are gone, a new stream works
        seen = out[fault]
        assert seen["registry"] == [] and not seen["object_left"] and seen["parts_left"] == [], (fault, seen)
        assert seen["reloaded_level"] == 0, fault

"""Clean failure: a load that fails leaves no object and one report line, no traceback
(real bpy, a process per case, its console captured)."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("mode", ["WAIT", "TIMER"])
def test_a_bad_file_leaves_nothing_and_one_clean_line(bpy_case, mode) -> None:
    out = bpy_case("failed_load", target="VOLUME", mode=mode, _console=True)
    assert out["objects_after"] == out["objects_before"] == []
    assert out["volumes"] == out["meshes"] == 0
    console = out["_stdout"] + out["_stderr"]
    assert "Traceback" not in console, console
    (error,) = out["session_errors"]
    assert "scan.nii" in error and "\n" not in error
    if mode == "WAIT":
        assert out["result"] == ["CANCELLED"]
        assert out["message"].strip().splitlines() == [f"Error: {error}"]
    else:   # the timer ran it: the operator had returned already, the watcher reports the error
        assert out["result"] == ["FINISHED"]

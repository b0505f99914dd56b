"""The UI's timer calls stay short at any size: a level is staged off to the side in
bounded units, then swapped in by one call that only moves pointers, and .vdb files are
written by another process (openvdb holds the GIL while it writes).

No timings are asserted (the machine is shared): each timer call's *work* is, from the
session's own record (``Session.tick_work``: the kind and pixels/voxels of each unit a
call ran), with one unit per call (``SLICE_SECONDS = 0``). The times themselves are in
``haarvol bench``'s Blender section (the longest UI slice per target, for the sample and
a 512^3 store).
"""

from __future__ import annotations

import pytest

PAGE_SIDE = 64      # small pages, so that the 20x28x36 phantom has several per stack


def check_swaps(out: dict, levels: list[int]) -> None:
    """Each level went in by one call that ran only its swap (load units), with the
    previous level shown whole up to that call and everything staged before it."""
    assert [s["before"]["level"] for s in out["swaps"]] == levels
    previous = None
    for swap in out["swaps"]:
        before, after = swap["before"], swap["after"]
        assert {kind for kind, _ in swap["work"]} == {"load"}, swap["work"]
        if previous is None:
            assert before["shown"]["levels"] == []                  # the preview: nothing shown yet
        else:
            assert before["shown"]["levels"] == [previous]          # the previous level, whole
        assert after["levels"] == [before["level"]]
        assert not any(swap["staged_after"].values()), swap["staged_after"]
        assert not any(".staged" in name for name in after["data"])
        previous = before["level"]


def test_plane_levels_are_staged_page_by_page_and_swapped_in_one_call(bpy_case, aniso) -> None:
    out = bpy_case("ui_slices", store=aniso.url, target="PLANES", page_side=PAGE_SIDE)
    assert out["page_side"] == PAGE_SIDE
    # level 0 has several pages on every stack, each within the page limit
    assert all(len(pages) > 1 for pages in out["pages"].values()), out["pages"]
    assert all(w <= PAGE_SIDE and h <= PAGE_SIDE for pages in out["pages"].values() for w, h in pages)
    levels = list(range(aniso.levels, -1, -1))
    check_swaps(out, levels)
    for swap in out["swaps"]:
        staged = swap["before"]["staged"]
        assert staged["images"] and staged["meshes"] and not staged["volumes"]
        assert len(staged["meshes"]) == 3                            # one per stack
        assert swap["before"]["staged_pixels_max_abs"] == 0.0       # every page staged, exactly
    stage_work = [work for tick in out["ticks"] for kind, work in tick if kind == "stage"]
    assert len(stage_work) > 3 * (aniso.levels + 1)                  # more units than stacks: pages one by one
    assert max(stage_work) <= PAGE_SIDE * PAGE_SIDE                  # no call staged more than one page
    for tick in out["ticks"]:
        kinds = [kind for kind, _ in tick]
        assert "load" in kinds or len(kinds) <= 1, tick             # one unit a call, but for the swap
    assert out["stack_levels"] == [0] and not any(out["staged_at_end"].values())


def test_volume_levels_are_written_by_another_process_and_swapped_in_one_call(bpy_case, aniso) -> None:
    out = bpy_case("ui_slices", store=aniso.url, target="VOLUME")
    # the store's first open and read (imports, zarr's I/O start) ran in a thread the timer polled;
    # a later session on the open store starts refining at once
    assert "opening" in out["preview_states"] and out["preview_thread"]
    assert "opening" not in out["refine_states"] and not out["refine_thread"]
    assert out["writer_pid"] > 0 and out["writer_pid"] != out["os_pid"]     # not Blender's process
    assert out["writer_alive"]                                              # one worker, kept for the next level
    check_swaps(out, list(range(aniso.levels, -1, -1)))
    for swap in out["swaps"]:
        assert len(swap["before"]["staged"]["volumes"]) == 1 and not swap["before"]["staged"]["images"]
    voxels = [work for tick in out["ticks"] for kind, work in tick if kind in ("export", "stage")]
    assert max(voxels) <= aniso.shape[0] * aniso.shape[1] * aniso.shape[2]   # a brick a unit
    assert out["max_abs"] == 0.0                                            # the worker wrote the level exactly


@pytest.mark.parametrize("target", ["VOLUME", "PLANES"])
def test_a_cancel_while_staging_leaves_the_previous_level_whole_and_nothing_staged(bpy_case, aniso, target) -> None:
    out = bpy_case("ui_slices", store=aniso.url, target=target, page_side=PAGE_SIDE, cancel_in_stage=True)
    assert out["state_before"] == "refining" and out["state"] == "cancelled"
    assert any(out["staged_before_cancel"].values())                 # it was cancelled mid-way through staging
    assert not any(out["staged_at_end"].values()), out["staged_at_end"]
    assert out["shown_level"] == aniso.levels                         # still the preview
    if target == "VOLUME":
        assert out["max_abs"] == 0.0
    else:
        assert out["stack_levels"] == [aniso.levels]

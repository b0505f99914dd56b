"""The add-on in real Blender (the bpy module), each case in a process of its own."""

from __future__ import annotations

import math

import numpy as np
import pytest

import haarvol
from haarvol.scene.frames import level_box_xyz, volume_box_xyz
from haarvol.scene.limits import default_planes


def test_register_and_unregister_twice(bpy_case) -> None:
    seen = bpy_case("register_twice")["seen"]
    assert [phase for phase, _ in seen] == ["registered", "unregistered"] * 2 + ["enabled", "disabled"] * 2
    for phase, state in seen:
        on = phase in ("registered", "enabled")
        assert state == {key: on for key in state}, (phase, state)


@pytest.mark.parametrize("target", ["VOLUME", "PLANES"])
def test_load_preview_builds_the_objects(bpy_case, aniso, target) -> None:
    out = bpy_case("build_objects", store=aniso.url, target=target)
    assert out["type"] == "EMPTY"
    assert out["level"] == out["levels"] == aniso.levels
    for key in ("haarvol_source", "haarvol_level", "haarvol_roi", "haarvol_preset", "haarvol_window",
                "haarvol_store", "haarvol_cache"):
        assert key in out["keys"]
    children = out["children"]
    assert all(parent == out["root"] for _, _, parent in children)
    if target == "VOLUME":
        assert [(t) for _, t, _ in children] == ["VOLUME"]
        assert out["grid"]["name"] == "density"
        assert out["material"] == [f"HaarVol Volume.{out['root']}"]
    else:
        assert sorted(t for _, t, _ in children) == ["MESH"] * 3
        stacks = out["stacks"]
        shape = [n // (1 << aniso.levels) + (n % (1 << aniso.levels) > 0) for n in aniso.shape]
        planes = [default_planes(n) or n for n in shape]   # a coarse level's few slices: interpolated between
        assert {axis: s["faces"] for axis, s in stacks.items()} == {"Z": planes[0], "Y": planes[1], "X": planes[2]}
        assert sum(not s["hidden"] for s in stacks.values()) == 1       # one stack faces the view
        assert out["transparent_max_bounces"] >= max(planes) + 8
        assert out["min_transparent_bounces"] >= max(planes) + 8


def test_each_refinement_halves_the_voxels_and_loads_the_store_level(bpy_case, aniso) -> None:
    out = bpy_case("volume_levels", store=aniso.url)
    levels = out["levels"]
    assert [item["level"] for item in levels] == list(range(aniso.levels, -1, -1))
    dz, dy, dx = aniso.spacing
    files = set()
    for item in levels:
        k = item["level"]
        (grid,) = item["grids"]
        # x, y and z voxel sizes differ (1, 1.5, 2 mm): a swap of axes or spacings shows here
        assert grid["voxel_xyz"] == pytest.approx([dx * 2 ** k, dy * 2 ** k, dz * 2 ** k])
        assert grid["offset_xyz"] == pytest.approx([(2 ** k - 1) / 2 * s for s in (dx, dy, dz)])
        assert item["max_abs"] == 0.0          # the grid holds exactly the store's level
        assert item["covered_once"]
        files.add(grid["file"])
        # the children sit at -centre: the root's origin is the volume's centre
        low, high = volume_box_xyz(aniso.shape, aniso.spacing)
        assert grid["location"] == pytest.approx(list(-(low + high) / 2))
        # Blender's own bounds of the grid lie inside the level's box (x, y, z order)
        lo_box, hi_box = level_box_xyz(item["shape"], aniso.spacing, k)
        box = np.array(item["bound_box"])
        leaf = 8 * 2 ** k * np.array([dx, dy, dz])   # Blender bounds grids by whole 8^3 leaves
        assert np.all(box.min(axis=0) >= lo_box - 1e-6)
        assert np.all(box.max(axis=0) <= hi_box + leaf)
    assert len(files) == len(levels)   # a new file name for every level


def test_a_store_over_http_streams_the_same_levels(bpy_case, aniso) -> None:
    from haarvol.store.serve import serve_in_thread

    server, url = serve_in_thread(aniso.url)
    try:
        out = bpy_case("volume_levels", store=url)
    finally:
        server.shutdown()
    assert [item["level"] for item in out["levels"]] == list(range(aniso.levels, -1, -1))
    assert all(item["max_abs"] == 0.0 for item in out["levels"])


def test_bricks_split_long_axes_and_line_up(bpy_case, aniso) -> None:
    out = bpy_case("volume_levels", store=aniso.url, max_axis=16)
    finest = out["levels"][-1]
    assert finest["level"] == 0
    # 20 x 28 x 36 with at most 16 per axis: 2 x 2 x 3 bricks
    assert finest["bricks"] == 12
    assert all(max(shape) <= 16 for shape in finest["brick_shapes"])
    assert finest["covered_once"] and finest["max_abs"] == 0.0
    # every brick has the same transform, so they line up exactly
    grids = finest["grids"]
    assert all(g["voxel_xyz"] == grids[0]["voxel_xyz"] and g["offset_xyz"] == grids[0]["offset_xyz"]
               and g["location"] == grids[0]["location"] for g in grids)
    coarse = out["levels"][0]
    assert coarse["bricks"] == 1 and coarse["covered_once"]


def test_each_refinement_updates_the_plane_images(bpy_case, aniso) -> None:
    out = bpy_case("planes_levels", store=aniso.url)
    levels = out["levels"]
    assert [item["level"] for item in levels] == list(range(aniso.levels, -1, -1))
    for item in levels:
        for axis, stack in item["stacks"].items():
            assert stack["max_abs"] == 0.0, (item["level"], axis)       # pixels are the level's slices
            assert stack["changed"], (item["level"], axis)
            assert stack["faces"] == stack["planes_expected"]
            assert stack["axis_positions"] == pytest.approx(stack["positions_expected"])
            assert stack["step"] == pytest.approx(stack["step_expected"])
        # the x stack's quads span y and z, the z stack's x and y: extents in x, y, z order
        low, high = level_box_xyz([n if n else 1 for n in _level_shape(aniso.shape, item["level"])],
                                  aniso.spacing, item["level"])
        extent_z = np.array(item["stacks"]["Z"]["extent_xyz"])
        assert extent_z[0][:2] == pytest.approx(low[:2]) and extent_z[1][:2] == pytest.approx(high[:2])
        extent_x = np.array(item["stacks"]["X"]["extent_xyz"])
        assert extent_x[0][1:] == pytest.approx(low[1:]) and extent_x[1][1:] == pytest.approx(high[1:])
        assert item["bounces"] >= max(s["faces"] for s in item["stacks"].values()) + 8


def _level_shape(shape, level):
    return [-(-n // (1 << level)) for n in shape]


@pytest.mark.parametrize("target", ["VOLUME", "PLANES"])
def test_renders_are_not_empty_and_their_error_falls_level_by_level(bpy_case, colin, target) -> None:
    out = bpy_case("render_levels", store=colin.url, target=target)
    levels = out["levels"]
    assert levels == list(range(colin.levels, -1, -1))
    for k in levels:
        assert out["lit_fraction"][str(k)] > 0.15, out["lit_fraction"]    # the head fills the frame
        assert 0.05 < out["mean"][str(k)] < 0.6, out["mean"]
    errors = [out["rmse"][str(k)] for k in levels]
    assert errors[-1] == 0.0
    assert all(a > b for a, b in zip(errors, errors[1:])), errors


@pytest.mark.parametrize("target,during_commit", [("VOLUME", False), ("PLANES", False), ("PLANES", True)])
def test_cancel_midway_leaves_a_consistent_scene(bpy_case, aniso, target, during_commit) -> None:
    out = bpy_case("cancel", store=aniso.url, target=target, during_commit=during_commit)
    assert out["state_before"] == "refining" and out["state"] == "cancelled"
    assert out["shown"] == out["session_level"]
    # cancelled while level 0 was being reconstructed, or with its scene update next: level 1 stays
    assert out["shown"] == aniso.levels - 1
    assert out["committing_between_ticks"] == 0   # a level's scene update never spans two timer calls
    assert out["timer"] is False                  # nothing runs: no timer left
    if target == "VOLUME":
        assert out["max_abs"] == 0.0       # the files shown are the level the root says
    else:
        assert out["stack_levels"] == [out["shown"]]   # no stack left at another level
    assert out["after"] == 0


@pytest.mark.parametrize("target", ["VOLUME", "PLANES"])
def test_a_saved_blend_reopens_and_goes_on_refining(bpy_case, aniso, target) -> None:
    out = bpy_case("save_reopen", store=aniso.url, target=target)
    for key in ("haarvol_source", "haarvol_level", "haarvol_roi", "haarvol_preset", "haarvol_window",
                "haarvol_target", "haarvol_store"):
        assert out["after"][key] == out["before"][key], key
    assert out["after"]["haarvol_preset"] == "CT"
    assert out["level"] == aniso.levels - 1
    assert out["after"]["haarvol_cache"] != out["before"]["haarvol_cache"]   # moved beside the .blend
    if target == "VOLUME":
        assert out["reopened_max_abs"] == 0.0
        assert out["file_beside_blend"]
        assert out["continued_max_abs"] == 0.0
    else:
        assert out["images_exist"] and all(f.endswith(".exr") for f in out["image_files"])
        assert out["images_max_abs"] == 0.0         # the EXR files give back the level exactly
    assert out["continued"] == ["FINISHED"]
    assert out["level_after"] == aniso.levels - 2


def test_errors_are_reported_and_keep_the_scene(bpy_case, aniso) -> None:
    out = bpy_case("errors", store=aniso.url)
    assert "no such file" in out["missing"]
    assert "no HaarVol volume" in out["no_root"]
    assert out["damaged"] > 0
    assert out["shown_before"] == 1 and out["shown_after"] == 1
    assert "checksum" in out["corrupt"] or "corrupt" in out["corrupt"], out["corrupt"]
    assert out["root_error"] and out["root_error"] in out["corrupt"]
    assert out["session_state"] == "failed" and out["timer_state"] == "failed"
    assert out["grid_loads"]
    assert out["timer_registered"]
    assert out["timer_answers"][-1] and not any(out["timer_answers"][:-1])


def test_automatic_level_follows_the_view_within_the_budget(bpy_case, colin) -> None:
    out = bpy_case("auto_level", store=colin.url)
    assert out["level_near"] < out["level_far"] <= out["levels"]
    assert out["after_far"] == out["level_far"]           # never finer than the view resolves
    assert out["no_more_when_not_closer"]
    assert out["started_when_closer"]
    assert out["after_near"] == out["level_near"]
    assert out["budget_level"] > 0 and "budget" in out["budget_warning"]


def test_the_stack_facing_the_view_is_shown(bpy_case, aniso) -> None:
    out = bpy_case("facing", store=aniso.url)
    assert out["from_x"] == {"axis": 2, "shown": ["X"]}
    assert out["from_y"] == {"axis": 1, "shown": ["Y"]}
    assert out["from_z"] == {"axis": 0, "shown": ["Z"]}
    assert out["az_30"]["axis"] == 2
    assert out["rotated"] == 1
    assert out["render_pre"] == 0


def test_clear_cache_keeps_the_files_in_use(bpy_case, aniso) -> None:
    out = bpy_case("clear_cache", store=aniso.url, _console=True)
    # the preview's file went when level 1 replaced it; a file no open scene uses is left
    assert len(out["before"]) == 2 and set(out["in_use"]) < set(out["before"])
    assert out["after"] == out["in_use"]
    assert out["after_all"] == []
    # the report says what went: how much, and the entries by name
    assert "removed 1 cache entries, 2.0 MB; levels/left_by_another_scene_0003.vdb  2.00 MB" in out["_stdout"]


def test_store_levels_match_what_the_cases_compare_against(aniso) -> None:
    # the cases compare with haarvol.open(...).read(level): that must be the exact data at level 0
    from haarvol.io import open_volume

    assert np.array_equal(haarvol.open(aniso.url).read(0), np.asarray(open_volume(aniso.source)[...]))
    assert math.isinf(haarvol.open(aniso.url).level_info(0).psnr)


def test_the_panel_draws_every_state(bpy_case, aniso) -> None:
    out = bpy_case("panel_draw", store=aniso.url)
    props = lambda log: [name for kind, name in log if kind == "prop"]  # noqa: E731
    operators = lambda log: [name for kind, name in log if kind == "operator"]  # noqa: E731
    labels = lambda log: " | ".join(name for kind, name in log if kind == "label")  # noqa: E731
    assert "Choose a store" in labels(out["empty"])
    assert "Emissive: needs no lights" in labels(out["empty"])     # lamps would change nothing
    for name in ("source", "target", "level_mode", "roi_object", "memory_budget_mib", "preset"):
        assert name in props(out["empty"])
    assert {"haarvol.load_preview", "haarvol.refine_one", "haarvol.refine_to_target", "haarvol.cancel",
            "haarvol.clear_cache"} <= set(operators(out["empty"]))
    # what the source is: shape (x, y, z), spacing, levels, bytes and error per level
    text = labels(out["with_source"])
    assert "36 x 28 x 20 voxels" in text and "spacing 1 x 1.5 x 2" in text and "2 levels" in text
    assert "L0: 36x28x20" in text and "PSNR exact" in text
    loaded = out["loaded"]
    assert {"stacks", "axis", "planes", "use_camera"} <= set(props(loaded))
    assert ["ramp", "color_ramp"] in loaded, out["debug"]        # the custom ramp is editable
    assert any(kind == "progress" and "level" in text and "MB" in text for kind, text in loaded)
    assert f"{out['root']}: level 2 of 2" in labels(loaded)
    assert any(kind == "progress" for kind, _ in out["status"])
    assert "no such file" in labels(out["missing"])


def test_the_region_object_limits_what_is_loaded_and_a_custom_ramp_stays(bpy_case, aniso) -> None:
    out = bpy_case("region_and_custom_ramp", store=aniso.url)
    # frame x 3..10 (dx 1), y 6..15 (dy 1.5), z 8..20 (dz 2) -> voxels x 3..11, y 4..11, z 4..11
    assert out["roi"] == [4, 11, 4, 11, 3, 11]
    assert out["level"] == 0 and out["lo"] == [4, 4, 3] and out["shape"] == [7, 7, 8]
    assert out["max_abs"] == 0.0
    assert out["ramp_kept"] == [0.2, 0.4, 0.6, 0.5]


def test_a_volume_file_is_encoded_in_a_thread_while_the_timer_runs(bpy_case, aniso) -> None:
    out = bpy_case("async_file", source=aniso.source)
    assert out["result"] == ["FINISHED"] and out["state"] == "done", out["error"]
    assert {"encoding", "refining"} <= set(out["states"]) and out["encode_thread"]
    assert out["encoded_into_cache"] and out["level"] == out["levels"]
    assert out["longest_slice"] < 1.0


def test_the_view_watcher_turns_plane_stacks(bpy_case, aniso) -> None:
    out = bpy_case("watch_views", store=aniso.url)
    assert out["interval"] == 0.25 and out["facing"] == 2 and out["shown"] == ["X"]


def test_a_target_registered_from_outside_streams_and_unregisters_cleanly(bpy_case, aniso) -> None:
    out = bpy_case("toy_target", store=aniso.url)
    assert out["kinds_before"] == ["VOLUME", "PLANES"]
    assert out["kinds_registered"] == ["VOLUME", "PLANES", "CUBE"]          # the panel's Target list
    assert out["setting_added"]
    refused = out["refused"]
    assert "'CUBE' is registered already" in refused["same kind"]
    assert "['planes'] are PlanesTarget's" in refused["a built-in's setting"]
    assert "['size']: the panel has settings" in refused["a panel setting"]
    assert "must be an identifier" in refused["not an identifier"]
    assert out["kinds_after_refusals"] == out["kinds_registered"]            # a refused target leaves no trace
    drawn = [name for kind, name in out["panel_settings"] if kind == "prop"]
    assert "cube_wire" in drawn and not {"stacks", "axis", "planes"} & set(drawn)
    levels = out["levels"]
    assert [item["level"] for item in levels] == list(range(aniso.levels, -1, -1))
    assert out["plans"] == [item["level"] for item in levels]
    for item in levels:
        k = item["level"]
        assert item["children"] == [["MESH", "cube"]] and item["wire"] == "WIRE"
        low, high = level_box_xyz(_level_shape(aniso.shape, k), aniso.spacing, k)
        assert item["box"][0] == pytest.approx(list(low)) and item["box"][1] == pytest.approx(list(high))
    assert out["state"] == "done"
    assert f"level 0 of {aniso.levels} (CUBE)" in " | ".join(name for kind, name in out["panel_loaded"]
                                                            if kind == "label")
    assert out["clear_cache"] == ["FINISHED"]
    assert out["kinds_after"] == ["VOLUME", "PLANES"] and not out["setting_after"]
    assert "enum \"CUBE\" not found" in out["unknown_after"]
    assert "cube_wire" not in [name for kind, name in out["panel_after"] if kind == "prop"]
    assert "no target of kind 'CUBE' is registered" in out["refine_after"]


def test_the_root_places_the_volume_in_world_millimetres(bpy_case, tmp_path) -> None:
    """One head stored neurologically and radiologically (the array flipped along x, the
    affine's x column negated): Blender shows its marker at the same world box, at its world
    position (Size 0: 1 mm = 0.001 m, superior along +Z) or fitted to Size 2 around the origin."""
    import nibabel as nib

    shape = (32, 40, 24)                                        # NIfTI (i, j, k): whole 8^3 leaves
    data = np.zeros(shape, np.uint8)
    data[20:28, 24:32, 16:24] = 200                            # right, anterior, superior
    data[20:22, 24:26, 8:12] = 100                             # and a smaller one below it
    neuro = np.array([[1.0, 0, 0, -32], [0, 1.0, 0, -45], [0, 0, 1.0, -11], [0, 0, 0, 1]])
    radio = neuro.copy()
    radio[:3, 3] = neuro[:3] @ [shape[0] - 1, 0, 0, 1]
    radio[:3, 0] *= -1
    stores = {}
    for name, array, affine in (("neuro", data, neuro), ("radio", data[::-1], radio)):
        image = nib.Nifti1Image(np.ascontiguousarray(array), affine)
        image.set_sform(affine, code=1)
        nib.save(image, str(tmp_path / f"{name}.nii"))
        haarvol.encode(tmp_path / f"{name}.nii", tmp_path / f"{name}.zarr", levels=1)
        stores[name] = str(tmp_path / f"{name}.zarr")
    out = bpy_case("world_placement", stores=stores)
    # the marker's voxel cells in world millimetres, and the whole 8^3 leaves Blender bounds a grid by
    cells = np.array([[19.5, 23.5, 7.5, 1.0], [27.5, 31.5, 23.5, 1.0]]) @ neuro.T
    for size in ("0", "2"):
        a, b = out[f"neuro {size}"], out[f"radio {size}"]
        assert a["level"] == b["level"] == 0
        np.testing.assert_allclose(a["low"], b["low"], atol=1e-6)
        np.testing.assert_allclose(a["high"], b["high"], atol=1e-6)
    world = out["neuro 0"]
    leaf = 0.008
    assert np.all(np.array(world["low"]) <= cells[0, :3] * 0.001 + 1e-6)
    assert np.all(np.array(world["high"]) >= cells[1, :3] * 0.001 - 1e-6)
    assert np.all(np.array(world["low"]) >= cells[0, :3] * 0.001 - leaf - 1e-6)
    assert np.all(np.array(world["high"]) <= cells[1, :3] * 0.001 + leaf + 1e-6)
    centre = (neuro @ [15.5, 19.5, 11.5, 1.0])[:3] * 0.001
    assert np.array(world["root"])[:3, 3] == pytest.approx(centre)   # the root sits at the volume's centre
    fitted = out["neuro 2"]            # Size 2: the longest side (40 mm) is 2 units, the centre at the origin
    for end in ("low", "high"):
        np.testing.assert_allclose(fitted[end], (np.array(world[end]) - centre) * (2.0 / 40 / 0.001), atol=1e-5)
    assert np.array(out["radio 2"]["root"])[0, 0] < 0 < np.array(out["neuro 2"]["root"])[0, 0]   # mirrored

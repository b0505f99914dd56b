"""The Blender side of the tests: each ``case_*`` runs in its own process with bpy.

    python tests/blender/bpy_cases.py CASE WORK_DIR '{"argument": ...}'

(``conftest.run_bpy`` does this with ``BLENDER_USER_RESOURCES`` set to a temporary
folder.) A case gets a clean factory scene with the add-on enabled from this checkout,
does its work and returns a dict of what it saw, written to ``WORK_DIR/result.json``;
the test asserts on it. Checks that need arrays are made here and returned as numbers.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

assert os.environ.get("BLENDER_USER_RESOURCES"), "set BLENDER_USER_RESOURCES before importing bpy"

import bpy  # noqa: E402
import numpy as np  # noqa: E402

# haarvol is imported inside the cases: the extension case must get it from the installed zip

ADDON = "blender_addon"


def fresh(enable: bool = True):
    """A factory scene (no objects) with the add-on enabled; the add-on's modules."""
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    if enable:
        addon_utils.enable(ADDON, default_set=True)
    import importlib

    return {name: importlib.import_module(f"{ADDON}.{name}")
            for name in ("session", "state", "props", "operators", "headless", "views", "follow", "targets.objects",
                         "targets.shading", "targets.registry", "targets.base", "targets.volume", "targets.planes",
                         "vdb_worker", "units")}


def load(m, source: str, target: str = "VOLUME", **settings) -> object:
    scene = bpy.context.scene
    scene.haarvol.target = target
    for key, value in settings.items():
        setattr(scene.haarvol, key, value)
    result = bpy.ops.haarvol.load_preview(source=source, mode="WAIT", new_object=True)
    assert result == {"FINISHED"}, result
    root = bpy.context.view_layer.objects.active
    assert m["props"].is_root(root)
    return root


def grid_of(obj) -> dict:
    vol = obj.data
    assert vol.grids.load(), vol.grids.error_message
    grid = vol.grids[0]
    matrix = np.array(grid.matrix_object)
    return {"name": grid.name, "voxel_xyz": [float(v) for v in np.linalg.norm(matrix[:3, :3], axis=0)],
            "offset_xyz": [float(v) for v in matrix[:3, 3]], "file": bpy.path.abspath(vol.filepath),
            "location": [float(v) for v in obj.location]}


def vdb_values(obj) -> tuple[np.ndarray, tuple]:
    """The values a volume object's grid shows: the grid holds ``max(value - air, 0)``, so
    the grid plus the object's air (float64: exact for integer levels), air itself where
    the level is at or below it."""
    from haarvol.io.exports.openvdb import read_vdb

    grid = read_vdb(grid_of(obj)["file"])["density"]
    return grid.data.astype(np.float64) + float(obj["haarvol_air"]), grid.lo


def above_air(expected: np.ndarray, obj) -> np.ndarray:
    """What :func:`vdb_values` gives for a level ``expected``: values at or below the air read as air."""
    return np.maximum(expected, float(obj["haarvol_air"]))


# --- cases ------------------------------------------------------------------------------


def case_register_twice(work: Path) -> dict:
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    import blender_addon

    def state() -> dict:
        draw_funcs = getattr(bpy.types.STATUSBAR_HT_header.draw, "_draw_funcs", [])
        try:
            bpy.ops.haarvol.load_preview.get_rna_type()
            operator = True
        except KeyError:
            operator = False
        return {"panel": hasattr(bpy.types, "HAARVOL_PT_main"), "operator": operator,
                "settings": hasattr(bpy.types.Scene, "haarvol"),
                "handlers": any(f.__name__ == "_save_pre" for f in bpy.app.handlers.save_pre),
                "status_bar": any(getattr(f, "__name__", "") == "draw_status" for f in draw_funcs),
                "watch_timer": bpy.app.timers.is_registered(blender_addon.follow.watch_views)}

    seen = []
    for _ in range(2):
        blender_addon.register()
        seen.append(("registered", state()))
        blender_addon.unregister()
        seen.append(("unregistered", state()))
    for _ in range(2):
        addon_utils.enable(ADDON, default_set=True)
        seen.append(("enabled", state()))
        addon_utils.disable(ADDON, default_set=True)
        seen.append(("disabled", state()))
    return {"seen": seen}


def case_build_objects(work: Path, store: str, target: str) -> dict:
    m = fresh()
    root = load(m, store, target)
    out = {"root": root.name, "type": root.type, "keys": sorted(root.keys()),
           "level": root["haarvol_level"], "levels": root["haarvol_levels"],
           "children": sorted((c.name, c.type, c.parent.name) for c in root.children)}
    if target == "PLANES":
        out["stacks"] = {c["haarvol_axis"]: {"faces": len(c.data.polygons), "materials": len(c.data.materials),
                                             "hidden": c.hide_render} for c in root.children}
        out["transparent_max_bounces"] = bpy.context.scene.cycles.transparent_max_bounces
        out["min_transparent_bounces"] = bpy.context.scene.cycles.min_transparent_bounces
    else:
        out["grid"] = grid_of(root.children[0])
        out["material"] = [mat.name for mat in root.children[0].data.materials]
    return out


def case_volume_levels(work: Path, store: str, max_axis: int = 2048) -> dict:
    import haarvol

    m = fresh()
    root = load(m, store, "VOLUME", max_grid_axis=max_axis)
    opened = haarvol.open(store)
    levels = []
    while True:
        level = int(root["haarvol_level"])
        expected = opened.read(level)
        objects = m["targets.objects"].children(root, "volume")
        grids = [grid_of(o) for o in objects]
        assembled = np.zeros(expected.shape, np.float64)
        covered = np.zeros(expected.shape, np.int32)
        for o in objects:
            data, lo = vdb_values(o)
            box = tuple(slice(a, a + n) for a, n in zip(lo, data.shape))
            assembled[box] += data
            covered[box] += 1
        levels.append({"level": level, "grids": grids, "bricks": len(objects),
                       "max_abs": float(np.abs(assembled - above_air(expected, objects[0])).max()),
                       "covered_once": bool(np.all(covered == 1)), "shape": list(expected.shape),
                       "brick_shapes": [list(vdb_values(o)[0].shape) for o in objects],
                       "bound_box": [[float(v) for v in c] for c in objects[0].bound_box]})
        if level == 0:
            break
        assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
        assert int(root["haarvol_level"]) == level - 1
    return {"levels": levels, "centre": list(root["haarvol_centre"]), "spacing": list(root["haarvol_spacing"])}


def case_planes_levels(work: Path, store: str) -> dict:
    import haarvol
    from haarvol.scene.limits import default_planes
    from haarvol.scene.stacks import atlas_pages, atlas_pixels, stack_layout

    m = fresh()
    root = load(m, store, "PLANES")
    opened = haarvol.open(store)
    out = []
    previous = {}
    while True:
        level = int(root["haarvol_level"])
        data = opened.read(level)
        stacks = {}
        for obj in m["targets.objects"].children(root, "planes"):
            axis = {"Z": 0, "Y": 1, "X": 2}[obj["haarvol_axis"]]
            layout = stack_layout(axis, data.shape, opened.spacing, level, planes=default_planes(data.shape[axis]))
            # the add-on's page side: at most PAGE_SIDE, so one stage unit is one bounded image
            pages = atlas_pages(len(layout.indices), data.shape[layout.u_axis], data.shape[layout.v_axis],
                                m["targets.planes"].page_side(data.shape[layout.u_axis], data.shape[layout.v_axis]))
            worst = 0.0
            changed = False
            for p, page in enumerate(pages):
                image = obj.data.materials[p].node_tree.nodes["Slices"].image
                pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
                image.pixels.foreach_get(pixels)
                want = atlas_pixels(data, layout, page)
                worst = max(worst, float(np.abs(pixels - want.ravel()).max()) if pixels.size == want.size else 1e9)
                key = (obj.name, p)
                changed = changed or key not in previous or previous[key].shape != pixels.shape or \
                    not np.array_equal(previous[key], pixels)
                previous[key] = pixels
            verts = np.array([v.co for v in obj.data.vertices])
            stacks[obj["haarvol_axis"]] = {
                "max_abs": worst, "changed": changed, "faces": len(obj.data.polygons),
                "planes_expected": len(layout.indices),
                "axis_positions": sorted({round(float(v), 6) for v in verts[:, 2 - axis]}),
                "positions_expected": [round(float(v), 6) for v in sorted(layout.positions)],
                "extent_xyz": [[float(v) for v in verts.min(axis=0)], [float(v) for v in verts.max(axis=0)]],
                "step": float(obj["haarvol_planes_step"]), "step_expected": float(layout.step)}
        out.append({"level": level, "stacks": stacks,
                    "bounces": bpy.context.scene.cycles.transparent_max_bounces})
        if level == 0:
            break
        assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
    return {"levels": out}


def case_render_levels(work: Path, store: str, target: str, size: int = 64, samples: int = 16) -> dict:
    m = fresh()
    headless = m["headless"]
    scene = bpy.context.scene
    root = load(m, store, target)
    headless.setup_render(scene, size=size, samples=samples)
    headless.frame_camera(scene, root)
    images = {}

    def shoot(level: int) -> None:
        images[level] = headless.render(scene, str(work / f"{target}_{level}.png"))

    shoot(int(root["haarvol_level"]))
    run = headless.stream(root, m["session"].Goal("level", 0), on_level=shoot)
    assert run.state == "done", (run.state, run.error)
    reference = images[0]
    return {"levels": sorted(images, reverse=True),
            "mean": {str(k): float(v.mean()) for k, v in images.items()},
            "lit_fraction": {str(k): float((v.max(axis=2) > 0.05).mean()) for k, v in images.items()},
            "rmse": {str(k): float(np.sqrt(np.mean((v - reference) ** 2))) for k, v in images.items()}}


def case_cancel(work: Path, store: str, target: str, during_commit: bool = False) -> dict:
    m = fresh()
    session = m["session"]
    root = load(m, store, target)
    levels = int(root["haarvol_levels"])
    assert bpy.ops.haarvol.refine_to_target(mode="TIMER") == {"FINISHED"}   # target level 0
    run = session.get(root.name)
    assert bpy.app.timers.is_registered(session.timer_tick)
    session.SLICE_SECONDS = 0.0   # one unit per timer call, so that a small store takes many
    ticks = committing_between_ticks = 0
    # drive the timer callback by hand (timers never fire in module mode) until the first level
    # below the preview is in, then into the next level, and cancel there (during_commit: when
    # level 0's scene update is the next unit; it never spans two timer calls)
    while not 0 <= run.level_shown <= levels - 1 and ticks < 10000:
        session.timer_tick()
        committing_between_ticks += run._committing
        ticks += 1
    for _ in range(10000):
        if during_commit and run._units and run._units[0].kind == "load":
            break
        if not during_commit and run.state == "refining" and run._units == [] and run.level_shown == levels - 1 \
                and run._seen is not None and run._seen.level == levels - 1 and ticks > 3:
            break
        session.timer_tick()
        committing_between_ticks += run._committing
        ticks += 1
    state_before = run.state
    assert bpy.ops.haarvol.cancel() == {"FINISHED"}
    shown = int(root["haarvol_level"])
    out = {"ticks": ticks, "state_before": state_before, "state": run.state, "shown": shown,
           "session_level": run.level_shown, "committing_between_ticks": committing_between_ticks,
           "slices": len(run.slices), "timer": bpy.app.timers.is_registered(session.timer_tick),
           **shown_against_store(m, root, store, target, shown)}
    # and it goes on from there
    assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
    out["after"] = int(root["haarvol_level"])
    return out


def shown_against_store(m, root, store: str, target: str, level: int, objects=None) -> dict:
    """What the objects show against the store's level: the largest difference of the
    volume grids, or the levels of the plane stacks (all one level, or half-updated)."""
    import haarvol

    if target == "VOLUME":
        expected = haarvol.open(store).read(level)
        worst = 0.0
        for obj in objects if objects is not None else m["targets.objects"].children(root, "volume"):
            data, lo = vdb_values(obj)
            box = tuple(slice(a, a + n) for a, n in zip(lo, data.shape))
            worst = max(worst, float(np.abs(above_air(expected[box], obj) - data).max()))
        return {"max_abs": worst}
    objects = objects if objects is not None else m["targets.objects"].children(root, "planes")
    return {"stack_levels": sorted({int(o["haarvol_level"]) for o in objects})}


def case_stream_faults(work: Path, store: str, target: str) -> dict:
    """A stream interrupted four ways while it refines (the timer driven by hand, one unit
    per call): cancelled, its object deleted, another .blend opened, the home file read.
    Each time: what was logged, the timer, the registry, what the objects show."""
    other = work / "other.blend"
    out = {}
    for fault in ("cancel", "delete", "open_mainfile", "read_homefile"):
        m = fresh()
        session = m["session"]
        if fault == "open_mainfile":
            bpy.ops.wm.save_as_mainfile(filepath=str(other))   # an empty scene to open later
        root = load(m, store, target)
        name, levels = root.name, int(root["haarvol_levels"])
        log = io.StringIO()
        with contextlib.redirect_stderr(log), contextlib.redirect_stdout(log):
            assert bpy.ops.haarvol.refine_to_target(mode="TIMER") == {"FINISHED"}
            run = session.get(name)
            session.SLICE_SECONDS = 0.0
            ticks = 0
            while not (run.level_shown == levels - 1 and run._units) and ticks < 10000:  # into level 0
                session.timer_tick()
                ticks += 1
            state_before, shown = run.state, int(root["haarvol_level"])
            parts = [o.name for o in m["targets.objects"].children(root)]
            if fault == "cancel":
                assert bpy.ops.haarvol.cancel() == {"FINISHED"}
            elif fault == "delete":
                bpy.data.objects.remove(root, do_unlink=True)
            elif fault == "open_mainfile":
                bpy.ops.wm.open_mainfile(filepath=str(other))
            else:
                bpy.ops.wm.read_homefile(use_empty=True)
            for _ in range(3):     # a timer Blender still held would fire again: harmless
                session.timer_tick()
        left = bpy.data.objects.get(name)
        seen = {"ticks": ticks, "state_before": state_before, "state": run.state, "warning": run.warning,
                "shown_before": shown, "log": log.getvalue(), "timer": bpy.app.timers.is_registered(session.timer_tick),
                "running": len(session.running()), "registry": sorted(m["state"].STATE.sessions),
                "object_left": left is not None, "parts_left": [p for p in parts if p in bpy.data.objects]}
        if fault == "cancel":
            seen.update(shown_after=int(left["haarvol_level"]), **shown_against_store(m, left, store, target, shown))
        elif fault == "delete":   # the parts stay (unparented), showing the level they showed, whole
            seen.update(shown_against_store(m, None, store, target, shown,
                                            [bpy.data.objects[p] for p in parts if p in bpy.data.objects]))
        else:                     # the new file streams as usual
            again = load(m, store, target)
            assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
            seen.update(reloaded_level=int(again["haarvol_level"]))
        out[fault] = seen
    return out


def case_save_reopen(work: Path, store: str, target: str) -> dict:
    import haarvol

    m = fresh()
    root = load(m, store, target, preset="CT")
    assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
    name = root.name
    before = {k: (root[k].to_list() if hasattr(root[k], "to_list") else root[k]) for k in root.keys()}
    blend = work / "scene.blend"
    assert bpy.ops.wm.save_as_mainfile(filepath=str(blend)) == {"FINISHED"}
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    root = bpy.data.objects[name]
    after = {k: (root[k].to_list() if hasattr(root[k], "to_list") else root[k]) for k in root.keys()}
    opened = haarvol.open(store)
    level = int(root["haarvol_level"])
    out = {"before": before, "after": after, "level": level}
    if target == "VOLUME":
        obj = m["targets.objects"].children(root, "volume")[0]
        g = grid_of(obj)
        data, _ = vdb_values(obj)
        out["reopened_max_abs"] = float(np.abs(data - above_air(opened.read(level), obj)).max())
        out["file_beside_blend"] = os.path.commonpath([g["file"], str(work)]) == str(work)
    else:
        from haarvol.scene.limits import default_planes
        from haarvol.scene.stacks import atlas_pages, atlas_pixels, stack_layout

        data = opened.read(level)
        worst = 0.0
        files = []
        for obj in m["targets.objects"].children(root, "planes"):
            axis = {"Z": 0, "Y": 1, "X": 2}[obj["haarvol_axis"]]
            layout = stack_layout(axis, data.shape, opened.spacing, level, planes=default_planes(data.shape[axis]))
            (page,) = atlas_pages(len(layout.indices), data.shape[layout.u_axis], data.shape[layout.v_axis])
            image = obj.data.materials[0].node_tree.nodes["Slices"].image
            files.append(bpy.path.abspath(image.filepath))
            pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
            image.pixels.foreach_get(pixels)
            want = atlas_pixels(data, layout, page)
            worst = max(worst, float(np.abs(pixels - want.ravel()).max()) if pixels.size == want.size else 1e9)
        out["image_files"] = files
        out["images_exist"] = all(os.path.isfile(f) for f in files)
        out["images_max_abs"] = worst
    result = bpy.ops.haarvol.refine_one(mode="WAIT")
    out["continued"] = sorted(result)
    out["level_after"] = int(root["haarvol_level"])
    if target == "VOLUME":
        obj = m["targets.objects"].children(root, "volume")[0]
        data, _ = vdb_values(obj)
        out["continued_max_abs"] = float(np.abs(data - above_air(opened.read(out["level_after"]), obj)).max())
    return out


def case_install_zip(work: Path, zip_path: str, store: str, fresh_process: bool = False,
                     target: str = "VOLUME") -> dict:
    import addon_utils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    if fresh_process:
        addon_utils.enable("bl_ext.user_default.haarvol", default_set=True)
    else:
        result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                          enable_on_install=True)
        assert result == {"FINISHED"}, result
    module = sys.modules.get("bl_ext.user_default.haarvol")
    out = {"module": getattr(module, "__name__", None),
           "module_file": getattr(module, "__file__", None),
           "haarvol_file": sys.modules["haarvol"].__file__ if "haarvol" in sys.modules else None,
           "enabled": "bl_ext.user_default.haarvol" in bpy.context.preferences.addons.keys(),
           "panel": hasattr(bpy.types, "HAARVOL_PT_main"),
           "panel_module": getattr(getattr(bpy.types, "HAARVOL_PT_main", None), "__module__", None),
           "blender_addon_loaded": "blender_addon" in sys.modules}
    ops = []
    for name in ("load_preview", "refine_one", "refine_to_target", "cancel", "clear_cache", "inspect"):
        try:
            getattr(bpy.ops.haarvol, name).get_rna_type()
            ops.append(name)
        except KeyError:
            pass
    out["operators"] = ops
    bpy.context.scene.haarvol.target = target
    out["load"] = sorted(bpy.ops.haarvol.load_preview(source=store, mode="WAIT", new_object=True))
    root = bpy.context.view_layer.objects.active
    out["level"] = int(root["haarvol_level"])
    out["children"] = [c.type for c in root.children]
    return out


def case_errors(work: Path, store: str) -> dict:
    import shutil

    m = fresh()
    out = {}
    try:
        bpy.ops.haarvol.load_preview(source=str(work / "no_such_volume.nii"), mode="WAIT")
        out["missing"] = "no error"
    except RuntimeError as exc:
        out["missing"] = str(exc)
    try:
        bpy.ops.haarvol.refine_one(mode="WAIT")
        out["no_root"] = "no error"
    except RuntimeError as exc:
        out["no_root"] = str(exc)
    # a store whose finest detail chunks are corrupt: the preview loads, level 0 fails
    broken = work / "broken.zarr"
    shutil.copytree(store, broken)
    damaged = 0
    for chunk in (broken / "levels" / "1").rglob("*"):
        if chunk.is_file() and chunk.name != "zarr.json":
            raw = bytearray(chunk.read_bytes())
            raw[len(raw) // 2] ^= 0xFF
            chunk.write_bytes(bytes(raw))
            damaged += 1
    out["damaged"] = damaged
    root = load(m, str(broken), "VOLUME")
    levels = int(root["haarvol_levels"])
    for _ in range(levels - 1):
        bpy.ops.haarvol.refine_one(mode="WAIT")
    out["shown_before"] = int(root["haarvol_level"])
    try:
        bpy.ops.haarvol.refine_one(mode="WAIT")
        out["corrupt"] = "no error"
    except RuntimeError as exc:
        out["corrupt"] = str(exc)
    out["shown_after"] = int(root["haarvol_level"])
    out["root_error"] = root.get("haarvol_error", "")
    run = m["session"].get(root.name)
    out["session_state"] = run.state
    out["grid_loads"] = bool(root.children[0].data.grids.load())
    # through the timer the error ends the session and stays on the root for the panel
    bpy.ops.haarvol.refine_one(mode="TIMER")
    out["timer_registered"] = bpy.app.timers.is_registered(m["session"].timer_tick)
    answers = []
    for _ in range(1000):
        answers.append(m["session"].timer_tick())
        if answers[-1] is None:    # the callback asks Blender to stop calling it
            break
    out["timer_state"] = m["session"].get(root.name).state
    out["timer_answers"] = [a is None for a in answers]
    return out


def case_auto_level(work: Path, store: str) -> dict:
    import math

    m = fresh()
    views, follow, headless = m["views"], m["follow"], m["headless"]
    scene = bpy.context.scene
    root = load(m, store, "VOLUME")
    camera = headless.frame_camera(scene, root, azimuth=30, elevation=20)
    scene.render.resolution_x = scene.render.resolution_y = 64
    far = views.view_params(bpy.context, True)
    level_far = views.view_level(root, far)
    # closer and a bigger image: finer
    scene.render.resolution_x = scene.render.resolution_y = 2048
    camera.location = camera.location * 0.5
    bpy.context.view_layer.update()
    near = views.view_params(bpy.context, True)
    level_near = views.view_level(root, near)
    scene.haarvol.level_mode = "AUTO"
    scene.haarvol.use_camera = True
    scene.render.resolution_x = scene.render.resolution_y = 64
    camera.location = camera.location * 2.0
    bpy.context.view_layer.update()
    assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
    after_far = int(root["haarvol_level"])
    no_more = follow.auto_refine(bpy.context, root, views.view_params(bpy.context, True), use_timer=False)
    # zooming in starts a refinement (the persistent timer's job in the UI)
    scene.render.resolution_x = scene.render.resolution_y = 2048
    camera.location = camera.location * 0.5
    bpy.context.view_layer.update()
    started = follow.auto_refine(bpy.context, root, views.view_params(bpy.context, True), use_timer=False)
    if started is not None:
        m["session"].run(started)
    after_near = int(root["haarvol_level"])
    # a tiny budget keeps the level coarse, with a warning
    scene.haarvol.memory_budget_mib = 16
    root2 = load(m, store, "VOLUME")
    run = m["session"].start(root2, m["session"].Goal("level", 0), budget=2000, use_timer=False)
    m["session"].run(run)
    return {"level_far": level_far, "level_near": level_near, "after_far": after_far,
            "no_more_when_not_closer": no_more is None, "started_when_closer": started is not None,
            "after_near": after_near, "budget_level": int(root2["haarvol_level"]), "budget_warning": run.warning,
            "levels": int(root["haarvol_levels"]), "camera_angle": math.degrees(camera.data.angle)}


def case_facing(work: Path, store: str) -> dict:
    import math

    m = fresh()
    headless, planes = m["headless"], m["targets.planes"]
    scene = bpy.context.scene
    root = load(m, store, "PLANES")
    out = {}
    for label, az, el in (("from_x", 0.0, 0.0), ("from_y", 90.0, 0.0), ("from_z", 0.0, 89.0), ("az_30", 30.0, 10.0)):
        headless.frame_camera(scene, root, azimuth=az, elevation=el)
        bpy.context.view_layer.update()
        axis = planes.set_facing(root, m["views"].camera_forward(scene))
        stacks = m["targets.objects"].children(root, "planes")
        out[label] = {"axis": axis, "shown": sorted(o["haarvol_axis"] for o in stacks if not o.hide_render)}
    # the root turned 90 degrees about z: a camera on world x looks along the volume's y
    root.rotation_euler = (0.0, 0.0, math.radians(90.0))
    bpy.context.view_layer.update()
    headless.frame_camera(scene, root, azimuth=0.0, elevation=0.0)
    bpy.context.view_layer.update()
    out["rotated"] = planes.set_facing(root, m["views"].camera_forward(scene))
    # render_pre does the same switch before a final render
    root.rotation_euler = (0.0, 0.0, 0.0)
    headless.frame_camera(scene, root, azimuth=0.0, elevation=89.0)
    bpy.context.view_layer.update()
    handler = next(f for f in bpy.app.handlers.render_pre if f.__name__ == "_render_pre")
    handler(scene)
    out["render_pre"] = int(root["haarvol_facing"])
    return out


def case_clear_cache(work: Path, store: str) -> dict:
    fresh()
    cache = work / "cache"
    scene = bpy.context.scene
    scene.haarvol.target = "VOLUME"
    assert bpy.ops.haarvol.load_preview(source=store, mode="WAIT", cache_dir=str(cache)) == {"FINISHED"}
    root = bpy.context.view_layer.objects.active
    bpy.ops.haarvol.refine_one(mode="WAIT")
    (cache / "levels" / "left_by_another_scene_0003.vdb").write_bytes(bytes(2_000_000))
    files_before = sorted(p.name for p in (cache / "levels").iterdir())
    in_use = [os.path.basename(bpy.path.abspath(c.data.filepath)) for c in root.children]
    assert bpy.ops.haarvol.clear_cache() == {"FINISHED"}
    files_after = sorted(p.name for p in (cache / "levels").iterdir())
    assert bpy.ops.haarvol.clear_cache(keep_in_use=False) == {"FINISHED"}
    files_all = sorted(p.name for p in (cache / "levels").iterdir())
    return {"before": files_before, "after": files_after, "in_use": in_use, "after_all": files_all}


def case_open_blend(work: Path, blend: str) -> dict:
    fresh()
    bpy.ops.wm.open_mainfile(filepath=blend)
    roots = [o for o in bpy.data.objects if "haarvol_source" in o.keys()]
    out = {"roots": {}}
    for root in roots:
        kids = list(root.children)
        loaded = [c.data.grids.load() for c in kids if c.type == "VOLUME"]
        images = []
        for c in kids:
            if c.type == "MESH":
                for mat in c.data.materials:
                    image = mat.node_tree.nodes["Slices"].image
                    images.append(bool(image.filepath) and os.path.isfile(bpy.path.abspath(image.filepath)))
        out["roots"][root.name] = {"target": root["haarvol_target"], "level": int(root["haarvol_level"]),
                                   "children": len(kids), "grids_loaded": loaded, "images_on_disk": images}
    out["camera"] = bpy.context.scene.camera is not None
    return out


class RecordingLayout:
    """Stands in for ``UILayout`` (draw() never runs headless): records what a panel draws
    and checks that every property and operator it names exists."""

    def __init__(self, log: list) -> None:
        self.log = log

    def _sub(self, *args, **kwargs):
        return RecordingLayout(self.log)

    box = column = row = split = _sub

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, f"no property {name!r} on {data}"
        self.log.append(("prop", name))

    def label(self, text="", **kwargs):
        self.log.append(("label", text))

    def operator(self, idname, **kwargs):
        module, name = idname.split(".")
        getattr(getattr(bpy.ops, module), name).get_rna_type()   # KeyError if it does not exist
        self.log.append(("operator", idname))

    def progress(self, factor=0.0, type="BAR", text=""):
        assert 0.0 <= factor <= 1.0
        self.log.append(("progress", text))

    def template_color_ramp(self, data, name, **kwargs):
        assert name in data.bl_rna.properties
        self.log.append(("ramp", name))


def draw_panel() -> list:
    """What the add-on's panel draws now, as a RecordingLayout log."""
    log = []
    fake = type("FakePanel", (), {})()
    fake.layout = RecordingLayout(log)
    sys.modules[f"{ADDON}.panel"].HAARVOL_PT_main.draw(fake, bpy.context)
    return log


def case_panel_draw(work: Path, store: str) -> dict:
    m = fresh()
    panel_module = sys.modules[f"{ADDON}.panel"]
    scene = bpy.context.scene
    draw = draw_panel

    empty = draw()
    scene.haarvol.source = store          # the update callback inspects the source
    with_source = draw()
    scene.haarvol.target = "PLANES"
    scene.haarvol.stacks = "ONE"
    scene.haarvol.preset = "CUSTOM"
    scene.haarvol.level_mode = "AUTO"
    root = load(m, store, "PLANES", preset="CUSTOM")
    bpy.ops.haarvol.refine_one(mode="TIMER")
    m["session"].SLICE_SECONDS = 0.0
    m["session"].timer_tick()
    loaded = draw()
    debug = {"active": getattr(bpy.context.active_object, "name", None),
             "ramp": m["targets.shading"].ramp_node(root) is not None, "preset": scene.haarvol.preset}
    status = []
    fake = type("FakeHeader", (), {})()
    fake.layout = RecordingLayout(status)
    panel_module.draw_status(fake, bpy.context)
    scene.haarvol.source = str(work / "missing.nii")
    missing = draw()
    return {"empty": empty, "with_source": with_source, "loaded": loaded, "status": status, "missing": missing,
            "root": root.name, "debug": debug}


def case_region_and_custom_ramp(work: Path, store: str) -> dict:
    import haarvol

    m = fresh()
    scene = bpy.context.scene
    # a cube over part of the volume, placed in world space after the preview set the frame up
    root = load(m, store, "VOLUME", preset="CUSTOM")
    frame = np.array(m["targets.objects"].frame_to_world(root))
    bpy.ops.mesh.primitive_cube_add(size=1.0)
    cube = bpy.context.active_object
    # the cube covers frame x 3..10, y 6..15, z 8..20 (spacing units)
    low, high = np.array([3.0, 6.0, 8.0]), np.array([10.0, 15.0, 20.0])
    from mathutils import Matrix

    cube.matrix_world = Matrix(frame) @ Matrix.LocRotScale((low + high) / 2, None, high - low)
    bpy.context.view_layer.update()
    scene.haarvol.roi_object = cube
    ramp = m["targets.shading"].ramp_node(root).color_ramp
    ramp.elements[-1].color = (0.2, 0.4, 0.6, 0.5)      # the user's edit
    bpy.context.view_layer.objects.active = root
    assert bpy.ops.haarvol.load_preview(source=store, mode="WAIT") == {"FINISHED"}   # the same root, the region
    assert bpy.context.view_layer.objects.active == root
    roi = list(root["haarvol_roi"])
    assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
    opened = haarvol.open(store)
    region = [(roi[0], roi[1]), (roi[2], roi[3]), (roi[4], roi[5])]
    obj = m["targets.objects"].children(root, "volume")[0]
    data, lo = vdb_values(obj)
    expected = above_air(opened.read(0, roi=region), obj)
    last = m["targets.shading"].ramp_node(root).color_ramp.elements[-1]
    return {"roi": roi, "level": int(root["haarvol_level"]), "lo": list(lo), "shape": list(data.shape),
            "max_abs": float(np.abs(data - expected).max()) if data.shape == expected.shape else -1.0,
            "ramp_kept": [round(v, 4) for v in last.color]}


def case_async_file(work: Path, source: str) -> dict:
    m = fresh()
    session = m["session"]
    scene = bpy.context.scene
    scene.haarvol.target = "VOLUME"
    result = bpy.ops.haarvol.load_preview(source=source, mode="TIMER", cache_dir=str(work / "cache"))
    root = bpy.context.view_layer.objects.active
    run = session.get(root.name)
    session.SLICE_SECONDS = 0.0      # one unit per call: every phase shows
    states = []
    for _ in range(20000):
        states.append(run.state)
        if session.timer_tick() is None:
            break
    return {"result": sorted(result), "states": sorted(set(states)), "state": run.state, "error": run.error,
            "level": int(root["haarvol_level"]), "levels": int(root["haarvol_levels"]),
            "store": root["haarvol_store"], "encoded_into_cache": str(work / "cache") in root["haarvol_store"],
            "encode_thread": run._encode_thread is not None, "longest_slice": max(run.slices)}


def case_world_placement(work: Path, stores: dict) -> dict:
    """Each store loaded at Size 0 (world millimetres) and at Size 2 (fit), refined to full
    resolution: the root's matrix and the volume object's world bounding box."""
    from mathutils import Vector

    m = fresh()
    objects = m["targets.objects"]
    out = {}
    for name, store in stores.items():
        for size in (0.0, 2.0):
            root = load(m, store, "VOLUME", size=size)
            assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
            bpy.context.view_layer.update()
            (volume,) = objects.children(root, "volume")
            corners = np.array([list(volume.matrix_world @ Vector(c)) for c in volume.bound_box])
            out[f"{name} {size:g}"] = {"level": int(root["haarvol_level"]),
                                       "root": [list(r) for r in root.matrix_world],
                                       "low": corners.min(axis=0).tolist(), "high": corners.max(axis=0).tolist()}
    return out


def case_watch_views(work: Path, store: str) -> dict:
    m = fresh()
    headless = m["headless"]
    scene = bpy.context.scene
    root = load(m, store, "PLANES")
    headless.frame_camera(scene, root, azimuth=0.0, elevation=0.0)
    bpy.context.view_layer.update()
    interval = m["follow"].watch_views()           # no 3D view here: it falls back to the camera
    return {"interval": interval, "facing": int(root["haarvol_facing"]),
            "shown": sorted(o["haarvol_axis"] for o in m["targets.objects"].children(root, "planes")
                            if not o.hide_viewport)}


def case_toy_target(work: Path, store: str) -> dict:
    """A target defined here, outside the add-on, and added through the registry only: each
    level is one mesh cube spanning the level's box. It streams, the panel lists and
    draws it, and unregistering it leaves the add-on as it was."""
    from bpy.props import BoolProperty
    from mathutils import Vector

    from haarvol.errors import InvalidInputError
    from haarvol.scene.frames import level_box_xyz

    m = fresh()
    base, registry, objects, props = m["targets.base"], m["targets.registry"], m["targets.objects"], m["props"]
    scene = bpy.context.scene
    plans = []

    class CubeTarget(base.Target):
        kind = "CUBE"
        label = "Box"
        description = "The level's box as one mesh cube"
        properties = {"cube_wire": BoolProperty(name="Wire", default=False)}

        def level_bytes(self, root, block_shape) -> int:
            return 8 * 3 * 4                      # eight float vertices, whatever the level

        def plan(self, root, store, result):
            box = []

            def measure() -> None:                # no Blender data: may run in a worker thread
                box.extend(level_box_xyz(result.data.shape[:3], store.spacing, result.level, result.lo))

            def commit() -> None:
                obj = next(iter(objects.children(root, "cube")), None)
                if obj is None:
                    mesh = bpy.data.meshes.new(f"{root.name}.cube")
                    corners = [(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)]
                    mesh.from_pydata(corners, [], [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6),
                                                   (0, 2, 6, 4), (1, 3, 7, 5)])
                    obj = bpy.data.objects.new(f"{root.name}.cube", mesh)
                    objects.attach(root, obj, "cube")
                low, high = box
                obj.location = Vector(low) - objects.centre(root)
                obj.scale = tuple(high - low)
                obj.display_type = "WIRE" if props.setting(root, "cube_wire") else "SOLID"

            plans.append(result.level)
            return base.LevelPlan(prepare=[measure], commit=[commit])

        def files_in_use(self, root) -> set:
            return set()

    def kinds() -> list:
        return [item[0] for item in props.target_items(scene.haarvol, bpy.context)]

    def cube_box(root) -> list:
        """The cube's corners in the volume's frame (x, y, z)."""
        (cube,) = objects.children(root, "cube")
        bpy.context.view_layer.update()
        to_frame = np.linalg.inv(np.array(objects.frame_to_world(root)))
        corners = np.array([(to_frame @ np.array([*(cube.matrix_world @ Vector(c)), 1.0]))[:3]
                            for c in cube.bound_box])
        return [[float(v) for v in corners.min(axis=0)], [float(v) for v in corners.max(axis=0)]]

    out = {"kinds_before": kinds()}
    assert registry.register_target(CubeTarget) is CubeTarget
    out["kinds_registered"] = kinds()
    out["setting_added"] = "cube_wire" in scene.haarvol.bl_rna.properties
    refused = {}
    for name, attributes in (("same kind", {"kind": "CUBE"}), ("a built-in's setting", {"kind": "C2", "properties": {
            "planes": BoolProperty()}}), ("a panel setting", {"kind": "C3", "properties": {"size": BoolProperty()}}),
            ("not an identifier", {"kind": "two words"})):
        try:
            registry.register_target(type("Other", (CubeTarget,), attributes))
            refused[name] = "registered"
        except InvalidInputError as exc:
            refused[name] = str(exc)
    out["refused"] = refused
    out["kinds_after_refusals"] = kinds()
    scene.haarvol.target = "CUBE"
    scene.haarvol.cube_wire = True
    out["panel_settings"] = draw_panel()
    root = load(m, store, "CUBE")
    levels = []

    def seen() -> None:
        levels.append({"level": int(root["haarvol_level"]), "box": cube_box(root),
                       "children": sorted([c.type, c["haarvol_part"]] for c in root.children),
                       "wire": objects.children(root, "cube")[0].display_type})

    seen()
    assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
    seen()
    # through the timer, as in the UI: the prepare unit runs in a worker thread
    assert bpy.ops.haarvol.refine_to_target(mode="TIMER") == {"FINISHED"}
    while m["session"].timer_tick() is not None:
        pass
    seen()
    out["levels"] = levels
    out["plans"] = plans
    out["state"] = m["session"].get(root.name).state
    out["panel_loaded"] = draw_panel()
    out["clear_cache"] = sorted(bpy.ops.haarvol.clear_cache())
    scene.haarvol.target = "VOLUME"
    registry.unregister_target(CubeTarget)
    out["kinds_after"] = kinds()
    out["setting_after"] = "cube_wire" in scene.haarvol.bl_rna.properties
    try:
        scene.haarvol.target = "CUBE"
        out["unknown_after"] = "accepted"
    except TypeError as exc:
        out["unknown_after"] = str(exc)
    out["panel_after"] = draw_panel()               # the root of the unregistered target stays, drawn plainly
    try:
        bpy.ops.haarvol.refine_to_target(mode="WAIT")
        out["refine_after"] = "no error"
    except RuntimeError as exc:
        out["refine_after"] = str(exc)
    return out


def case_auto_preset(work: Path, store: str) -> dict:
    """Load Preview with the panel's default transfer function, then refine once: what it
    resolved to, and the Map Range window the materials use."""
    m = fresh()
    default = bpy.context.scene.haarvol.preset
    root = load(m, store, "VOLUME")
    assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
    window = bpy.data.node_groups[f"HaarVol TF.{root.name}"].nodes["Window"]
    return {"default": default, "preset": root["haarvol_preset"], "table": root["haarvol_table"],
            "transfer": root["haarvol_transfer"], "window": list(root["haarvol_window"]),
            "map_range": [window.inputs["From Min"].default_value, window.inputs["From Max"].default_value]}

def case_air_coverage(work: Path, store: str, size: int = 64, samples: int = 8) -> dict:
    """Render ``store`` at level 0 in the volume and the plane target (the same camera);
    per target the fraction of pixels brighter than 0.02 inside the volume's projected
    bounds, and what the volume's grids hold."""
    from bpy_extras.object_utils import world_to_camera_view

    import haarvol
    from haarvol.io.exports.openvdb import load_openvdb

    out: dict = {}
    for target in ("VOLUME", "PLANES"):
        m = fresh()
        headless = m["headless"]
        scene = bpy.context.scene
        root = load(m, store, target)
        assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}   # the target level: 0
        assert int(root["haarvol_level"]) == 0
        headless.setup_render(scene, size=size, samples=samples)
        camera = headless.frame_camera(scene, root)
        image = headless.render(scene, str(work / f"{target}.png"))
        low, high = headless.world_box(root)
        from mathutils import Vector

        corners = [world_to_camera_view(scene, camera, Vector((x, y, z)))
                   for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])]
        u = [c.x * size for c in corners]
        v = [(1.0 - c.y) * size for c in corners]   # image row 0 is the top
        box = image[max(0, int(min(v))):int(np.ceil(max(v))), max(0, int(min(u))):int(np.ceil(max(u)))]
        luminance = box @ np.array([0.2126, 0.7152, 0.0722])
        out[target] = {"coverage": float((luminance > 0.02).mean()), "box_pixels": int(luminance.size),
                       "mean": float(image.mean())}
        if target == "PLANES":
            out["image_interpolation"] = sorted({node.interpolation for mat in bpy.data.materials if mat.node_tree
                                                 for node in mat.node_tree.nodes if node.type == "TEX_IMAGE"})
        if target == "VOLUME":
            obj = m["targets.objects"].children(root, "volume")[0]
            openvdb = load_openvdb()
            grid = openvdb.read(grid_of(obj)["file"], "density")
            level = haarvol.open(store).read(0)
            tf = m["targets.shading"].transfer_function(root)
            air = float(obj["haarvol_air"])
            mat = obj.data.materials[0]
            out["volume_interpolation"] = mat.cycles.volume_interpolation
            out["grid"] = {"background": float(grid.background), "active": int(grid.activeVoxelCount()),
                           "above_air": int((level > air).sum()), "voxels": int(level.size),
                           "air": air, "material_air": float(mat.node_tree.nodes["Air"].outputs[0].default_value),
                           "alpha_at_air": float(tf.lookup([air])[0, 3]),
                           "alpha_above_air": float(tf.lookup([air + 1.0])[0, 3]), "minimum": float(level.min())}
    return out


def case_failed_load(work: Path, target: str, mode: str) -> dict:
    """Load a file that is no volume; what the scene and the reports keep. The test reads
    this process's stderr."""
    m = fresh()
    bad = work / "scan.nii"
    bad.write_bytes(b"not a NIfTI header" * 40)
    bpy.context.scene.haarvol.target = target
    before = sorted(o.name for o in bpy.data.objects)
    try:
        result = sorted(bpy.ops.haarvol.load_preview(source=str(bad), mode=mode, new_object=True))
        message = ""
    except RuntimeError as exc:     # bpy raises the operator's error report
        result, message = ["CANCELLED"], str(exc)
    runs = m["session"].running()
    while runs and m["session"].timer_tick() is not None:
        pass
    failed = [s.error for s in m["state"].STATE.sessions.values() if s.state == "failed"]
    return {"result": result, "message": message, "session_errors": failed,
            "objects_before": before, "objects_after": sorted(o.name for o in bpy.data.objects),
            "volumes": len(bpy.data.volumes), "meshes": len(bpy.data.meshes)}


def case_shared_cache(work: Path, source: str) -> dict:
    """Two scenes saved in different folders load one volume file (the second a copy of it,
    elsewhere): the store each streams from, and whether the second encoded again."""
    import shutil

    seen = []
    for name in ("a", "b"):
        m = fresh()
        folder = work / name
        folder.mkdir()
        assert bpy.ops.wm.save_as_mainfile(filepath=str(folder / f"{name}.blend")) == {"FINISHED"}
        scan = source if name == "a" else shutil.copy2(source, folder / Path(source).name)
        root = load(m, str(scan), "VOLUME")
        store = root["haarvol_store"]
        seen.append({"store": store, "stamp": (Path(store) / "zarr.json").stat().st_mtime_ns,
                     "levels_in": root["haarvol_cache"]})
    return {"scenes": seen}


def case_project_paths(work: Path, store: str) -> dict:
    """A project folder (store, .blend, cache): superseded level files go as levels
    replace them, except those a saved .blend shows; the folder is moved, reopened and
    refined on."""
    import shutil

    import haarvol

    m = fresh()
    project = work / "project"
    project.mkdir()
    shutil.copytree(store, project / "scan.zarr")
    assert bpy.ops.wm.save_as_mainfile(filepath=str(project / "scene.blend")) == {"FINISHED"}
    root = load(m, str(project / "scan.zarr"), "VOLUME")
    name = root.name
    levels = project / "scene_haarvol_cache" / "levels"
    seen = {"preview": sorted(p.name for p in levels.iterdir())}
    assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
    seen["level 1"] = sorted(p.name for p in levels.iterdir())
    assert bpy.ops.wm.save_mainfile() == {"FINISHED"}
    saved = {k: root[k] for k in ("haarvol_source", "haarvol_store", "haarvol_cache")}
    assert bpy.ops.haarvol.refine_one(mode="WAIT") == {"FINISHED"}
    seen["level 0, unsaved"] = sorted(p.name for p in levels.iterdir())
    fresh()
    moved = work / "moved"
    shutil.move(project, moved)
    bpy.ops.wm.open_mainfile(filepath=str(moved / "scene.blend"))
    root = bpy.data.objects[name]
    out = {"files": seen, "saved": saved, "reopened_level": int(root["haarvol_level"]),
           "reopened_grid": [c.data.grids.load() for c in m["targets.objects"].children(root, "volume")]}
    out["refined"] = sorted(bpy.ops.haarvol.refine_one(mode="WAIT"))
    obj = m["targets.objects"].children(root, "volume")[0]
    out["level_after"] = int(root["haarvol_level"])
    out["file_after"] = grid_of(obj)["file"]
    data, _ = vdb_values(obj)
    out["max_abs"] = float(np.abs(data - above_air(haarvol.open(str(moved / "scan.zarr")).read(0), obj)).max())
    return out

def case_progress_lines(work: Path, source: str) -> dict:
    """Encode a volume file into the cache, refine to level 0 and render: the test reads
    this process's stderr."""
    m = fresh()
    root = load(m, source, "VOLUME")
    assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
    scene = bpy.context.scene
    m["headless"].frame_camera(scene, [root])
    m["headless"].setup_render(scene, size=32, samples=2)
    m["headless"].render(scene, str(work / "render.png"))
    return {"level": int(root["haarvol_level"]), "name": root.name, "levels": int(root["haarvol_levels"])}


def case_render_defaults(work: Path, store: str) -> dict:
    """What ``headless.setup_render`` sets with its defaults: in an empty scene, with a
    plane-stack root, then with a volume root beside it."""
    m = fresh()
    scene = bpy.context.scene
    m["headless"].setup_render(scene)
    out = {"size": [scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage],
           "samples": {"none": scene.cycles.samples}, "lights": [o.name for o in scene.objects if o.type == "LIGHT"],
           "table": m["headless"].SAMPLES}
    for target in ("PLANES", "VOLUME"):
        scene.haarvol.target = target
        assert bpy.ops.haarvol.load_preview(source=store, mode="WAIT", new_object=True) == {"FINISHED"}
        m["headless"].setup_render(scene)
        out["samples"][target] = scene.cycles.samples
    return out


def case_volume_or_reason(work: Path, store: str) -> dict:
    """Load Preview with the volume target: the level shown and the grids Blender read
    from its file, or the one-line error and what stayed in the scene; whether an openvdb
    module was found (the bpy wheels before 4.4 bundle none: the numpy writer is used)."""
    from haarvol.io.exports.openvdb import optional_openvdb

    fresh()
    bpy.context.scene.haarvol.target = "VOLUME"
    out = {"version": list(bpy.app.version), "message": "", "level": None}
    try:
        assert bpy.ops.haarvol.load_preview(source=store, mode="WAIT", new_object=True) == {"FINISHED"}
        root = bpy.context.view_layer.objects.active
        out["level"] = int(root["haarvol_level"])
        out["children"] = [c.type for c in root.children]
        obj = next(c for c in root.children if c.type == "VOLUME")
        obj.data.grids.load()
        out["grids"] = [grid.name for grid in obj.data.grids]
        out["grid_error"] = obj.data.grids.error_message
        # the evaluated object's box is the active voxels' box: Blender read the tree itself
        evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
        corners = np.array([tuple(c) for c in evaluated.bound_box])
        out["box_size"] = (corners.max(axis=0) - corners.min(axis=0)).tolist()
    except RuntimeError as exc:     # bpy raises the operator's error report
        out["message"] = str(exc)
    out["openvdb"] = optional_openvdb() is not None
    out["objects"] = sorted(o.name for o in bpy.data.objects)
    return out


def staged_blocks() -> dict:
    """The datablocks the add-on staged and no object shows yet (their names end in ``.staged``)."""
    return {kind: sorted(b.name for b in getattr(bpy.data, kind) if ".staged" in b.name)
            for kind in ("images", "meshes", "volumes")}


def case_ui_slices(work: Path, store: str, target: str, page_side: int = 0, cancel_in_stage: bool = False) -> dict:
    """Load Preview then Refine to Target with ``mode='TIMER'``, the timer callback driven
    by hand with one unit per call (``SLICE_SECONDS = 0``): what each call did (the
    session's ``tick_work``), what the scene showed just before each level's swap and just
    after, the processes that wrote the .vdb files. ``page_side``: the plane target's page
    limit, small so that a small store has several pages per stack. ``cancel_in_stage``:
    cancel after the first stage unit of the first level below the preview."""
    import haarvol

    m = fresh()
    session, planes = m["session"], m["targets.planes"]
    if page_side:
        planes.PAGE_SIDE = page_side
    session.SLICE_SECONDS = 0.0
    scene = bpy.context.scene
    scene.haarvol.target = target
    opened = haarvol.open(store)
    swaps: list[dict] = []
    states: list[str] = []

    def shown(root) -> dict:
        part = "volume" if target == "VOLUME" else "planes"
        objects = m["targets.objects"].children(root, part)
        return {"levels": sorted({int(o.get("haarvol_level", root.get("haarvol_level", -1))) for o in objects}),
                "data": sorted(o.data.name for o in objects)}

    def drive(run) -> None:
        for _ in range(100000):
            before = None
            if run._units and all(u.kind == "load" for u in run._units):   # the next call is the swap
                before = {"shown": shown(root), "staged": staged_blocks(), "level": run._unit_level,
                          "staged_pixels_max_abs": staged_pixels_error(run._unit_level)}
            states.append(str(run.state))
            again = session.timer_tick()
            if before is not None:
                swaps.append({"before": before, "after": shown(root), "staged_after": staged_blocks(),
                              "work": run.tick_work[-1]})
            if again is None:
                break
            if cancel_in_stage and run.level_shown >= 0 and run.tick_work[-1] and \
                    run.tick_work[-1][-1][0] == "stage" and run._units and any(staged_blocks().values()):
                return
        else:
            raise AssertionError("the session never ended")

    def staged_pixels_error(level: int) -> float:
        """Staged plane images against the level's atlas pages (0: each holds its page exactly)."""
        if target != "PLANES":
            return 0.0
        from haarvol.scene.limits import default_planes
        from haarvol.scene.stacks import atlas_pixels, stack_layout

        data = opened.read(level)
        worst = 0.0
        for axis in (0, 1, 2):
            layout = stack_layout(axis, data.shape, opened.spacing, level, planes=default_planes(data.shape[axis]))
            for p, page in enumerate(planes.stack_pages(layout, data.shape)):
                image = bpy.data.images[f"{root.name}.planes.{planes.AXIS_NAMES[axis]}.p{p:02d}.staged"]
                pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
                image.pixels.foreach_get(pixels)
                want = atlas_pixels(data, layout, page).ravel()
                worst = max(worst, float(np.abs(pixels - want).max()) if pixels.size == want.size else 1e9)
        return worst

    assert bpy.ops.haarvol.load_preview(source=store, mode="TIMER", new_object=True) == {"FINISHED"}
    root = bpy.context.view_layer.objects.active
    run = session.get(root.name)
    drive(run)
    assert run.state == "done", (run.state, run.error)
    first = run
    out_first = {"preview_states": sorted(set(states)), "preview_thread": first._encode_thread is not None}
    states.clear()
    assert bpy.ops.haarvol.refine_to_target(mode="TIMER") == {"FINISHED"}
    run = session.get(root.name)
    drive(run)
    vdb_worker = m["vdb_worker"]
    out = {"os_pid": os.getpid(), "writer_pid": vdb_worker.LAST_PID, "swaps": swaps,
           "ticks": first.tick_work + run.tick_work, "longest_slice": max(first.slices + run.slices),
           "levels": int(root["haarvol_levels"]), "pages": {}, **out_first,
           "refine_states": sorted(set(states)), "refine_thread": run._encode_thread is not None}
    out["writer_alive"] = bool(vdb_worker._child is not None and vdb_worker._child.poll() is None)
    if cancel_in_stage:
        out["staged_before_cancel"] = staged_blocks()
        out["state_before"] = run.state
        assert bpy.ops.haarvol.cancel() == {"FINISHED"}
        out["state"] = run.state
    out["staged_at_end"] = staged_blocks()
    level = int(root["haarvol_level"])
    out["shown_level"] = level
    out.update(shown_against_store(m, root, store, target, level))
    if target == "PLANES":
        data = opened.read(level)
        from haarvol.scene.limits import default_planes
        from haarvol.scene.stacks import stack_layout

        for axis in (0, 1, 2):
            layout = stack_layout(axis, data.shape, opened.spacing, level, planes=default_planes(data.shape[axis]))
            out["pages"][planes.AXIS_NAMES[axis]] = [[p.width, p.height] for p in planes.stack_pages(layout,
                                                                                                     data.shape)]
    out["page_side"] = planes.PAGE_SIDE
    return out



def case_jitter(work: Path, store: str, flat: str, size: int = 48, samples: int = 4) -> dict:
    """The plane target with and without its Jitter setting: the jittered materials'
    constants against the page layout, and renders of ``store`` (a phantom) and of
    ``flat`` (one value everywhere) with the same camera."""
    import haarvol
    from haarvol.scene.stacks import atlas_pages, stack_layout

    out: dict = {"materials": {}, "renders": {}}
    for source, name in ((store, "phantom"), (flat, "flat")):
        for jitter in (False, True):
            m = fresh()
            m_planes = m["targets.planes"]
            scene = bpy.context.scene
            root = load(m, source, "PLANES", jitter=jitter, planes=8, preset="CT")
            assert bpy.ops.haarvol.refine_to_target(mode="WAIT") == {"FINISHED"}
            m["headless"].setup_render(scene, size=size, samples=samples)
            m["headless"].frame_camera(scene, root, azimuth=35.0, elevation=25.0)
            image = m["headless"].render(scene, str(work / f"{name}-{jitter}.png"))
            out["renders"][f"{name}-{jitter}"] = image.tolist()
            if name != "phantom":
                continue
            opened = haarvol.open(source)
            data = opened.read(0)
            worst, kinds = 0.0, set()
            for obj in m["targets.objects"].children(root, "planes"):
                axis = m_planes.AXIS_OF[obj["haarvol_axis"]]
                layout = stack_layout(axis, data.shape, opened.spacing, 0, planes=8)
                tile_w, tile_h = data.shape[layout.u_axis], data.shape[layout.v_axis]
                pages = atlas_pages(len(layout.indices), tile_w, tile_h, m_planes.page_side(tile_w, tile_h))
                for p, page in enumerate(pages):
                    nodes = obj.data.materials[p].node_tree.nodes
                    kinds.add("Jitter" in nodes)
                    if "Jitter" not in nodes:
                        continue
                    # each constant from the layout: UV per frame unit, tiles per UV, a tile's UV, its texel centres
                    (u0, u1), (v0, v1) = layout.u_range, layout.v_range
                    want = {"UV per unit": (tile_w / page.width / (u1 - u0), tile_h / page.height / (v1 - v0)),
                            "Tiles per UV": (page.width / (tile_w + 2), page.height / (tile_h + 2)),
                            "UV per tile": ((tile_w + 2) / page.width, (tile_h + 2) / page.height),
                            "Tile lo": (1.5 / page.width, 1.5 / page.height),
                            "Tile span": ((tile_w - 1) / page.width, (tile_h - 1) / page.height)}
                    for key, (u, v) in want.items():
                        got = tuple(nodes[key].inputs[1].default_value)
                        worst = max(worst, abs(got[0] - u) / u, abs(got[1] - v) / v, abs(got[2]))
                    worst = max(worst, abs(nodes["Step"].outputs[0].default_value - layout.step) / layout.step,
                                abs(nodes["Jitter"].outputs[0].default_value - 1.0))
            out["materials"][str(jitter)] = {"jittered": sorted(kinds), "worst_relative": worst}
    return out



def case_slice_packing(work: Path, store: str, costs: dict, slice_seconds: float) -> dict:
    """The plane target streamed with ``mode='TIMER'`` on a clock that only the staging
    units move, each by its fixed cost (``costs``: seconds by function name, as they take
    in Blender), so that what each timer call ran is known exactly: the calls' lengths on
    that clock and the names of the units in each."""
    import functools

    m = fresh()
    session, units, planes = m["session"], m["units"], m["targets.planes"]

    class Clock:
        now = 0.0

        def perf_counter(self) -> float:
            return self.now

    clock = Clock()
    session.time = units.time = clock
    session.SLICE_SECONDS = slice_seconds
    ran: list[str] = []

    def costing(name, fn):
        @functools.wraps(fn)
        def run(*args, **kwargs):
            ran.append(name)
            clock.now += costs[name]
            return fn(*args, **kwargs)
        return run

    for name in costs:
        setattr(planes, name, costing(name, getattr(planes, name)))
    ticks: list[dict] = []
    original_tick = session.Session.tick

    def tick(self, *args, **kwargs):
        began, first = clock.now, len(ran)
        more = original_tick(self, *args, **kwargs)
        ticks.append({"seconds": clock.now - began, "units": ran[first:]})
        return more

    session.Session.tick = tick
    scene = bpy.context.scene
    scene.haarvol.target = "PLANES"
    assert bpy.ops.haarvol.load_preview(source=store, mode="TIMER") == {"FINISHED"}
    root = bpy.context.view_layer.objects.active
    while session.timer_tick() is not None:
        pass
    for goal in range(int(root["haarvol_level"]) - 1, -1, -1):
        scene.haarvol.target_level = goal
        assert bpy.ops.haarvol.refine_to_target(mode="TIMER") == {"FINISHED"}
        while session.timer_tick() is not None:
            pass
    return {"ticks": [t for t in ticks if t["units"]], "level": int(root["haarvol_level"])}


def main() -> int:
    case, work, arguments = sys.argv[1], Path(sys.argv[2]), json.loads(sys.argv[3])
    try:
        result = globals()[f"case_{case}"](work, **arguments)
    except BaseException:
        traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)  # noqa: SLF001 - no Blender teardown after a failure
    (work / "result.json").write_text(json.dumps(result, default=str))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()





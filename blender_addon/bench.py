"""The Blender side of ``haarvol bench``'s Blender section, run in a child process by
``haarvol.bench.blender`` (``python -m blender_addon.bench STORE TARGET CACHE SIZE``, with
the repository on ``PYTHONPATH``): it prints one JSON line of timings. ``python -m
blender_addon.bench quality STORE CACHE SIZE`` prints the plane stacks' image error per
level against the volume target (:func:`quality`). Benchmark tooling, not part of the
extension (``build.py`` does not bundle it)."""

from __future__ import annotations

import json
import os
import sys
import time
from typing import Any

import addon_utils  # importable once the package's ``import bpy`` put Blender's modules on the path
import bpy
import numpy as np

from haarvol.render.sheet import image_error
from haarvol.scene.levels import GoalKind

from . import headless, session, vdb_worker

# the volume target's ray march at this many samples is the reference the plane stacks are
# measured against (its own noise is then far below the differences measured)
REFERENCE_SAMPLES = 64


def slice_kinds(runs: list[Any]) -> dict[str, float]:
    """The longest timer call of each kind: ``swap`` (a level's commit), ``stage`` (Blender
    data built off to the side), ``export`` (a .vdb write or texture packing ended in it),
    ``refine`` (refinement steps, polls of the encoding or of a write)."""
    longest: dict[str, float] = {}
    for run in runs:
        for seconds, work in zip(run.slices, run.tick_work):
            kinds = {kind for kind, _ in work}
            kind = next((k for k, unit in (("swap", "load"), ("stage", "stage"), ("export", "export"))
                         if unit in kinds), "refine")
            longest[kind] = max(longest.get(kind, 0.0), seconds)
    return longest


def fresh_scene(target: str) -> Any:
    """Factory settings, the add-on enabled, ``target`` chosen in the panel: the scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon_utils.enable(__package__, default_set=True)
    scene = bpy.context.scene
    scene.haarvol.target = target
    return scene


def measure(store: str, target: str, cache: str, render_size: int) -> dict[str, Any]:
    """One Load Preview, then Refine to Target one level at a time down to 0, inside this
    (bpy) process; the add-on's timer callback is called back to back, as Blender's event
    loop would; after each level, a Cycles render of it with the headless defaults but
    ``render_size`` pixels (render time is left out of the "in the scene at" times)."""
    scene = fresh_scene(target)
    began = time.perf_counter()
    slices = []
    rendering = {"total": 0.0}
    renders: dict[int, float] = {}

    def drive() -> None:
        while True:
            t0 = time.perf_counter()
            again = session.timer_tick()
            slices.append(time.perf_counter() - t0)
            if again is None:
                return

    def render(level: int) -> None:
        headless.frame_camera(scene, root)
        headless.setup_render(scene, size=render_size)
        t0 = time.perf_counter()
        headless.render(scene, os.path.join(cache, f"render-{level}.png"), only=root)
        renders[level] = time.perf_counter() - t0
        rendering["total"] += renders[level]

    assert bpy.ops.haarvol.load_preview(source=store, mode="TIMER", cache_dir=cache) == {"FINISHED"}
    root = bpy.context.view_layer.objects.active
    run = session.get(root.name)
    assert run is not None, f"no session for {root.name}"
    drive()
    preview = time.perf_counter() - began
    runs = [run]
    assert run.state is session.SessionState.DONE, (run.state, run.error)
    preview_level = int(root["haarvol_level"])
    levels = {}

    def record(level: int, t: Any, offset: float) -> None:
        levels[level] = {"in_scene": t.committed_at + offset, "fetch": t.fetch, "reconstruct": t.reconstruct,
                         "export": t.export, "stage": t.stage, "load": t.load, "bytes": t.bytes_fetched}

    record(preview_level, run.timings[preview_level], 0.0)
    render(preview_level)
    for goal in range(preview_level - 1, -1, -1):
        scene.haarvol.target_level = goal
        assert bpy.ops.haarvol.refine_to_target(mode="TIMER") == {"FINISHED"}
        run = session.get(root.name)
        assert run is not None, f"no session for {root.name}"
        refine_began = time.perf_counter()
        drive()
        runs.append(run)
        assert run.state is session.SessionState.DONE, (run.state, run.error)
        for level, t in run.timings.items():
            if t.committed_at and level not in levels:  # in the scene at: since Load Preview, renders left out
                record(level, t, refine_began - began - rendering["total"])
        render(int(root["haarvol_level"]))
    return {"preview": preview, "preview_level": preview_level, "levels": levels,
            "render": {"seconds": renders, "size": render_size, "samples": scene.cycles.samples},
            "final_level": int(root["haarvol_level"]), "warning": run.warning, "longest_slice": max(slices),
            "slices": len(slices), "slice_kinds": slice_kinds(runs),
            "writer": ("worker process" if vdb_worker.LAST_PID not in (0, os.getpid()) else
                       "Blender's process" if vdb_worker.LAST_PID else "none"),
            "bpy": bpy.app.version_string}


def level_renders(store: str, cache: str, size: int, target: str, samples: int | None,
                  **settings: Any) -> dict[int, tuple[np.ndarray, float]]:
    """Every level of ``store`` in ``target`` (the panel's ``settings`` besides), rendered
    as it reaches the scene at ``size`` pixels with ``samples`` (None: the default): per
    level the image and the render's seconds."""
    scene = fresh_scene(target)
    for name, value in settings.items():
        setattr(scene.haarvol, name, value)
    assert bpy.ops.haarvol.load_preview(source=store, mode="WAIT", cache_dir=cache, new_object=True) == {"FINISHED"}
    root = bpy.context.view_layer.objects.active
    headless.setup_render(scene, size=size, samples=samples)
    headless.frame_camera(scene, root)
    images: dict[int, tuple[np.ndarray, float]] = {}

    def render(level: int) -> None:
        t0 = time.perf_counter()
        image = headless.render(scene, os.path.join(cache, f"{target}-{level}.png"), only=root)
        images[level] = image, time.perf_counter() - t0

    render(int(root["haarvol_level"]))
    run = headless.stream(root, session.Goal(GoalKind.LEVEL, 0), on_level=render)
    assert run.state is session.SessionState.DONE, (run.state, run.error)
    return images


def quality(store: str, cache: str, size: int) -> dict[str, Any]:
    """Per level: the plane stacks' image error (PSNR, SSIM) against the volume target at
    :data:`REFERENCE_SAMPLES` samples (Cycles' ray march through the level's grid, no
    planes in it), with and without jitter, at the default and at a few planes per stack,
    and render seconds of each. Same camera, transfer function and level data throughout."""
    reference = level_renders(store, cache, size, "VOLUME", REFERENCE_SAMPLES)
    rows = []
    for planes in (0, 32):
        for jitter in (False, True):
            for samples in (None, 16):
                images = level_renders(store, cache, size, "PLANES", samples, planes=planes, jitter=jitter)
                for level, (image, seconds) in images.items():
                    opaque = np.ones(image.shape[:2])     # image_error composites RGBA over black
                    error = image_error(np.dstack([reference[level][0], opaque]), np.dstack([image, opaque]))
                    rows.append({"level": level, "planes": planes, "jitter": jitter,
                                 "samples": samples or headless.SAMPLES["PLANES"], "psnr": error.psnr,
                                 "ssim": error.ssim, "seconds": seconds})
    return {"size": size, "reference_samples": REFERENCE_SAMPLES, "rows": rows, "bpy": bpy.app.version_string}


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "quality":
        print(json.dumps(quality(sys.argv[2], sys.argv[3], int(sys.argv[4]))), flush=True)
        os._exit(0)
    if len(sys.argv) != 5:
        sys.exit(f"usage: python -m {__package__}.bench STORE TARGET CACHE RENDER_SIZE\n"
                 f"       python -m {__package__}.bench quality STORE CACHE RENDER_SIZE")
    store, target, cache, size = sys.argv[1:5]
    print(json.dumps(measure(store, target, cache, int(size))), flush=True)
    os._exit(0)   # bpy's own teardown is slow and may print; the result is out

"""Stream a volume into a Blender scene headless, level by level: render, save.

Runs inside Blender and with Blender as a Python module (``pip install bpy``), the same
way; the arguments come after ``--``::

    blender -b --python samples/stream_to_blend.py -- SRC [options]
    python samples/stream_to_blend.py -- SRC [options]

SRC is a haarvol store (folder or URL) or any volume file haarvol reads (it is encoded
once into the cache folder first). It drives the HaarVol add-on's own streaming loop
(the ``step()`` loop its timer runs in the UI), synchronously::

    --target volume|planes|both   what the volume becomes (default volume)
    --level L | --all-levels      stop at level L (default 0, full resolution); with
                                  --all-levels every level is rendered as it arrives
    --render out_####.png         render (Cycles, CPU): #### becomes the level, and with
                                  --target both the file name gets _volume / _planes
    --save scene.blend            save the scene (level files go to a cache beside it)
    --strip strip.png             with --all-levels: the renders side by side, coarsest left

and ``--preset auto|mri|ct``, ``--size PIXELS`` (512), ``--samples N`` (8 volume, 4 planes), ``--planes N``,
``--jitter``, ``--stacks three|one``, ``--axis z|y|x``, ``--cache DIR``, ``--azimuth``/``--elevation``
(degrees, as ``haarvol render``). Prints one line per level: time, bytes fetched, and
the time split into fetch, reconstruct, export and Blender load; a render prints Cycles'
progress about once a second.

The materials are emissive (the transfer function's colour is emitted, its opacity
absorbs; nothing scatters), so the picture needs no lights: lamps and the world's light
change nothing, the world's colour is only the background.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def parse(argv: list[str]) -> argparse.Namespace:
    paragraphs = __doc__.split("\n\n")
    parser = argparse.ArgumentParser(prog="stream_to_blend.py", description=paragraphs[0], epilog=paragraphs[-1])
    parser.add_argument("source", help="a haarvol store (folder or URL) or a volume file")
    parser.add_argument("--target", choices=("volume", "planes", "both"), default="volume")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--level", type=int, default=None, help="the level to stop at (default 0)")
    group.add_argument("--all-levels", action="store_true", help="render every level as it arrives")
    parser.add_argument("--render", default=None, metavar="OUT_####.png")
    parser.add_argument("--save", default=None, metavar="SCENE.blend")
    parser.add_argument("--strip", default=None, metavar="STRIP.png",
                        help="with --all-levels and --render: also the level renders side by side, coarsest "
                             "left (with --target both: STRIP-volume.png and STRIP-planes.png)")
    parser.add_argument("--preset", choices=("auto", "mri", "ct"), default="auto")
    parser.add_argument("--size", type=int, default=512, help="render width and height in pixels (default 512)")
    parser.add_argument("--samples", type=int, default=None,
                        help="Cycles samples per pixel (default: 8 with a volume object, 4 with plane stacks only: "
                             "a level-0 render of the bundled sample at 512 pixels then takes 19-24 s on two CPU "
                             "cores)")
    parser.add_argument("--planes", type=int, default=0, help="planes per stack (0: one per slice)")
    parser.add_argument("--jitter", action="store_true",
                        help="plane stacks: each sample at a random depth in its plane's slab (bands of few planes "
                             "become noise; about twice the render time)")
    parser.add_argument("--stacks", choices=("three", "one"), default="three")
    parser.add_argument("--axis", choices=("z", "y", "x"), default="z")
    parser.add_argument("--cache", default=None, help="cache folder (default: beside --save, else temporary)")
    parser.add_argument("--azimuth", type=float, default=60.0)
    parser.add_argument("--elevation", type=float, default=15.0)
    return parser.parse_args(argv)


def script_arguments() -> list[str]:
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]


def enable_addon():
    """The HaarVol add-on: the installed extension if enabled, else this checkout's."""
    import addon_utils

    for module in addon_utils.modules():
        name = module.__name__
        if name.endswith(".haarvol") and name.startswith("bl_ext."):
            addon_utils.enable(name, default_set=False)
            return sys.modules[name]
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    if importlib.util.find_spec("haarvol") is None:
        sys.exit("stream_to_blend.py: haarvol is not importable here: install the HaarVol extension "
                 "(docs/BLENDER.md) or run with the bpy module in an environment with haarvol installed")
    module = addon_utils.enable("blender_addon", default_set=False)
    if module is None:
        sys.exit("stream_to_blend.py: enabling the add-on in blender_addon/ failed (see the messages above)")
    return module


def write_strip(images: list, path: str, gap: int = 4) -> None:
    """Images (float RGB, row 0 at the top) side by side on black, saved as a PNG by Blender."""
    import bpy
    import numpy as np

    h = max(i.shape[0] for i in images)
    w = sum(i.shape[1] for i in images) + gap * (len(images) - 1)
    canvas = np.zeros((h, w, 4), np.float32)
    canvas[..., 3] = 1.0
    x = 0
    for image in images:
        canvas[:image.shape[0], x:x + image.shape[1], :3] = image
        x += image.shape[1] + gap
    strip = bpy.data.images.new("HaarVol strip", w, h, alpha=False)
    try:
        strip.pixels.foreach_set(canvas[::-1].ravel())     # Blender's rows run bottom-up
        strip.filepath_raw = os.path.abspath(path)
        strip.file_format = "PNG"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        strip.save()
    finally:
        bpy.data.images.remove(strip)


def main(argv: list[str] | None = None) -> int:
    args = parse(script_arguments() if argv is None else argv)
    import bpy

    addon = enable_addon()
    import importlib

    headless = importlib.import_module(f"{addon.__name__}.headless")
    session = importlib.import_module(f"{addon.__name__}.session")
    props = importlib.import_module(f"{addon.__name__}.props")
    views = importlib.import_module(f"{addon.__name__}.views")

    bpy.ops.wm.read_factory_settings(use_empty=True)
    addon = enable_addon()  # factory settings disable add-ons
    scene = bpy.context.scene
    save = os.path.abspath(args.save) if args.save else None
    cache = os.path.abspath(args.cache) if args.cache else (
        os.path.join(os.path.dirname(save), Path(save).stem + "_haarvol_cache") if save else "")
    settings = scene.haarvol
    settings.preset = args.preset.upper()
    settings.planes = args.planes
    settings.jitter = args.jitter
    settings.stacks = args.stacks.upper()
    settings.axis = args.axis.upper()
    targets = ["volume", "planes"] if args.target == "both" else [args.target]
    goal_level = 0 if args.level is None else args.level
    roots = {}
    status = 0
    for n, target in enumerate(targets):
        settings.target = target.upper()
        began = time.perf_counter()
        try:
            result = bpy.ops.haarvol.load_preview(source=args.source, mode="WAIT", cache_dir=cache, new_object=True)
        except RuntimeError as exc:      # the operator's error report, raised in background mode
            print(f"stream_to_blend.py: {str(exc).strip()}", file=sys.stderr)
            return 1
        if "FINISHED" not in result:
            return 1
        root = bpy.context.view_layer.objects.active
        roots[target] = root
        if len(targets) > 1:   # side by side along x
            width = float(max(headless.world_box(root)[1] - headless.world_box(root)[0]))
            root.location.x = (n - (len(targets) - 1) / 2.0) * 1.2 * width
            bpy.context.view_layer.update()
        print(f"{target}: {root.name}, {props.get(root, 'levels')} levels, preview in the scene after "
              f"{time.perf_counter() - began:.2f} s")

    headless.setup_render(scene, size=args.size, samples=args.samples)   # after the roots: their targets' samples
    strips: dict[str, list] = {}

    def render_level(target: str, level: int) -> None:
        if not args.render:
            return
        headless.frame_camera(scene, roots[target], azimuth=args.azimuth, elevation=args.elevation)
        path = args.render
        hashes = path.count("#")
        path = path.replace("#" * hashes, f"{level:0{max(hashes, 1)}d}") if hashes else path
        if len(targets) > 1:
            stem, ext = os.path.splitext(path)
            path = f"{stem}_{target}{ext}"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        t0 = time.perf_counter()
        image = headless.render(scene, os.path.abspath(path), only=roots[target])
        strips.setdefault(target, []).append(image)
        print(f"  rendered {path} ({time.perf_counter() - t0:.1f} s, {scene.cycles.samples} samples, "
              f"mean {image.mean():.3f})")

    for target, root in roots.items():
        levels = int(props.get(root, "levels"))
        if args.all_levels:
            render_level(target, levels)
        run = headless.stream(root, session.Goal("level", goal_level),
                              on_level=(lambda level, t=target: render_level(t, level)) if args.all_levels else None)
        if run.state == "failed":
            print(f"{target}: failed: {run.error}", file=sys.stderr)
            status = 1
            continue
        if run.warning:
            print(f"{target}: {run.warning}")
        for level in sorted(run.timings, reverse=True):
            t = run.timings[level]
            if t.committed_at:
                print(f"  level {level}: in the scene at {t.committed_at:.2f} s"
                      f"{' (renders between levels included)' if args.all_levels else ''}, "
                      f"{t.bytes_fetched / 1e6:.2f} MB; "
                      f"fetch {t.fetch:.3f} s, reconstruct {t.reconstruct:.3f} s, export {t.export:.3f} s, "
                      f"Blender load {t.load:.3f} s")
        if not args.all_levels:
            render_level(target, int(props.get(root, "level")))
    if args.strip and strips:
        for target, images in strips.items():
            path = args.strip
            if len(targets) > 1:
                stem, ext = os.path.splitext(path)
                path = f"{stem}-{target}{ext}"
            write_strip(images, path)
            print(f"  strip of {len(images)} levels: {path}")
    if save:
        headless.frame_camera(scene, list(roots.values()), azimuth=args.azimuth, elevation=args.elevation)
        views.face_camera(scene)            # each target as the camera sees it (plane stacks face it)
        os.makedirs(os.path.dirname(save), exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=save)
        print(f"saved {save} (open it with: blender {save})")
    return status


if __name__ == "__main__":
    sys.exit(main())

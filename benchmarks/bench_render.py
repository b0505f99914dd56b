#!/usr/bin/env python
"""Speed and image error of haarvol's headless slice renderer (``haarvol.render``).

Three tables, on whatever EGL gives (Mesa llvmpipe on a machine without a GPU):

1. *Frames per second against planes and image size*, for both methods, on the real
   Colin27 T1 MRI (181x217x181 uint8, 1 mm) and the synthetic CT phantom at 256^3
   (int16 HU). A frame is one ``Renderer.draw`` (plane polygons built on the CPU, one
   draw call) plus ``glFinish``; the volume is uploaded once and one untimed frame
   warms up. Each cell is the best of ``--rounds`` passes over the whole grid, each of
   ``--repeat`` timings of at least ``--min-seconds`` of frames (the best, because other
   work on a shared machine only ever adds time; rounds, so a burst spoils one pass).
   Fragments are counted with a GL samples-passed query. ``stacks2d`` draws at most one
   slice per voxel along the chosen axis, so its larger plane counts are capped (the
   table says how many were drawn).
2. *Plane count against image error*, like the seed thesis' Tables 5.1-5.6 ("No. of
   slices/planes" 8/16 ... 256/512): ``stacks2d`` with S slices, ``planes3d`` with 2S
   planes, both against a dense ``planes3d`` render (``--reference-planes``), at
   256x256; error on displayed RGB in [0, 1] (RMSE, PSNR with peak 1, SSIM).
3. *Levels of the progressive stream*: the Colin27 store, each level rendered at the
   full volume's size with one camera and plane count, against the level-0 image.

Usage::

    python benchmarks/bench_render.py [-o docs/BENCHMARKS-render.md] [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import haarvol
from haarvol.io.registry import open_volume
from haarvol.phantom import shepp_logan
from haarvol.render import Camera, Renderer, image_error, render_levels
from machine import cpu_model, report_header  # noqa: E402 - beside this script

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "data" / "colin27_t1.vols"
DEFAULT_OUTPUT = ROOT / "docs" / "BENCHMARKS-render.md"
CAMERA = Camera(30, 20)



def time_frames(renderer: Renderer, handle, method: str, planes: int, repeat: int, min_seconds: float) -> float:
    """Best seconds per frame over ``repeat`` timings of at least ``min_seconds`` each."""
    renderer.draw(handle, camera=CAMERA, method=method, planes=planes)   # untimed: builds the stack on first use
    renderer.finish()
    timings = []
    for _ in range(repeat):
        frames, start = 0, time.perf_counter()
        while True:
            renderer.draw(handle, camera=CAMERA, method=method, planes=planes)
            renderer.finish()
            frames += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds or (frames >= 2 and elapsed > 4 * min_seconds):
                break
        timings.append(elapsed / frames)
    return min(timings)


def count_fragments(renderer: Renderer, handle, method: str, planes: int) -> tuple[int, int]:
    """Planes drawn and fragments of one frame (a GL samples-passed query)."""
    query = renderer.ctx.query(samples=True)
    with query:
        renderer.draw(handle, camera=CAMERA, method=method, planes=planes)
        renderer.finish()
    return int(renderer.last["planes"]), int(query.samples)


def best_times(renderer: Renderer, handles: dict, cells: list[tuple[str, int, str, int]], rounds: int, repeat: int,
               min_seconds: float) -> dict:
    """Best seconds per frame of every cell ``(volume, size, method, planes)``. The whole
    grid is timed ``rounds`` times over, so that a burst of other work on a shared
    machine spoils one round of a cell, not all its timings."""
    best: dict = {}
    for round_ in range(rounds):
        for cell in cells:
            name, size, method, count = cell
            renderer.resize((size, size))
            seconds = time_frames(renderer, handles[name], method, count, repeat, min_seconds)
            best[cell] = min(best.get(cell, math.inf), seconds)
        print(f"round {round_ + 1} of {rounds} timed", file=sys.stderr, flush=True)
    return best


def speed_table(renderer: Renderer, handles: dict, best: dict, cells: list) -> list[str]:
    lines = ["| volume | method | image | planes asked | planes drawn | ms / frame | fps | M fragments / s |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for cell in cells:
        name, size, method, count = cell
        renderer.resize((size, size))
        drawn, fragments = count_fragments(renderer, handles[name], method, count)
        seconds = best[cell]
        lines.append(f"| {name} | {method} | {size}x{size} | {count} | {drawn} | {1e3 * seconds:,.1f} | "
                     f"{1 / seconds:,.2f} | {fragments / seconds / 1e6:,.1f} |")
    return lines


def plane_error_table(renderer: Renderer, name: str, handle, best: dict, slices: list[int],
                      reference_planes: int) -> list[str]:
    renderer.resize((256, 256))
    renderer.draw(handle, camera=CAMERA, method="planes3d", planes=reference_planes)
    reference = renderer.read()
    lines = [f"**{name}**, 256x256, reference: `planes3d` with {reference_planes} planes",
             "",
             "| slices / planes | stacks2d ms | stacks2d RMSE | stacks2d PSNR dB | stacks2d SSIM | "
             "planes3d ms | planes3d RMSE | planes3d PSNR dB | planes3d SSIM |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for s in slices:
        cells = []
        drawn = []
        for method, count in (("stacks2d", s), ("planes3d", 2 * s)):
            renderer.draw(handle, camera=CAMERA, method=method, planes=count)
            error = image_error(reference, renderer.read())
            drawn.append(renderer.last["planes"])
            cells += [f"{1e3 * best[(name, 256, method, count)]:,.1f}", f"{error.rmse:.4f}", f"{error.psnr:.2f}",
                      f"{error.ssim:.4f}"]
        lines.append(f"| {drawn[0]}/{drawn[1]} | " + " | ".join(cells) + " |")
    return lines


def level_table(renderer: Renderer, store: str, size: int) -> list[str]:
    renderer.resize((size, size))
    lines = ["| method | level | shape | bytes fetched | render ms | max abs | RMSE | PSNR dB | SSIM |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for method in ("planes3d", "stacks2d"):
        for r in render_levels(store, renderer, camera=CAMERA, method=method):
            e = r.error
            psnr = "inf" if math.isinf(e.psnr) else f"{e.psnr:.2f}"
            lines.append(f"| {method} | {r.level} | {'x'.join(map(str, r.shape))} | {r.nbytes:,} | "
                         f"{1e3 * r.seconds:,.1f} | {e.max_abs:.4f} | {e.rmse:.4f} | {psnr} | {e.ssim:.4f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--output", default=str(DEFAULT_OUTPUT), help="markdown report path")
    parser.add_argument("--rounds", type=int, default=3, help="passes over the whole grid (default 3)")
    parser.add_argument("--repeat", type=int, default=2, help="timings per cell and round (default 2)")
    parser.add_argument("--min-seconds", type=float, default=0.2, help="least time per timing (default 0.2)")
    parser.add_argument("--reference-planes", type=int, default=1024)
    parser.add_argument("--quick", action="store_true", help="a small grid, to check that the script runs")
    args = parser.parse_args(argv)
    command = shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(["bench_render", *argv])
    started = time.perf_counter()

    mri = open_volume(SAMPLE)[...]
    ct = shepp_logan((128, 128, 128) if args.quick else (256, 256, 256))
    volumes = {"Colin27 MRI 181x217x181": (mri, (1.0, 1.0, 1.0)),
               f"CT phantom {ct.shape[0]}^3": (ct, (1.0, 1.0, 1.0))}
    sizes = [128] if args.quick else [128, 256, 512]
    plane_counts = [64] if args.quick else [64, 128, 256, 512]
    slices = [8, 16] if args.quick else [8, 16, 32, 64, 128, 256]

    with Renderer((256, 256)) as renderer:
        device = renderer.device
        gl_version = renderer.info.get("GL_VERSION", "?")
        handles = {name: renderer.upload(data, spacing) for name, (data, spacing) in volumes.items()}
        speed_cells = [(name, size, method, count) for name in volumes for size in sizes
                       for method in ("planes3d", "stacks2d") for count in plane_counts]
        error_cells = [(name, 256, method, count) for name in volumes for s in slices
                       for method, count in (("stacks2d", s), ("planes3d", 2 * s))]
        cells = list(dict.fromkeys(speed_cells + error_cells))
        best = best_times(renderer, handles, cells, args.rounds, args.repeat, args.min_seconds)
        speed = speed_table(renderer, handles, best, speed_cells)
        errors = []
        for name in volumes:
            errors += plane_error_table(renderer, name, handles[name], best, slices, args.reference_planes) + [""]
        for handle in handles.values():
            handle.release()
        with tempfile.TemporaryDirectory() as tmp:
            store = os.path.join(tmp, "colin27.zarr")
            haarvol.encode(str(SAMPLE), store)
            levels = level_table(renderer, store, 256)

    import moderngl

    total = time.perf_counter() - started
    text = "\n".join([
        "# haarvol render speed and image error",
        *report_header("bench_render.py", command),
        f"- Platform: {platform.platform()} ({platform.machine()})",
        f"- CPU: {cpu_model()}; logical CPUs: {os.cpu_count()}",
        f"- GL: {device}, {gl_version} (EGL, offscreen); moderngl {moderngl.__version__}",
        f"- Python: {platform.python_version()} ({platform.python_implementation()}); numpy {np.__version__}; "
        f"haarvol {haarvol.__version__}",
        "",
        "## Method",
        "",
        "- Camera: orthographic, azimuth 30, elevation 20, the bounding sphere fitting the image; default "
        "transfer presets (MRI: window from the data; CT: -1000..2000 HU); RGBA32F framebuffer; 16-bit "
        "textures (both volumes are integers).",
        f"- A frame: `Renderer.draw` (CPU: the plane polygons clipped to the box; GL: one draw call, "
        f"back to front, premultiplied over) then `glFinish`, no read-back. Each cell: the best of "
        f"{args.rounds} rounds over the whole grid x {args.repeat} timings of >= {args.min_seconds} s of frames, "
        f"each after one untimed frame. The machine is shared (other sessions run test suites on its 2 "
        f"cores): other work only ever adds time, so the best, spread over rounds, is the steadiest figure; "
        f"still expect +-30%.",
        "- Fragments: a GL samples-passed query over one frame (every fragment of every plane polygon).",
        "- `stacks2d` draws at most one slice per voxel along the stack's axis (181 or 217 for Colin27 "
        "from this view, 256 for the phantom); \"planes drawn\" says how many. Such rows, where two plane "
        "counts asked draw the same slices, time the same work twice: their spread shows the noise.",
        "",
        "## Frames per second against planes and image size",
        "",
        *speed,
        "",
        "## Plane count against image error (the thesis' slices/planes tables)",
        "",
        "The seed thesis (Tables 5.1-5.6) timed renders of 8/16 to 256/512 slices/planes; here the same "
        "pairs are timed and also scored in image space: `stacks2d` with S slices and `planes3d` with 2S "
        "planes, each against a dense `planes3d` render.",
        "",
        *errors,
        "## Levels of the progressive stream (image space)",
        "",
        "The Colin27 store (`haarvol.encode` defaults: 3 levels), streamed coarse to fine; every level "
        "rendered at 256x256 at the full volume's world size with the same camera and plane count (one "
        "plane per millimetre of depth for `planes3d`, each level's own slices for `stacks2d`), against "
        "the level-0 image. Bytes are those fetched from the store to reach the level; render ms is one "
        "texture upload, draw and read-back.",
        "",
        *levels,
        "",
        f"Total run time: {total:.0f} s.",
        "",
    ])
    Path(args.output).write_text(text)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

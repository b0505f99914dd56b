"""Section 5: the headless slice renderer: frames per second against plane count and
image size for both methods, image error against plane count (the thesis' slices/planes
trade-off), and the thesis' own timing tables quoted for context."""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

from haarvol.bench.report import Context, Section, Table, save_plot
from haarvol.bench.thesis import thesis_tables

if TYPE_CHECKING:
    from haarvol.render.camera import Camera
    from haarvol.render.gl import GLVolume, Renderer

__all__ = ["run"]


def frame_seconds(renderer: Renderer, handle: GLVolume, camera: Camera, method: str, planes: int,
                  min_seconds: float, repeat: int) -> float:
    """Best seconds per frame (``draw`` + ``glFinish``) over ``repeat`` timings of at least
    ``min_seconds`` each, after one untimed frame (which builds a 2-D stack on first use)."""
    renderer.draw(handle, camera=camera, method=method, planes=planes)
    renderer.finish()
    best = math.inf
    for _ in range(repeat):
        frames, start = 0, time.perf_counter()
        while True:
            renderer.draw(handle, camera=camera, method=method, planes=planes)
            renderer.finish()
            frames += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        best = min(best, elapsed / frames)
    return best


def run(ctx: Context) -> Section:
    from haarvol.errors import MissingDependencyError

    section = Section("5. Rendering")
    try:
        from haarvol.render.camera import Camera
        from haarvol.render.gl import Renderer
        from haarvol.render.sheet import image_error

        renderer = Renderer((64, 64))
    except MissingDependencyError as exc:
        section.text(f"Not measured: {exc}", "")
        section.text(*thesis_tables())
        return section
    quick = ctx.quick
    sizes = [64, 128] if quick else [128, 256, 512]
    plane_counts = [16, 64] if quick else [64, 128, 256, 512]
    slices = [8, 16, 32] if quick else [8, 16, 32, 64, 128, 256]
    error_size = 64 if quick else 256
    reference_planes = 256 if quick else 1024
    min_seconds, repeat = (0.05, 1) if quick else (0.2, 1)
    camera = Camera(30, 20)
    section.text(
        f"`haarvol.render.Renderer` on {renderer.device} ({renderer.info.get('GL_VERSION', '?')}, offscreen EGL). "
        f"A frame is one `Renderer.draw` (the plane polygons clipped on the CPU, one draw call, back to front) "
        f"plus `glFinish`, no read-back; each cell is the best of {repeat} timing(s) of at least {min_seconds} s "
        "of frames after one untimed frame; orthographic camera azimuth 30, elevation 20, default transfer "
        "presets. `stacks2d` draws at most one slice per voxel along its axis: *planes drawn* says how many.",
        "")
    speed: dict[str, dict[tuple[str, int], list[tuple[int, float]]]] = {}
    quality: dict[str, dict[str, list[tuple[int, float]]]] = {}
    with renderer:
        for volume in ctx.volumes:
            ctx.log(f"[5] {volume.name}")
            handle = renderer.upload(volume.data, (1.0, 1.0, 1.0))
            table = Table(["method, image, planes asked", "planes drawn", "ms / frame", "fps"])
            first = None
            speed[volume.name] = {}
            for size in sizes:
                renderer.resize((size, size))
                for method in ("planes3d", "stacks2d"):
                    for count in plane_counts:
                        seconds = frame_seconds(renderer, handle, camera, method, count, min_seconds, repeat)
                        label = f"{method}, {size}², {count}"
                        first = first or label
                        table.add(label, int(renderer.last["planes"]), seconds * 1e3, 1 / seconds)
                        speed[volume.name].setdefault((method, size), []).append((count, 1 / seconds))
            assert first is not None  # sizes and plane counts are never empty
            table.ratio("ms / frame", first)
            section.table(f"{volume.name}: frames per second against planes and image size", table)

            renderer.resize((error_size, error_size))
            renderer.draw(handle, camera=camera, method="planes3d", planes=reference_planes)
            reference = renderer.read()
            ref_seconds = frame_seconds(renderer, handle, camera, "planes3d", reference_planes, min_seconds, repeat)
            ref_label = f"planes3d, {reference_planes} planes (reference)"
            table = Table(["method, slices / planes", "planes drawn", "ms / frame", "RMSE", "PSNR dB", "SSIM"])
            table.add(ref_label, reference_planes, ref_seconds * 1e3, 0.0, math.inf, 1.0)
            quality[volume.name] = {"stacks2d": [], "planes3d": []}
            for s in slices:
                for method, count in (("stacks2d", s), ("planes3d", 2 * s)):
                    seconds = frame_seconds(renderer, handle, camera, method, count, min_seconds, repeat)
                    renderer.draw(handle, camera=camera, method=method, planes=count)
                    error = image_error(reference, renderer.read())
                    table.add(f"{method}, {s}/{2 * s}", int(renderer.last["planes"]), seconds * 1e3, error.rmse,
                              error.psnr, error.ssim)
                    quality[volume.name][method].append((count, error.psnr))
            table.ratio("ms / frame", ref_label)
            section.table(f"{volume.name}: image error against plane count, {error_size}², against a dense "
                          "render", table,
                          "As the thesis' tables pair them: S slices for `stacks2d`, 2S planes for `planes3d`. "
                          "Error on the displayed RGB in [0, 1] (PSNR peak 1; SSIM as scikit-image's).")
            handle.release()

    def draw(axes: list[Any]) -> None:
        for name, cells in speed.items():
            for (method, size), points in cells.items():
                axes[0].plot([c for c, _ in points], [f for _, f in points], "o-" if method == "planes3d" else "s--",
                             label=f"{name.split(' (')[0]}, {method}, {size}²", markersize=3)
            for method, points in quality[name].items():
                points = [(c, p) for c, p in points if math.isfinite(p)]
                axes[1].plot([c for c, _ in points], [p for _, p in points],
                             "o-" if method == "planes3d" else "s--", label=f"{name.split(' (')[0]}, {method}")
        axes[0].set_xscale("log", base=2)
        axes[0].set_yscale("log")
        axes[0].set_xlabel("planes asked")
        axes[0].set_ylabel("frames per second")
        axes[1].set_xscale("log", base=2)
        axes[1].set_xlabel("planes (planes3d) or slices (stacks2d)")
        axes[1].set_ylabel("image PSNR dB against the dense render")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=5)

    save_plot(ctx, section, "bench-render.png", draw, panels=2,
              title="Rendering: speed against planes, image error against planes")
    section.text(*thesis_tables())
    return section

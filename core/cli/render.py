"""``haarvol render``: one level, or every level as a contact sheet, to a PNG.

Importing this module (to build the parser) loads neither moderngl nor Pillow: the
renderer is imported only when the command runs.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from haarvol.cli.args import add_reader_options, reader_options
from haarvol.errors import InvalidInputError
from haarvol.scene.frames import VIEWS

# haarvol.render.transfer's AUTO and PRESET_CHOICES, not imported: building the parser loads no renderer
AUTO = "auto"
PRESET_CHOICES = (AUTO, "ct", "mri")
AUTO_HELP = ("auto: the modality recorded at encode (else the source's hint, else the value range) picks ct (its "
             "Hounsfield window) for CT, mri over the 0.5th..99.5th percentiles for MR, and mri over the 1st..99.5th "
             "percentiles when unknown")

if TYPE_CHECKING:
    from haarvol.cli.args import Commands
    from haarvol.render.transfer import TransferFunction


def parse_size(text: str) -> tuple[int, int]:
    """``"256x192"`` -> ``(256, 192)`` (width, height); ``"256"`` -> square."""
    parts = text.lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r}: expected WxH, e.g. 256x256") from None
    if len(values) == 1:
        values *= 2
    if len(values) != 2 or min(values) < 1 or max(values) > 8192:
        raise argparse.ArgumentTypeError(f"size {text!r}: expected WxH with 1..8192 pixels each")
    return values[0], values[1]


def _transfer(args: argparse.Namespace) -> tuple[TransferFunction | None, tuple[float, float] | None]:
    """The preset (None: ``auto``, resolved per source by the renderer from its recorded or
    measured values) and the ``--window``/``--center`` that replaces its window."""
    from haarvol.render.transfer import preset

    if (args.window is None) != (args.center is None):
        raise InvalidInputError("--window and --center go together (window width and centre, in data values)")
    window = None if args.window is None else (float(args.window), float(args.center))
    return (None if args.preset == AUTO else preset(args.preset)), window


def run_render(args: argparse.Namespace) -> int:
    """Render ``args.source`` (a store, a volume file or ``phantom:N``) to ``args.output``."""
    from haarvol.render.camera import Camera
    from haarvol.render.gl import Renderer
    from haarvol.render.sheet import contact_sheet, render_levels, save_png

    if args.view is not None and (args.azimuth is not None or args.elevation is not None):
        raise InvalidInputError(f"--view {args.view} sets the camera's direction: give it or --azimuth/--elevation, "
                                "not both")
    azimuth = 30.0 if args.azimuth is None else args.azimuth
    elevation = 20.0 if args.elevation is None else args.elevation
    camera = Camera(azimuth=azimuth, elevation=elevation,
                    projection="perspective" if args.perspective else "orthographic", zoom=args.zoom)
    transfer, window = _transfer(args)
    output = Path(args.output)
    if output.suffix.lower() != ".png":
        raise InvalidInputError(f"{output}: the output must be a .png file")
    level = 0 if args.all_levels or args.level is None else args.level
    with Renderer(args.size) as renderer:
        renders = render_levels(args.source, renderer, camera=camera, transfer=transfer, method=args.method,
                                planes=args.planes, level=level, every=args.all_levels, window=window,
                                options=reader_options(args), view=args.view)
        planes = renderer.last.get("planes")
        device = renderer.device
        used = renderer.last["transfer"]
    low, high = used.window_ends()
    print(f"transfer function: {used.name}, window {low:g} .. {high:g}")
    if args.all_levels:
        name = Path(str(args.source).rstrip("/")).name or str(args.source)
        direction = f"view {args.view}" if args.view else f"az {azimuth:g} el {elevation:g}"
        title = f"{name}: {args.method}, {planes} planes, {direction}, PSNR / SSIM against level 0"
        contact_sheet(renders, title=title).save(output)
        print(f"rendered {len(renders)} levels of {args.source} with {args.method} ({planes} planes at level 0) "
              f"on {device}")
        print("| level | shape | bytes | render s | max abs | RMSE | PSNR dB | SSIM |")
        print("|---|---|---|---|---|---|---|---|")
        for r in renders:
            e = r.error
            assert e is not None  # every level is compared with level 0
            psnr = "inf" if math.isinf(e.psnr) else f"{e.psnr:.2f}"
            print(f"| {r.level} | {'x'.join(map(str, r.shape[:3]))} | {r.nbytes:,} | {r.seconds:.3f} | "
                  f"{e.max_abs:.4g} | {e.rmse:.4g} | {psnr} | {e.ssim:.4f} |")
        print(f"wrote the contact sheet {output}")
        return 0
    last = renders[-1]
    save_png(last.image, output)
    print(f"wrote {output}: level {last.level} {'x'.join(map(str, last.shape[:3]))} ({last.nbytes:,} bytes), "
          f"{args.method} with {planes} planes, {args.size[0]}x{args.size[1]} in {last.seconds:.2f} s on {device}")
    return 0


def add_render(commands: Commands) -> None:
    """``haarvol render STORE_OR_FILE -o PNG``."""
    render = commands.add_parser(
        "render", help="render a store or volume headless to a PNG (one level, or a contact sheet of all)",
        description="Render STORE_OR_FILE with the thesis' texture-slicing methods on an offscreen EGL context.")
    render.add_argument("source", metavar="STORE_OR_FILE", help="a haarvol store, a volume file or phantom:N")
    which = render.add_mutually_exclusive_group()
    which.add_argument("--level", type=int, default=None, help="the level to render (default 0, full resolution)")
    which.add_argument("--all-levels", action="store_true",
                       help="render every level into a contact sheet annotated with level, bytes and PSNR")
    render.add_argument("--method", choices=("planes3d", "stacks2d"), default="planes3d",
                        help="view-aligned planes through a 3-D texture, or the facing stack of 2-D slices")
    render.add_argument("--preset", choices=PRESET_CHOICES, default=AUTO,
                        help=f"transfer function (default {AUTO}); {AUTO_HELP}".replace("%", "%%"))
    render.add_argument("--window", type=float, default=None, help="window width, in data values (with --center)")
    render.add_argument("--center", type=float, default=None, help="window centre (level), in data values")
    render.add_argument("--azimuth", type=float, default=None, help="degrees in the x-y plane from +x (default 30)")
    render.add_argument("--elevation", type=float, default=None, help="degrees towards +z, the up axis (default 20)")
    render.add_argument("--view", choices=tuple(VIEWS), default=None,
                        help="look from this side of the patient towards the centre, superior up (anterior up from "
                             "superior or inferior), in the source's world frame; a source without one is refused")
    render.add_argument("--perspective", action="store_true", help="perspective instead of orthographic")
    render.add_argument("--zoom", type=float, default=1.0, help="magnification (default 1: the volume always fits)")
    render.add_argument("--planes", type=int, default=None,
                        help="planes (planes3d; default one per voxel of depth) or slices (stacks2d; default all)")
    render.add_argument("--size", type=parse_size, default=(256, 256), metavar="WxH", help="image size (256x256)")
    render.add_argument("-o", "--output", required=True, help="the .png to write")
    add_reader_options(render)
    render.set_defaults(run=run_render)

"""The ``haarvol`` command."""


from __future__ import annotations
import argparse
import math
import sys
import time
from typing import TYPE_CHECKING, Sequence
import numpy as np
from . import __version__
from .errors import HaarvolError
from .haar import Decomposition, compiled_kernel_available, forward, inverse
from .metrics import LevelFigures, error_stats, expand
from .plan import MODES, max_levels


if TYPE_CHECKING:
    from .store import StoreMeta


__all__ = ["main", "level_figures"]


def _parser() -> argparse.ArgumentParser:
    from .export import add_export_command, argparse_type, parse_roi

    roi_type = argparse_type(parse_roi)
    parser = argparse.ArgumentParser(
        prog="haarvol",
        description="Progressive, out-of-core 3-D Haar wavelet volumes: coarse preview first, exact at the end.",
    )
    parser.add_argument("--version", action="version", version=f"haarvol {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    transform = commands.add_parser(
        "transform",
        help="transform a volume, print bytes and error per level, verify the exact round trip",
        description="Transform SOURCE (.nii, .nii.gz, .npy or phantom:N) and report every level.",
    )
    transform.add_argument("source", help="volume file, or phantom:N / phantom:ZxYxX for the synthetic CT phantom")
    transform.add_argument("--levels", type=int, default=None, help="number of cycles (default: the maximum)")
    transform.add_argument("--mode", choices=MODES, default="lossless")
    transform.set_defaults(run=_transform)

    info = commands.add_parser("info", help="describe a volume file: format, shape, dtype, spacing, value range",
                               description="Describe PATH; the value range is computed out-of-core.")
    info.add_argument("path", help="volume file or DICOM folder")
    info.add_argument("--json", action="store_true", help="print JSON for machines")
    info.add_argument("--memory-budget", type=parse_bytes, default=None, metavar="SIZE",
                      help="page-cache budget, e.g. 256M (default: 1/8 of RAM)")
    info.set_defaults(run=_info)

    convert = commands.add_parser("convert", help="convert a volume between formats, slab by slab",
                                  description="Convert SOURCE to DESTINATION; formats follow the extensions.")
    convert.add_argument("source")
    convert.add_argument("destination", help="a .vols, .volb, .volc, .hdr (+ .raw), .npy or .nii path")
    convert.add_argument("--memory-budget", type=parse_bytes, default=None, metavar="SIZE",
                         help="page-cache budget, e.g. 256M (default: 1/8 of RAM)")
    convert.set_defaults(run=_convert)

    encode = commands.add_parser("encode", help="encode a volume into a progressive Haar store (Zarr v3)",
                                 description="Encode SOURCE into STORE (a folder or an fsspec URL), brick by brick.")
    encode.add_argument("source")
    encode.add_argument("store")
    encode.add_argument("--levels", type=int, default=None, help="cycles (default: coarsest level <= 32 voxels)")
    encode.add_argument("--mode", choices=MODES, default="lossless")
    encode.add_argument("--chunk", type=int, default=None, help="level-1 chunk edge; bricks are twice that")
    encode.add_argument("--memory-budget", type=parse_bytes, default=None, metavar="SIZE")
    encode.add_argument("--workers", type=int, default=None, help="encode on a local Dask cluster of N processes")
    encode.add_argument("--scheduler", default=None, help="encode on the Dask scheduler at ADDRESS")
    encode.add_argument("--overwrite", action="store_true", help="replace an existing store")
    encode.add_argument("--codec", choices=("blosc", "coef"), default="blosc",
                        help="chunk codec: blosc (Blosc zstd, fast to decode; default) or coef (context-adaptive "
                             "range coding: 5-30%% smaller, about 10x slower to decode; docs/BENCHMARKS.md section 7)")
    encode.add_argument("--max-error", type=float, default=None, metavar="E",
                        help="lossy: every voxel of the reconstruction within E of the source (default: exact)")
    encode.add_argument("--resume", action="store_true",
                        help="finish an interrupted encode of STORE (same source and options); byte-identical result")
    encode.set_defaults(run=_encode)

    stream = commands.add_parser("stream", help="stream a store level by level, printing bytes, time and error",
                                 description="Refine STORE coarse to fine and report every level.")
    stream.add_argument("store")
    stream.add_argument("--level", type=int, default=None, help="target level (default 0, full resolution)")
    stream.add_argument("--roi", type=roi_type, default=None, help="z0:z1,y0:y1,x0:x1 in full-resolution voxels")
    stream.set_defaults(run=_stream)

    decode = commands.add_parser("decode", help="reconstruct a level (or a region of it) into a volume file")
    decode.add_argument("store")
    decode.add_argument("--level", type=int, default=0)
    decode.add_argument("--roi", type=roi_type, default=None, help="z0:z1,y0:y1,x0:x1 in full-resolution voxels")
    decode.add_argument("-o", "--output", required=True, help="a .vols, .volb, .volc, .hdr, .npy, .nii or .tif path")
    decode.set_defaults(run=_decode)

    serve = commands.add_parser("serve", help="serve a store read-only over HTTP (loopback by default)")
    serve.add_argument("store")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default: loopback only)")
    serve.set_defaults(run=_serve)

    verify = commands.add_parser("verify", help="check every chunk and the metadata of a store; exit 0 ok, "
                                 "1 damaged, 3 incomplete", description="Verify STORE (a folder or a URL): "
                                 "every checksum, chunk and level's metadata; report what is damaged.")
    verify.add_argument("store")
    verify.add_argument("--json", action="store_true", help="print the report as JSON")
    verify.set_defaults(run=_verify)

    # `haarvol bench`: haarvol.bench and its heavy backends load only when it runs
    def _bench(args: argparse.Namespace) -> int:
        from .bench import run as run_bench

        run_bench(args.output, quick=args.quick, only=args.only)
        return 0

    bench = commands.add_parser(
        "bench", help="measure every benchmark figure into one markdown report with PNG plots",
        description="Rate/distortion, speed/error, the transform, out-of-core encoding, rendering, Blender, "
                    "the coefficient codec, the error-bounded lossy mode, paged access and scene exports, each "
                    "compared side by side in one run; plots are written beside the report.")
    bench.add_argument("--quick", action="store_true", help="every section on tiny inputs (about a minute)")
    bench.add_argument("-o", "--output", default="docs/BENCHMARKS.md", help="the report (default docs/BENCHMARKS.md)")
    bench.add_argument("--only", nargs="+", default=None, metavar="SECTION",
                       help="run only these sections: rate speed transform outofcore render blender codec lossy "
                            "read export")
    bench.set_defaults(run=_bench)

    # `haarvol render` (haarvol[render]): the work is in haarvol.render.command, imported
    # only when the command runs, so the other commands never load moderngl or Pillow and
    # building this parser never imports haarvol.render.
    def _render(args: argparse.Namespace) -> int:
        from .render.command import run_render

        return run_render(args)

    def parse_size(text: str) -> tuple[int, int]:
        from .render.command import parse_size as parse

        return parse(text)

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
    render.add_argument("--preset", choices=("ct", "mri"), default=None,
                        help="transfer function (default: ct for data with negative values, else mri)")
    render.add_argument("--window", type=float, default=None, help="window width, in data values (with --center)")
    render.add_argument("--center", type=float, default=None, help="window centre (level), in data values")
    render.add_argument("--azimuth", type=float, default=30.0, help="degrees in the x-y plane from +x (default 30)")
    render.add_argument("--elevation", type=float, default=20.0, help="degrees towards +z, the up axis (default 20)")
    render.add_argument("--perspective", action="store_true", help="perspective instead of orthographic")
    render.add_argument("--zoom", type=float, default=1.0, help="magnification (default 1: the volume always fits)")
    render.add_argument("--planes", type=int, default=None,
                        help="planes (planes3d; default one per voxel of depth) or slices (stacks2d; default all)")
    render.add_argument("--size", type=parse_size, default=(256, 256), metavar="WxH", help="image size (256x256)")
    render.add_argument("-o", "--output", required=True, help="the .png to write")
    render.set_defaults(run=_render)

    add_export_command(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.run(args)
    except HaarvolError as exc:
        print(f"haarvol {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

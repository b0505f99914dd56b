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


def level_figures(data: np.ndarray, decomposition: Decomposition) -> list[LevelFigures]:
    """Bytes, reconstruction seconds and voxel error of every level, coarsest first."""
    p = decomposition.plan
    figures = []
    cumulative = 0
    for level in range(p.levels, -1, -1):
        added = p.approx_nbytes(p.levels) if level == p.levels else p.detail_nbytes(level + 1)
        cumulative += added
        start = time.perf_counter()
        approx = inverse(decomposition, level)
        seconds = time.perf_counter() - start
        factors = tuple(1 << level if axis in p.axes else 1 for axis in range(len(p.shape)))
        stats = error_stats(data, expand(approx, p.shape, factors))
        figures.append(LevelFigures(level, p.approx_shape(level), added, cumulative, seconds, stats))
    return figures


def _format_table(figures: list[LevelFigures], raw_nbytes: int, voxels: int) -> str:
    rows = [
        "| level | shape | bytes added | cumulative bytes | bits/voxel | % of raw | reconstruct s | max abs err | RMSE | PSNR dB |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in figures:
        psnr = "inf" if math.isinf(f.error.psnr) else f"{f.error.psnr:.2f}"
        rows.append(
            f"| {f.level} | {'x'.join(map(str, f.shape))} | {f.level_nbytes:,} | {f.cumulative_nbytes:,} | "
            f"{8 * f.cumulative_nbytes / voxels:.3f} | {100 * f.cumulative_nbytes / raw_nbytes:.1f} | "
            f"{f.seconds:.4f} | {f.error.max_abs:.6g} | {f.error.rmse:.6g} | {psnr} |"
        )
    return "\n".join(rows)


def _transform(args: argparse.Namespace) -> int:
    from .io.registry import open_volume

    volume = open_volume(args.source)
    data = volume[...]
    levels = max_levels(data.shape) if args.levels is None else args.levels
    print(f"source: {args.source} ({volume.source.format})")
    print(f"shape (z, y, x): {data.shape}  dtype: {data.dtype}  spacing (dz, dy, dx): {volume.spacing}")
    print(f"levels: {levels}  mode: {args.mode}  kernel: {'compiled' if compiled_kernel_available() else 'numpy'}")
    start = time.perf_counter()
    decomposition = forward(data, levels, mode=args.mode)
    seconds = time.perf_counter() - start
    p = decomposition.plan
    print(f"forward: {seconds:.4f} s ({data.nbytes / seconds / 1e6:.0f} MB/s); "
          f"coefficients: approx {p.approx_dtype}, details {p.detail_dtype} (uncompressed)")
    figures = level_figures(data, decomposition)
    print(_format_table(figures, data.nbytes, data.size))
    restored = inverse(decomposition, 0)
    exact = restored.dtype == data.dtype and np.array_equal(
        restored.view(np.uint8).ravel(), np.ascontiguousarray(data).view(np.uint8).ravel()
    )
    if args.mode == "lossless":
        print(f"round trip: {'exact, bit for bit' if exact else 'NOT EXACT'}")
        return 0 if exact else 1
    stats = figures[-1].error
    print(f"round trip (average mode, float64): max abs error {stats.max_abs:.3g}, RMSE {stats.rmse:.3g}")
    return 0


_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_bytes(text: str) -> int:
    """``"512M"``, ``"2G"``, ``"1048576"`` -> bytes (binary units)."""
    value = text.strip().upper().removesuffix("IB").removesuffix("B")
    unit = value[-1:] if value[-1:] in _UNITS else ""
    try:
        number = float(value[: len(value) - len(unit)])
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (use e.g. 256M or 2G)") from None
    if number <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return int(number * _UNITS[unit])


def _describe(proxy) -> dict:
    source = proxy.source
    return {
        "path": source.name,
        "format": source.format,
        "shape": list(source.shape),
        "axes": "zyxc" if source.channels > 1 else "zyx",
        "dtype": str(source.dtype),
        "channels": source.channels,
        "bit_depths": list(getattr(source, "bit_depths", ())) or None,
        "spacing": list(source.spacing),
        "nbytes": int(proxy.nbytes),
    }


def _is_store(path: str) -> bool:
    from pathlib import Path

    if "://" in path and not path.startswith("file://"):
        return True
    return (Path(path.removeprefix("file://")) / "zarr.json").is_file()


def _values_line(meta: StoreMeta) -> str:
    """How a store's values relate to the source: exact, or within the lossy mode's bound."""
    q = meta.quantizer
    if q is None:
        return "values: exact (lossless)" if meta.mode == "lossless" else "values: float64 averages (average mode)"
    return (f"values: lossy, every voxel within max error {q.max_error:g} (step {q.step:g}, {q.index_dtype} "
            f"indices, {q.exceptions:,} voxels stored exactly)")


def _store_info(args: argparse.Namespace) -> int:
    import json

    from .stream import open_store

    store = open_store(args.path)
    meta = store.meta
    info = {"path": args.path, "format": "haarvol store", **meta.to_attrs()}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"store: {args.path} (format {meta.format_version}, source {meta.source})")
    print(f"shape (z, y, x{', c' if meta.channels > 1 else ''}): {meta.shape}  dtype: {meta.dtype}  "
          f"spacing: {meta.spacing}  mode: {meta.mode}")
    print(f"levels: {meta.levels}  brick: {meta.brick}  codec: {meta.codec.to_dict()}")
    print(_values_line(meta))
    raw = math.prod(meta.shape) * meta.dtype.itemsize
    print("| level | shape | stored bytes | cumulative | bits/voxel | max abs err | RMSE | PSNR dB |")
    print("|---|---|---|---|---|---|---|---|")
    cumulative = 0
    voxels = math.prod(meta.shape)
    for level in meta.level_info:
        cumulative += level.stored_bytes
        psnr = "inf" if math.isinf(level.psnr) else f"{level.psnr:.2f}"
        print(f"| {level.level} | {'x'.join(map(str, level.shape))} | {level.stored_bytes:,} | {cumulative:,} | "
              f"{8 * cumulative / voxels:.3f} | {level.max_abs:.6g} | {level.rmse:.6g} | {psnr} |")
    print(f"raw volume: {raw:,} bytes; store: {cumulative:,} bytes ({100 * cumulative / raw:.1f}%)")
    return 0


def _info(args: argparse.Namespace) -> int:
    import json

    from .io.registry import open_volume

    if _is_store(args.path):
        return _store_info(args)
    from .volumeops import stderr_progress, value_range

    proxy = open_volume(args.path, budget=args.memory_budget)
    info = _describe(proxy)
    progress = stderr_progress("info: value range", 256 << 20, info["nbytes"])
    found = value_range(proxy.source, budget=args.memory_budget, progress=progress)
    info["min"], info["max"], info["non_finite"] = list(found.minimum), list(found.maximum), found.non_finite
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    for key in ("path", "format", "shape", "axes", "dtype", "channels", "bit_depths", "spacing", "nbytes",
                "min", "max", "non_finite"):
        if info[key] is not None:
            print(f"{key:>10}: {info[key]}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from .io.registry import open_volume
    from .volumeops import convert, stderr_progress

    proxy = open_volume(args.source, budget=args.memory_budget)
    progress = stderr_progress("convert", 256 << 20, proxy.nbytes)
    start = time.perf_counter()
    target = convert(proxy.source, args.destination, budget=args.memory_budget, progress=progress,
                     source_paths=[args.source])
    seconds = time.perf_counter() - start
    print(f"wrote {target} ({proxy.nbytes:,} bytes of voxels in {seconds:.2f} s)")
    return 0


def _encode(args: argparse.Namespace) -> int:
    from .encoder import encode
    from .store import CoefCodec, StoreCodec
    from .volumeops import stderr_progress

    start = time.perf_counter()
    meta = encode(args.source, args.store, levels=args.levels, mode=args.mode, chunk=args.chunk,
                  budget=args.memory_budget, workers=args.workers, scheduler=args.scheduler,
                  overwrite=args.overwrite, resume=args.resume, max_error=args.max_error,
                  codec=CoefCodec() if args.codec == "coef" else StoreCodec(),
                  progress=stderr_progress("encode", 0, 1) if sys.stderr.isatty() else None)
    seconds = time.perf_counter() - start
    raw = math.prod(meta.shape) * meta.dtype.itemsize
    stored = sum(i.stored_bytes for i in meta.level_info)
    print(f"encoded {args.source} -> {args.store}: {meta.levels} levels, brick {meta.brick}, "
          f"{stored:,} bytes ({100 * stored / raw:.1f}% of {raw:,} raw) in {seconds:.2f} s "
          f"({raw / seconds / 1e6:.1f} MB/s)")
    print(_values_line(meta))
    return 0


def _stream(args: argparse.Namespace) -> int:
    from .stream import open_store

    start = time.perf_counter()
    store = open_store(args.store)
    opened = time.perf_counter() - start
    request = store.request(args.level, roi=args.roi)
    print(f"opened {args.store} in {opened:.4f} s: {store.levels} levels, shape {store.shape}; "
          f"streaming to level {request.level}, region {list(zip(request.lo, request.hi))}")
    print(_values_line(store.meta))
    print("| level | shape | bytes fetched | chunks | seconds | max abs err | RMSE | PSNR dB |")
    print("|---|---|---|---|---|---|---|---|")
    for result in store.refine(request):
        stored = result.stored
        psnr = "inf" if math.isinf(stored.psnr) else f"{stored.psnr:.2f}"
        print(f"| {result.level} | {'x'.join(map(str, result.data.shape))} | {result.bytes_fetched:,} | "
              f"{result.chunks_read} | {result.seconds:.4f} | {stored.max_abs:.6g} | {stored.rmse:.6g} | {psnr} |")
    return 0


def _decode(args: argparse.Namespace) -> int:
    from .source import ArraySource
    from .stream import open_store
    from .volumeops import convert

    store = open_store(args.store)
    request = store.request(args.level, roi=args.roi)
    result = None
    for result in store.refine(request):
        pass
    assert result is not None
    scale = 1 << result.level
    spacing = tuple(s * scale for s in store.spacing)
    target = convert(ArraySource(result.data, spacing=spacing, name=args.store), args.output)
    print(f"wrote level {result.level} {result.data.shape} to {target} ({result.bytes_fetched:,} bytes fetched); "
          f"{_values_line(store.meta)}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    from .serve import make_server

    server = make_server(args.store, args.host, args.port, verbose=True)
    host, port = server.server_address[:2]
    print(f"serving {args.store} read-only at http://{host}:{port}/ (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def _verify(args: argparse.Namespace) -> int:
    import json

    from .verify import verify

    report = verify(args.store)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        unfinished = " (the encode did not finish)" if report.status == "incomplete" else ""
        print(f"{report.url}: {report.status}: {report.arrays_checked} arrays, {report.chunks_checked} of "
              f"{report.chunks_expected} chunks verified ({report.bytes_checked:,} bytes), "
              f"{report.chunks_missing} missing{unfinished}")
        for problem in report.problems:
            print(f"  {problem.key}: {problem.what}")
    return {"ok": 0, "damaged": 1, "incomplete": 3}[report.status]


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

"""TODO docstring."""

from __future__ import annotations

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

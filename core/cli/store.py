"""The store commands: ``encode``, ``stream``, ``decode``, ``serve`` and ``verify``."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import deque

from haarvol.cli.args import Commands, add_json, add_memory_budget, add_reader_options, add_roi, reader_options
from haarvol.cli.progress import stderr_progress
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.registry import codec_classes, codec_for_cli, codec_names
from haarvol.encoder.runner import encode
from haarvol.errors import FormatError, InvalidInputError, NetworkError
from haarvol.io.sources.writers import WRITE_FORMATS
from haarvol.metrics import ErrorStats, error_stats, expand
from haarvol.store.bytes import is_store, open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.store.meta import LevelInfo, StoreMeta
from haarvol.store.serve import is_loopback, make_server, server_url
from haarvol.store.verify import verify
from haarvol.stream.refine import open_store
from haarvol.stream.requests import LevelResult, Request
from haarvol.transform.plan import MODES
from haarvol.volume.geometry import shortest
from haarvol.volume.ops import convert
from haarvol.volume.source import ArraySource
from haarvol.volume.stats import SAMPLE_STEP

DEFAULT_CODEC = StoreCodec.cli_name


def _codec_help() -> str:
    """``--codec``'s help: every registered codec, in its own words."""
    choices = [f"{c.cli_name} ({c.cli_help}{'; default' if c.cli_name == DEFAULT_CODEC else ''})"
               for c in codec_classes()]
    listed = f"{', '.join(choices[:-1])} or {choices[-1]}" if len(choices) > 1 else choices[0]
    return f"chunk codec: {listed}".replace("%", "%%")  # argparse %-formats help


def _values_line(meta: StoreMeta) -> str:
    """How a store's values relate to the source: exact, or within the lossy mode's bound."""
    q = meta.quantizer
    if q is None:
        return "values: exact (lossless)" if meta.mode == "lossless" else "values: float64 averages (average mode)"
    return (f"values: lossy, every voxel within max error {q.max_error:g} ({q.describe()}, {q.exceptions:,} "
            "voxels stored exactly)")


def _recorded_lines(meta: StoreMeta) -> list[str]:
    """The modality and the value statistics the encoder recorded, as ``info`` prints them."""
    if meta.values is None or meta.modality is None:
        return ["modality and value range: not recorded (a store written before they were); auto presets take "
                "them from the data"]
    stats = meta.values
    lines = [f"modality: {meta.modality.name} ({meta.modality.reason})"]
    how = "exact histogram" if stats.exact else f"from a 1/{SAMPLE_STEP ** 3} sample"
    non_finite = f"; {stats.non_finite:,} NaN or infinite" if stats.non_finite else ""
    if stats.minimum is None or stats.maximum is None:
        lines.append(f"value range: no finite value{non_finite}")
        return lines
    shown = ", ".join(f"p{q:g} {stats.percentile(q):g}" for q in (0.5, 1.0, 99.5))
    lines.append(f"value range: {stats.minimum:g} .. {stats.maximum:g} ({shown}; {how}{non_finite})")
    return lines


def _store_info(args: argparse.Namespace) -> int:
    store = open_store(args.path)
    meta = store.meta
    info = {"path": args.path, "format": "haarvol store", **meta.to_attrs(), "geometry": meta.geometry.summary()}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"store: {args.path} (format {meta.format_version}, source {meta.source})")
    spacing = ", ".join(shortest(s) for s in meta.spacing)
    print(f"shape (z, y, x{', c' if meta.channels > 1 else ''}): {meta.shape}  dtype: {meta.dtype}  "
          f"spacing (dz, dy, dx): ({spacing}) mm  mode: {meta.mode}")
    for label, text in meta.geometry.describe():
        print(f"{label}: {text}")
    print(f"levels: {meta.levels}  brick: {meta.brick}  codec: {meta.codec.to_dict()}")
    print(_values_line(meta))
    for line in _recorded_lines(meta):
        print(line)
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
    start = time.perf_counter()
    meta = encode(args.source, args.store, levels=args.levels, mode=args.mode, chunk=args.chunk,
                  budget=args.memory_budget, workers=args.workers, scheduler=args.scheduler,
                  overwrite=args.overwrite, resume=args.resume, max_error=args.max_error,
                  reader_options=reader_options(args),
                  codec=codec_for_cli(args.codec),
                  progress=stderr_progress("encode", 0, 1))
    seconds = time.perf_counter() - start
    raw = math.prod(meta.shape) * meta.dtype.itemsize
    stored = sum(i.stored_bytes for i in meta.level_info)
    print(f"encoded {args.source} -> {args.store}: {meta.levels} levels, brick {meta.brick}, "
          f"{stored:,} bytes ({100 * stored / raw:.1f}% of {raw:,} raw) in {seconds:.2f} s "
          f"({raw / seconds / 1e6:.1f} MB/s)")
    print(_values_line(meta))
    return 0


def _stream(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    store = open_store(args.store)
    opened = time.perf_counter() - start
    request = store.request(args.level, roi=_inside(args.roi, store.meta.spatial_shape))
    print(f"opened {args.store} in {opened:.4f} s: {store.levels} levels, shape {store.shape}; "
          f"streaming to level {request.level}, region {list(zip(request.lo, request.hi))}")
    print(_values_line(store.meta))
    whole = tuple(request.lo) == (0, 0, 0) and tuple(request.hi) == tuple(store.shape[:3])
    results = list(store.refine(request)) if not whole else None
    region = None if results is None else _region_errors(store.meta, request, results)
    if region is None:
        scope = "the whole volume's" if whole else "the whole volume's (the region's need an exact level 0)"
        print(f"error: {scope}, from the store's level figures")
    else:
        print("error: the region's, measured against its exact level 0")
    print("| level | shape | bytes fetched | chunks | seconds | max abs err | RMSE | PSNR dB |")
    print("|---|---|---|---|---|---|---|---|")
    for index, result in enumerate(results if results is not None else store.refine(request)):
        error: ErrorStats | LevelInfo = result.stored if region is None else region[index]
        print(f"| {result.level} | {'x'.join(map(str, result.data.shape))} | {result.bytes_fetched:,} | "
              f"{result.chunks_read} | {result.seconds:.4f} | {error.max_abs:.6g} | {error.rmse:.6g} | "
              f"{_psnr(error.psnr)} |")
    return 0


def _inside(roi: tuple[tuple[int, int], ...] | None, shape: tuple[int, int, int]
            ) -> tuple[tuple[int, int], ...] | None:
    """``--roi`` as given, refused where it reaches past the volume (the API clamps; a
    user who typed a stop past the axis asked for voxels that do not exist)."""
    if roi is not None:
        for axis, ((_, stop), length) in enumerate(zip(roi, shape)):
            if stop > length:
                raise InvalidInputError(f"--roi: {'zyx'[axis]} stop {stop} is past the axis, whose length is "
                                        f"{length} (voxels 0..{length - 1})")
    return roi


def _psnr(value: float) -> str:
    return ("inf" if value > 0 else "-inf") if math.isinf(value) else f"{value:.2f}"


def _region_errors(meta: StoreMeta, request: Request, results: list[LevelResult]) -> list[ErrorStats] | None:
    """Each level's error over the requested region, against the region at level 0 when
    that is the source's exact voxels (a lossless store streamed to level 0); else None."""
    final = results[-1]
    if final.level != 0 or meta.quantizer is not None or meta.mode != "lossless":
        return None
    size = tuple(b - a for a, b in zip(request.lo, request.hi))
    reference = final.data[tuple(slice(a - o, a - o + n) for a, o, n in zip(request.lo, final.lo, size))]
    errors = []
    for result in results:
        scale = 1 << result.level
        offset = tuple(a - o * scale for a, o in zip(request.lo, result.lo))
        factors = (scale,) * 3 + (1,) * (result.data.ndim - 3)
        shape = tuple(o + n for o, n in zip(offset, size)) + result.data.shape[3:]
        grown = expand(result.data, shape, factors)
        errors.append(error_stats(reference, grown[tuple(slice(o, None) for o in offset)]))
    return errors


def _decode(args: argparse.Namespace) -> int:
    store = open_store(args.store)
    request = store.request(args.level, roi=_inside(args.roi, store.meta.spatial_shape))
    last = deque(store.refine(request), maxlen=1)  # the target level; no intermediate results kept
    assert last, "a refinement yields at least its coarsest level"
    result = last[0]
    scale = 1 << result.level
    dz, dy, dx = store.spacing
    # the level's world frame, shifted to the region's first voxel: the output lies where the store's voxels do
    geometry = store.geometry.level(result.level).translated(result.lo)
    target = convert(ArraySource(result.data, spacing=(dz * scale, dy * scale, dx * scale), name=args.store),
                     args.output, geometry=geometry)
    if result.level == 0:
        values = _values_line(store.meta)
    else:
        stored = result.stored
        values = (f"values: a level-{result.level} preview, not the exact data (whole volume: max abs error "
                  f"{stored.max_abs:.6g}, RMSE {stored.rmse:.6g}, PSNR {_psnr(stored.psnr)} dB)")
    print(f"wrote level {result.level} {result.data.shape} to {target} ({result.bytes_fetched:,} bytes fetched); "
          f"{values}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    server = make_server(args.store, args.host, args.port, verbose=True)
    host = server.server_address[0]
    assert isinstance(host, str)  # an IPv4 or IPv6 server's host is a str
    if not is_loopback(host):
        print(f"haarvol serve: warning: {host} is reachable from other machines; the store is readable by "
              "anyone who can reach it", file=sys.stderr)
    if not read_group_meta(open_byte_store(args.store)).complete:
        print(f"haarvol serve: warning: {args.store} is incomplete (its encode did not finish); readers will "
              "refuse it until `haarvol encode --resume` completes it", file=sys.stderr)
    print(f"serving {args.store} read-only at {server_url(server)}/ (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def _verify(args: argparse.Namespace) -> int:
    _refuse_absent(args.store)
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


def _refuse_absent(url: str) -> None:
    """Nothing there (no such folder, no answer from the host) is an error, not a damaged
    store: verify reports damage only of a store it could reach."""
    if not is_store(url) and not os.path.lexists(url.removeprefix("file://")):
        raise InvalidInputError(f"{url}: no such store (nothing at that path)")
    store = open_byte_store(url)
    try:
        store.get("zarr.json")
    except NetworkError as exc:
        raise InvalidInputError(f"{url}: cannot reach the store: {exc}") from None
    except FormatError:  # an unreadable root document: verify reports it as damage
        pass


def add_encode(commands: Commands) -> None:
    """``haarvol encode SOURCE STORE``."""
    encode = commands.add_parser("encode", help="encode a volume into a progressive Haar store (Zarr v3)",
                                 description="Encode SOURCE into STORE (a folder or an fsspec URL), brick by brick.")
    encode.add_argument("source")
    encode.add_argument("store")
    encode.add_argument("--levels", type=int, default=None, help="cycles (default: coarsest level <= 32 voxels)")
    encode.add_argument("--mode", choices=MODES, default="lossless")
    encode.add_argument("--chunk", type=int, default=None, help="level-1 chunk edge; bricks are twice that")
    add_memory_budget(encode)
    encode.add_argument("--workers", type=int, default=None, help="encode on a local Dask cluster of N processes")
    encode.add_argument("--scheduler", default=None, help="encode on the Dask scheduler at ADDRESS")
    encode.add_argument("--overwrite", action="store_true", help="replace an existing store")
    encode.add_argument("--codec", choices=codec_names(), default=DEFAULT_CODEC, help=_codec_help())
    encode.add_argument("--max-error", type=float, default=None, metavar="E",
                        help="lossy: every voxel of the reconstruction within E of the source (default: exact)")
    encode.add_argument("--resume", action="store_true",
                        help="finish an interrupted encode of STORE (same source and options); byte-identical result")
    add_reader_options(encode)
    encode.set_defaults(run=_encode)


def add_stream(commands: Commands) -> None:
    """``haarvol stream STORE``."""
    stream = commands.add_parser("stream", help="stream a store level by level, printing bytes, time and error",
                                 description="Refine STORE coarse to fine and report every level.")
    stream.add_argument("store")
    stream.add_argument("--level", type=int, default=None, help="target level (default 0, full resolution)")
    add_roi(stream)
    stream.set_defaults(run=_stream)


def add_decode(commands: Commands) -> None:
    """``haarvol decode STORE -o FILE``."""
    decode = commands.add_parser("decode", help="reconstruct a level (or a region of it) into a volume file")
    decode.add_argument("store")
    decode.add_argument("--level", type=int, default=0)
    add_roi(decode)
    decode.add_argument("-o", "--output", required=True, help="a format haarvol writes: " + WRITE_FORMATS.as_help())
    decode.set_defaults(run=_decode)


def add_serve(commands: Commands) -> None:
    """``haarvol serve STORE``."""
    serve = commands.add_parser("serve", help="serve a store read-only over HTTP (loopback by default)")
    serve.add_argument("store")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--host", default="127.0.0.1", help="address to bind (default: loopback only)")
    serve.set_defaults(run=_serve)


def add_verify(commands: Commands) -> None:
    """``haarvol verify STORE``."""
    verify = commands.add_parser("verify", help="check every chunk and the metadata of a store; exit 0 ok, "
                                 "1 damaged, 3 incomplete", description="Verify STORE (a folder or a URL): "
                                 "every checksum, chunk and level's metadata; report what is damaged.")
    verify.add_argument("store")
    add_json(verify, "print the report as JSON")
    verify.set_defaults(run=_verify)

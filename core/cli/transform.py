"""``haarvol transform``: the in-memory transform of a volume, its figures per level and
the exact round trip."""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.cli.args import Commands, add_reader_options, reader_options
from haarvol.io.sources.formats import READ_FORMATS, open_volume
from haarvol.metrics import LevelFigures, error_stats, expand
from haarvol.transform.haar import Decomposition, compiled_kernel_available, forward, inverse
from haarvol.transform.plan import MODES, max_levels


def level_figures(data: NDArray[Any], decomposition: Decomposition) -> list[LevelFigures]:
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
        "| level | shape | bytes added | cumulative bytes | bits/voxel | % of raw | reconstruct s | max abs err "
        "| RMSE | PSNR dB |",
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
    volume = open_volume(args.source, budget=None, **reader_options(args))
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


def add_transform(commands: Commands) -> None:
    """``haarvol transform SOURCE``."""
    transform = commands.add_parser(
        "transform",
        help="transform a volume, print bytes and error per level, verify the exact round trip",
        description="Transform SOURCE (any volume haarvol reads: " + READ_FORMATS.as_help() + ") in memory "
                    "and report every level.",
    )
    transform.add_argument("source", help="volume file, or phantom:N / phantom:ZxYxX for the synthetic CT phantom")
    transform.add_argument("--levels", type=int, default=None, help="number of cycles (default: the maximum)")
    transform.add_argument("--mode", choices=MODES, default="lossless")
    add_reader_options(transform)
    transform.set_defaults(run=_transform)

"""``haarvol export``: levels of a store as OpenVDB, USD, a TIFF stack or slice images."""

from __future__ import annotations

import argparse

from haarvol.cli.args import Commands, add_roi, argparse_type, number_list
from haarvol.cli.progress import stderr_progress
from haarvol.io.exports.levels import export


def add_export(subparsers: Commands) -> argparse.ArgumentParser:
    """Register ``haarvol export`` on ``subparsers`` (from ``add_subparsers``); the
    parser's ``run`` default is :func:`run_export`."""
    parser = subparsers.add_parser(
        "export", help="export levels of a store as OpenVDB, USD, a TIFF stack or slice images",
        description="Export --level L (or --all-levels) of STORE, optionally a --roi, to any combination of "
                    "--vdb DIR, --usd FILE, --tiff FILE and --slices DIR. Level files are numbered from the "
                    "coarsest (name_0001.vdb) to full resolution.")
    parser.add_argument("store", help="a haarvol store (folder or URL)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--level", type=int, help="the level to export (0 = full resolution)")
    which.add_argument("--all-levels", action="store_true", help="every level, coarsest first")
    add_roi(parser)
    parser.add_argument("--vdb", metavar="DIR", help="write name_NNNN.vdb level files into DIR")
    parser.add_argument("--usd", metavar="FILE", help="write a USD stage (.usda/.usd/.usdc) referencing the .vdb "
                                                      "files (written beside it without --vdb)")
    parser.add_argument("--tiff", metavar="FILE", help="write a multi-page TIFF (one z page per slice)")
    parser.add_argument("--slices", metavar="DIR", help="write one image per slice into DIR")
    parser.add_argument("--slice-axis", choices=("z", "y", "x"), default="z", help="the axis slices cut (default z)")
    parser.add_argument("--slice-format", choices=("png", "exr", "tif"), default="png",
                        help="slice image format (default png)")
    parser.add_argument("--name", default=None, help="file name stem (default: the USD file's or the store's)")
    parser.add_argument("--window", type=argparse_type(number_list(2, ":", "window")), default=None, metavar="LOW:HIGH",
                        help="map VDB values to (v - LOW) / (HIGH - LOW), clipped to 0..1 "
                             "(negative LOW: --window=-1000:3000)")
    parser.add_argument("--tolerance", type=float, default=0.0,
                        help="VDB voxels within this of 0 (after --window) stay inactive (default 0)")
    parser.add_argument("--origin", type=argparse_type(number_list(3, ",", "origin")), default=None,
                        metavar="Z,Y,X", help="world position of voxel 0's centre, replacing the store's (default: "
                                              "the store's world frame; 0,0,0 for a store with none)")
    parser.add_argument("--meters-per-unit", type=float, default=0.001,
                        help="USD metersPerUnit of the spacing's unit (default 0.001: mm)")
    progress = parser.add_mutually_exclusive_group()
    progress.add_argument("--progress", dest="progress", action="store_true", default=None,
                          help="progress on stderr (the default): a bar on a terminal, else a line every few s")
    progress.add_argument("--no-progress", dest="progress", action="store_false")
    parser.set_defaults(run=run_export)
    return parser


def run_export(args: argparse.Namespace) -> int:
    """Run a parsed ``haarvol export``; prints one row per level written."""

    show = True if args.progress is None else args.progress  # a bar on a terminal, else a line every few s
    report = export(args.store, level=args.level, all_levels=args.all_levels, roi=args.roi, vdb=args.vdb,
                    usd=args.usd, tiff=args.tiff, slices=args.slices, name=args.name, window=args.window,
                    tolerance=args.tolerance, origin=args.origin, slice_axis=args.slice_axis,
                    slice_format=args.slice_format, meters_per_unit=args.meters_per_unit,
                    progress=stderr_progress("export", 0, 1) if show else None)
    print(f"exported {report.store}: {len(report.levels)} level(s) in {report.seconds:.2f} s")
    print("| level | shape | files | bytes | active voxels | seconds |")
    print("|---|---|---|---|---|---|")
    for item in report.levels:
        files = [str(p) for p in (item.vdb.path if item.vdb else None, item.tiff,
                                  item.slices.folder if item.slices else None) if p is not None]
        active = f"{item.vdb.active_voxels:,}" if item.vdb else "-"
        print(f"| {item.level} | {'x'.join(map(str, item.shape))} | {', '.join(files)} | {item.file_bytes:,} | "
              f"{active} | {item.seconds:.3f} |")
    if report.usd is not None:
        print(f"USD stage: {report.usd}")
    return 0

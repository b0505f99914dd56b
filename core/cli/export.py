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
                    "--vdb DIR, --usd FILE, --tiff FILE and --slices DIR. Levels are numbered as the store numbers "
                    "them (0 = full resolution): with several levels FILE.tif becomes FILE_level<k>.tif and DIR "
                    "gets a level<k> folder each. A .vdb is named by its frame, name_NNNN.vdb, numbered from the "
                    "coarsest (0001) to full resolution, because Blender plays only numbered files as a sequence: "
                    "level k is frame LEVELS - k + 1 (its grids' haarvol_level says it). The table printed names "
                    "the level of every file.")
    parser.add_argument("store", help="a haarvol store (folder or URL)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--level", type=int, help="the level to export (0 = full resolution)")
    which.add_argument("--all-levels", action="store_true", help="every level, coarsest first")
    add_roi(parser)
    parser.add_argument("--vdb", metavar="DIR", help="write name_NNNN.vdb level files into DIR (NNNN: the frame, "
                                                     "0001 the coarsest level)")
    parser.add_argument("--usd", metavar="FILE", help="write a USD stage (.usda/.usd/.usdc) referencing the .vdb "
                                                      "files (written beside it without --vdb); the stage holds no "
                                                      "values of its own, never windowed")
    parser.add_argument("--tiff", metavar="FILE", help="write a multi-page TIFF (one z page per slice; "
                                                       "FILE_level<k>.tif per level with several)")
    parser.add_argument("--slices", metavar="DIR", help="write one image per slice into DIR (DIR/level<k>/ per level "
                                                        "with several)")
    parser.add_argument("--slice-axis", choices=("z", "y", "x"), default="z", help="the axis slices cut (default z)")
    parser.add_argument("--slice-format", choices=("png", "exr", "tif"), default="png",
                        help="slice image format (default png)")
    parser.add_argument("--name", default=None, help="file name stem (default: the USD file's or the store's)")
    values = parser.add_mutually_exclusive_group()
    values.add_argument("--window", type=argparse_type(_window), default=None, metavar="LOW:HIGH|auto",
                        help="display window for the VDB grids, the TIFF and the slices: w = (v - LOW) / (HIGH - "
                             "LOW) clipped to 0..1, in VDB and EXR as it is, in PNG and TIFF as 8 bits "
                             "round(255 w); auto: the auto preset's window from the values and modality the "
                             "store recorded (CT: -1000:2000 HU); default: auto when the source declared its "
                             "modality (DICOM, a NIfTI text naming CT or MR), else none, every output holding the "
                             "level's values (negative LOW: --window=-1000:3000)")
    values.add_argument("--raw", action="store_true",
                        help="no window, whatever the modality: every output holds the level's values")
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


def _window(text: str) -> tuple[float, ...] | str:
    """``--window``: ``auto`` or ``LOW:HIGH``."""
    return "auto" if text.strip().lower() == "auto" else number_list(2, ":", "window")(text)


def run_export(args: argparse.Namespace) -> int:
    """Run a parsed ``haarvol export``; prints one row per level written."""

    show = True if args.progress is None else args.progress  # a bar on a terminal, else a line every few s
    report = export(args.store, level=args.level, all_levels=args.all_levels, roi=args.roi, vdb=args.vdb,
                    usd=args.usd, tiff=args.tiff, slices=args.slices, name=args.name, window=args.window,
                    raw=args.raw, tolerance=args.tolerance, origin=args.origin, slice_axis=args.slice_axis,
                    slice_format=args.slice_format, meters_per_unit=args.meters_per_unit,
                    progress=stderr_progress("export", 0, 1) if show else None)
    print(f"exported {report.store}: {len(report.levels)} level(s) in {report.seconds:.2f} s "
          "(level 0 = full resolution; each row's files hold that level)")
    print("| level | shape | files | VDB frame | window | bytes | active voxels | seconds |")
    print("|---|---|---|---|---|---|---|---|")
    for item in report.levels:
        files = ", ".join(map(str, item.files))
        frame = "-" if item.frame is None else str(item.frame)
        window = "none (values)" if item.window is None else f"{item.window[0]:g}:{item.window[1]:g}"
        active = f"{item.vdb.active_voxels:,}" if item.vdb else "-"
        print(f"| {item.level} | {'x'.join(map(str, item.shape))} | {files} | {frame} | {window} | "
              f"{item.file_bytes:,} | {active} | {item.seconds:.3f} |")
    if report.usd is not None:
        print(f"USD stage: {report.usd}")
    return 0

#!/usr/bin/env python
"""Scene exports per level: export time, file size and active voxels.

Two volumes, each encoded into a store in a temporary directory first (not timed):

* the Colin27 T1 MRI sample (``samples/data/colin27_t1.vols``, 181x217x181 uint8, 1 mm);
* haarvol's Shepp-Logan CT phantom, ``--size``\\ ³ int16 HU (256³ by default, 128³ with
  ``--quick``), air -1000 HU.

For every level of each store, coarsest first, through :func:`haarvol.export.export`
(one call per output kind, so each time is that output's alone; the refinement of the
store is timed separately and is not in any export time):

* OpenVDB, raw values (background 0: only exact zeros are pruned);
* OpenVDB, windowed to ``[0, 1]`` (MRI 0..255, CT -1000..1000 HU) with tolerance 0
  (CT air becomes the background) and with tolerance 0.05 (MRI noise floor pruned too);
* the multi-page TIFF (zip), and a folder of z slices (PNG for uint8, TIFF for int16);
* the USD stage over the raw level files.

Each figure is the median of ``--repeat`` runs; every VDB is read back with openvdb and
compared with the refined level (exact, or within float32 rounding when windowed).

Usage::

    python benchmarks/bench_export.py [--quick] [-o docs/BENCHMARKS-export.md]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

import haarvol
from haarvol.export import export
from haarvol.io.openvdb import load_openvdb, openvdb_origin, read_vdb
from haarvol.phantom import shepp_logan
from machine import cpu_model, report_header  # noqa: E402 - beside this script

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "data" / "colin27_t1.vols"
DEFAULT_OUTPUT = ROOT / "docs" / "BENCHMARKS-export.md"



def version(module: str) -> str:
    try:
        mod = __import__(module)
        return str(getattr(mod, "__version__", None) or getattr(mod, "VERSION_STRING", None) or "?")
    except Exception:  # noqa: BLE001 - reported, not fatal
        return "not installed"


def runs(repeat: int, job) -> list[Any]:
    return [job(i) for i in range(repeat)]


def median(values: list[float]) -> float:
    return statistics.median(values)


def bench_volume(label: str, store_url: str, *, window: tuple[float, float], slice_format: str, repeat: int,
                 scratch: Path) -> tuple[list[str], list[str]]:
    store = haarvol.open(store_url)
    levels = list(range(store.levels, -1, -1))
    refined = {}
    refine_seconds = []
    for _ in range(repeat):
        began = time.perf_counter()
        for result in haarvol.open(store_url).refine(store.request(0)):
            refined[result.level] = result.data
        refine_seconds.append(time.perf_counter() - began)
    variants = [("VDB raw", {}), (f"VDB window {window[0]:g}..{window[1]:g}", {"window": window}),
                ("VDB window, tolerance 0.05", {"window": window, "tolerance": 0.05})]
    rows = []
    checks = 0
    for name, options in variants:
        reports = runs(repeat, lambda i: export(store_url, all_levels=True, vdb=scratch / f"{label}-{name}-{i}",
                                                name="v", **options))
        for k in levels:
            items = [next(item for item in r.levels if item.level == k) for r in reports]
            vdb = items[0].vdb
            back = read_vdb(vdb.path)["density"].data
            expected = refined[k].astype(np.float32)
            if "window" in options:
                low, high = options["window"]
                expected = np.clip((expected - np.float32(low)) / np.float32(high - low), 0, 1)
                expected[expected <= options.get("tolerance", 0.0)] = 0
                assert np.allclose(back, expected, atol=1e-6, rtol=0), (label, name, k)
            else:
                assert np.array_equal(back, expected), (label, name, k)
            checks += 1
            rows.append(f"| {label} | {k} | {'x'.join(map(str, refined[k].shape))} | {name} | "
                        f"{1000 * median([i.vdb.seconds for i in items]):.1f} | {vdb.file_bytes:,} | "
                        f"{vdb.active_voxels:,} | {100 * vdb.active_voxels / vdb.dense_voxels:.1f} |")
    for name, options in [("TIFF stack (zip)", {"tiff": None}), (f"{slice_format.upper()} z slices", {"slices": None})]:
        def job(i: int, options=options) -> Any:
            target = scratch / f"{label}-{name}-{i}"
            kwargs = ({"tiff": target / "v.tif"} if "tiff" in options
                      else {"slices": target, "slice_format": slice_format})
            return export(store_url, all_levels=True, **kwargs)
        reports = runs(repeat, job)
        for k in levels:
            items = [next(item for item in r.levels if item.level == k) for r in reports]
            rows.append(f"| {label} | {k} | {'x'.join(map(str, refined[k].shape))} | {name} | "
                        f"{1000 * median([i.seconds for i in items]):.1f} | {items[0].file_bytes:,} | - | - |")
    usd_seconds, usd_bytes = [], 0
    for i in range(repeat):
        report = export(store_url, all_levels=True, usd=scratch / f"{label}-usd-{i}" / "v.usda")
        began = time.perf_counter()
        from haarvol.io.openvdb import level_box
        from haarvol.io.usd import UsdLevel, write_usd_stage

        stage_levels = [UsdLevel(it.level, store.levels - it.level + 1, it.vdb.path,
                                 *map(tuple, level_box(it.shape, store.spacing, it.level))) for it in report.levels]
        path = write_usd_stage(scratch / f"{label}-usd-{i}" / "again.usda", stage_levels, name="v")
        usd_seconds.append(time.perf_counter() - began)
        usd_bytes = path.stat().st_size
    summary = [f"- {label}: refinement of all levels (not in the export times): "
               f"{1000 * median(refine_seconds):.1f} ms; USD stage over {len(levels)} level files: "
               f"{1000 * median(usd_seconds):.1f} ms, {usd_bytes:,} bytes; {checks} VDB files read back and compared"]
    return rows, summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a 128³ phantom and 1 repeat")
    parser.add_argument("--size", type=int, default=None, help="phantom edge (default 256, 128 with --quick)")
    parser.add_argument("--repeat", type=int, default=None, help="runs per figure (default 3, 1 with --quick)")
    parser.add_argument("-o", "--output", type=Path, default=DEFAULT_OUTPUT)
    args = parser.parse_args(argv)
    size = args.size or (128 if args.quick else 256)
    repeat = args.repeat or (1 if args.quick else 3)
    load_openvdb()
    rows, summary = [], []
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        colin = scratch / "colin.zarr"
        haarvol.encode(SAMPLE, colin)
        r, s = bench_volume("Colin27 MRI", str(colin), window=(0.0, 255.0), slice_format="png", repeat=repeat,
                            scratch=scratch)
        rows += r
        summary += s
        np.save(scratch / "ct.npy", shepp_logan((size, size, size)))
        ct = scratch / "ct.zarr"
        haarvol.encode(scratch / "ct.npy", ct)
        r, s = bench_volume(f"CT phantom {size}³", str(ct), window=(-1000.0, 1000.0), slice_format="tif",
                            repeat=repeat, scratch=scratch)
        rows += r
        summary += s
    command = " ".join([Path(sys.executable).as_posix(), "benchmarks/bench_export.py", *(argv or sys.argv[1:])])
    text = "\n".join([
        "# haarvol scene exports",
        *report_header("bench_export.py", command),
        f"- Platform: {platform.platform()}; CPU: {cpu_model()}; logical CPUs: {os.cpu_count()}",
        f"- Python {platform.python_version()}; numpy {np.__version__}; haarvol {haarvol.__version__}; "
        f"OpenImageIO {version('OpenImageIO')}; openvdb from {openvdb_origin()}",
        "",
        "## Method",
        "",
        "- Each volume is encoded (lossless, default levels) and every level exported with "
        "`haarvol.export.export(store, all_levels=True, ...)`, one output kind per call.",
        "- *ms*: the time to write that level's file(s) (conversion, transposition to x, y, z, pruning, "
        "compression, write to a temporary name and rename); the store's refinement is excluded and given below.",
        f"- Median of {repeat} run(s); file sizes and active voxel counts do not vary between runs.",
        "- *active voxels*: `activeVoxelCount()` of the grid (voxels plus active tiles); *% active*: of the "
        "level's dense voxel count. Raw VDBs prune only exact zeros (MRI background noise and CT air, -1000 HU, "
        "stay active); a window maps values to [0, 1], so CT air becomes 0 and is pruned; tolerance 0.05 also "
        "leaves inactive every voxel within 0.05 of 0 after the window (MRI below 12.75 of 255).",
        "",
        "## Per level",
        "",
        "| volume | level | shape (z×y×x) | output | ms | file bytes | active voxels | % active |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "## Other figures",
        "",
        *summary,
        "",
    ])
    args.output.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Read throughput of haarvol's paged VOL reader against numpy.

Writes a ``size**3`` uint8 ``.vols`` file (values ``(x*7 + y*13 + z*31) & 255``) into a
temporary directory, then reads the same regions, in haarvol order ``(z, y, x)`` as a
C-contiguous array each, with

* ``VolumeProxy(open_vol(...))`` - haarvol's paged reader, three cache states:
  *cold, OS cache dropped* (fresh PagedFile; ``posix_fadvise(POSIX_FADV_DONTNEED)`` on
  the file first, so the first touch of each page goes to the disk), *cold, OS cache
  warm* (fresh PagedFile, the file in the OS page cache) - both with ``--budget`` (32 MiB,
  a quarter of the default file: out of core) - and *warm* (a budget larger than the
  file, one untimed pass first, the second pass timed: every page a cache hit);
* ``np.memmap`` slicing of the same regions (fresh map per pass; OS cache dropped and
  warm), then ``np.ascontiguousarray`` of the transposed view, the same output;
* an in-memory ndarray (the whole file already read) sliced the same way: the cost of
  the transposed copy alone, the ceiling for any reader;
* ``numpy.fromfile`` of the whole file (OS cache dropped and warm): the plain-read ceiling.

Patterns: one pass of slabs ``--slab`` thick along x (haarvol's x is the file's slowest
axis, so an x slab is one contiguous run), along y and along z (z is the file's fastest
axis: every y or z slab touches every page of the file), and ``--subvolumes`` random
64**3 boxes. Throughput is MB/s (10**6 bytes) of voxels delivered, best of ``--repeat``
passes (each cold pass drops the OS cache again and opens a fresh reader). Outputs are
checked against the in-memory array after timing.

Usage::

    python benchmarks/bench_read.py [--size 512] [-o docs/BENCHMARKS-read.md]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np

import haarvol
from haarvol.io.vol import create_vol, open_vol
from haarvol.source import VolumeProxy
from machine import cpu_model, filesystem_of, memory_total, report_header, write_atomic  # noqa: E402 - beside this script

MiB = 1 << 20
HEADER = 17  # b"VOLS\n" + three big-endian int32
DEFAULT_OUTPUT = os.path.normpath(
    os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "docs", "BENCHMARKS-read.md")
)

Box = tuple[int, int, int, int, int, int]  # z0, z1, y0, y1, x0, x1


# --- machine -------------------------------------------------------------------------




# --- the OS page cache ---------------------------------------------------------------


def drop_os_cache(path: str) -> bool:
    """Ask the kernel to drop the file's pages from its cache (clean pages only)."""
    if not hasattr(os, "posix_fadvise"):
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)
    return True


def resident_fraction(path: str) -> float | None:
    """Fraction of the file in the OS page cache, from util-linux ``fincore`` if present."""
    tool = shutil.which("fincore")
    if tool is None:
        return None
    try:
        out = subprocess.run([tool, "--bytes", "--noheadings", "--output", "RES,SIZE", path],
                             capture_output=True, text=True, timeout=10, check=True).stdout.split()
        return int(out[0]) / max(1, int(out[1]))
    except (subprocess.SubprocessError, ValueError, IndexError, OSError):
        return None


# --- the file and the regions --------------------------------------------------------


def expected(z0: int, z1: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    z = (np.arange(z0, z1, dtype=np.int64) * 31 & 255).astype(np.uint8)[:, None, None]
    y = (np.arange(y0, y1, dtype=np.int64) * 13 & 255).astype(np.uint8)[None, :, None]
    x = (np.arange(x0, x1, dtype=np.int64) * 7 & 255).astype(np.uint8)[None, None, :]
    return z + y + x


def write_volume(path: str, n: int, budget: int) -> float:
    start = time.perf_counter()
    with create_vol(path, (n, n, n), budget=budget) as writer:
        for x0 in range(0, n, 16):  # stream along x: each slab one contiguous run of the file
            writer.write_box((0, 0, x0), expected(0, n, 0, n, x0, min(n, x0 + 16)))
    return time.perf_counter() - start


def patterns(n: int, slab: int, count: int, seed: int) -> dict[str, list[Box]]:
    rng = np.random.default_rng(seed)
    side = min(64, n)
    boxes = []
    for _ in range(count):
        z0, y0, x0 = (int(v) for v in rng.integers(0, n - side + 1, 3))
        boxes.append((z0, z0 + side, y0, y0 + side, x0, x0 + side))
    starts = range(0, n, slab)
    return {
        f"x slabs ({slab} thick, file-contiguous)": [(0, n, 0, n, a, min(n, a + slab)) for a in starts],
        f"y slabs ({slab} thick)": [(0, n, a, min(n, a + slab), 0, n) for a in starts],
        f"z slabs ({slab} thick, file's fastest axis)": [(a, min(n, a + slab), 0, n, 0, n) for a in starts],
        f"random {side}³ subvolumes (×{count})": boxes,
    }


def volume_bytes(boxes: Iterable[Box]) -> int:
    return sum((z1 - z0) * (y1 - y0) * (x1 - x0) for z0, z1, y0, y1, x0, x1 in boxes)


# --- readers -------------------------------------------------------------------------


@dataclass
class Result:
    seconds: float
    outputs: list[np.ndarray] | None = None  # the last pass's first and last region, for checking
    bytes_read: int | None = None  # haarvol: bytes its page cache read from the file in one pass


def _pass(read: Callable[[Box], np.ndarray], boxes: list[Box]) -> tuple[float, list[np.ndarray]]:
    gc.collect()
    gc.disable()
    try:
        start = time.perf_counter()
        first = last = None
        for index, box in enumerate(boxes):
            out = read(box)
            if index == 0:
                first = out
            last = out
            del out
        seconds = time.perf_counter() - start
    finally:
        gc.enable()
    return seconds, [first, last]


def proxy_reader(vol: VolumeProxy) -> Callable[[Box], np.ndarray]:
    return lambda b: vol[b[0] : b[1], b[2] : b[3], b[4] : b[5]]


def array_reader(array_xyz: np.ndarray) -> Callable[[Box], np.ndarray]:
    """``array_xyz`` in file order (x, y, z): slice, transpose to (z, y, x), copy C-contiguous."""
    return lambda b: np.ascontiguousarray(array_xyz[b[4] : b[5], b[2] : b[3], b[0] : b[1]].transpose(2, 1, 0))


def bench_haarvol(path: str, boxes: list[Box], budget: int, repeat: int, drop: bool) -> Result:
    best, outs = float("inf"), None
    for _ in range(repeat):
        if drop:
            drop_os_cache(path)
        source = open_vol(path, budget=budget)
        try:
            seconds, outs = _pass(proxy_reader(VolumeProxy(source)), boxes)
            bytes_read = source.paged.stats.bytes_read
        finally:
            source.close()
        best = min(best, seconds)
    return Result(best, outs, bytes_read)


def bench_haarvol_warm(path: str, boxes: list[Box], budget: int, repeat: int) -> Result:
    source = open_vol(path, budget=budget)
    try:
        read = proxy_reader(VolumeProxy(source))
        _pass(read, boxes)  # untimed: fills the cache
        misses = source.paged.stats.misses
        best, outs = float("inf"), None
        for _ in range(repeat):
            seconds, outs = _pass(read, boxes)
            best = min(best, seconds)
        assert source.paged.stats.misses == misses, "the warm passes missed the cache"
    finally:
        source.close()
    return Result(best, outs)


def bench_memmap(path: str, n: int, boxes: list[Box], repeat: int, drop: bool) -> Result:
    best, outs = float("inf"), None
    for _ in range(repeat):
        if drop:
            drop_os_cache(path)
        mm = np.memmap(path, dtype=np.uint8, mode="r", offset=HEADER, shape=(n, n, n))  # (x, y, z)
        try:
            seconds, outs = _pass(array_reader(mm), boxes)
        finally:
            outs = [np.array(o) for o in outs]
            del mm
        best = min(best, seconds)
    return Result(best, outs)


def bench_in_ram(array_xyz: np.ndarray, boxes: list[Box], repeat: int) -> Result:
    best, outs = float("inf"), None
    for _ in range(repeat):
        seconds, outs = _pass(array_reader(array_xyz), boxes)
        best = min(best, seconds)
    return Result(best, outs)


def bench_fromfile(path: str, repeat: int, drop: bool) -> float:
    best = float("inf")
    for _ in range(repeat):
        if drop:
            drop_os_cache(path)
        gc.collect()
        start = time.perf_counter()
        with open(path, "rb") as handle:
            handle.seek(HEADER)
            data = np.fromfile(handle, dtype=np.uint8)
        best = min(best, time.perf_counter() - start)
        del data
    return best


# --- report --------------------------------------------------------------------------


def mb_s(nbytes: int, seconds: float) -> float:
    return nbytes / seconds / 1e6


def fmt(value: float) -> str:
    return f"{value:,.0f}" if value >= 100 else f"{value:,.1f}"


def ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}×"



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=512, help="edge of the cubic uint8 volume (default 512)")
    parser.add_argument("--slab", type=int, default=32, help="slab thickness in voxels (default 32)")
    parser.add_argument("--subvolumes", type=int, default=64, help="random 64³ boxes (default 64)")
    parser.add_argument("--budget-mib", type=int, default=32, help="page budget of the cold readers (default 32)")
    parser.add_argument("--repeat", type=int, default=2, help="timed passes per method, best kept (default 2)")
    parser.add_argument("--seed", type=int, default=20240607)
    parser.add_argument("--tmpdir", default=None, help="where the volume file goes (default: the system temp)")
    parser.add_argument("-o", "--output", default=DEFAULT_OUTPUT, help="markdown report (written atomically)")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(shlex.quote(a) for a in [sys.executable, "benchmarks/bench_read.py", *given])
    n = args.size
    budget = args.budget_mib * MiB
    file_bytes = n**3
    warm_budget = file_bytes + 16 * MiB
    page_size = 1 << 20

    with tempfile.TemporaryDirectory(prefix="haarvol-bench-read-", dir=args.tmpdir) as folder:
        path = os.path.join(folder, f"bench_{n}.vols")
        write_s = write_volume(path, n, budget)
        fs = filesystem_of(os.path.realpath(folder))
        can_drop = drop_os_cache(path)
        after_drop = resident_fraction(path)

        rows = []
        checks = 0
        fromfile_cold = bench_fromfile(path, args.repeat, drop=True) if can_drop else None
        fromfile_warm = bench_fromfile(path, args.repeat, drop=False)
        with open(path, "rb") as handle:
            handle.seek(HEADER)
            in_ram = np.fromfile(handle, dtype=np.uint8).reshape(n, n, n)  # (x, y, z)
        assert np.array_equal(in_ram[:, :, :3].transpose(2, 1, 0), expected(0, 3, 0, n, 0, n))

        for name, boxes in patterns(n, args.slab, args.subvolumes, args.seed).items():
            nbytes = volume_bytes(boxes)
            results = {
                "hv_cold_drop": bench_haarvol(path, boxes, budget, args.repeat, drop=True) if can_drop else None,
                "hv_cold": bench_haarvol(path, boxes, budget, args.repeat, drop=False),
                "hv_warm": bench_haarvol_warm(path, boxes, warm_budget, args.repeat),
                "mm_drop": bench_memmap(path, n, boxes, args.repeat, drop=True) if can_drop else None,
                "mm": bench_memmap(path, n, boxes, args.repeat, drop=False),
                "ram": bench_in_ram(in_ram, boxes, args.repeat),
            }
            reference = [array_reader(in_ram)(boxes[0]), array_reader(in_ram)(boxes[-1])]
            for key, result in results.items():
                if result is None:
                    continue
                for got, want in zip(result.outputs, reference):
                    assert got.flags.c_contiguous and got.shape == want.shape and np.array_equal(got, want), key
                    checks += 1
            speed = {k: (mb_s(nbytes, r.seconds) if r is not None else None) for k, r in results.items()}
            rows.append((name, nbytes, speed, results["hv_cold"].bytes_read / nbytes))
            print(f"{name}: " + ", ".join(f"{k} {fmt(v)} MB/s" for k, v in speed.items() if v is not None),
                  flush=True)
        del in_ram
        pages = -(-(file_bytes + HEADER) // page_size)

    elapsed = time.perf_counter() - started
    dash = "n/a (no posix_fadvise)"
    lines = [
        "# haarvol read throughput",
        *report_header("bench_read.py", command),
        f"- Platform: {platform.platform()} ({platform.machine()})",
        f"- CPU: {cpu_model()}; logical CPUs: {os.cpu_count()}; memory: {memory_total()}",
        f"- Python: {platform.python_version()} ({platform.python_implementation()}); numpy {np.__version__}; "
        f"haarvol {haarvol.__version__}",
        f"- Volume file: {fs}",
        "",
        "## Method",
        "",
        f"- Volume: {n}×{n}×{n} uint8 `.vols` ({file_bytes / MiB:.0f} MiB, {pages} pages of 1 MiB), "
        f"written by `create_vol` streaming along x in {write_s:.1f} s, values `(x*7 + y*13 + z*31) & 255`.",
        "- Every reader returns each region as a C-contiguous `(z, y, x)` array (haarvol's axis order); "
        "the file stores x slowest and z fastest, so numpy readers slice the file-order `(x, y, z)` array and "
        "copy its transpose — the same work VolumeProxy does.",
        f"- Patterns: one pass of {args.slab}-voxel slabs along each axis ({n}³ bytes delivered per pass), "
        f"and {args.subvolumes} random {min(64, n)}³ boxes (seed {args.seed}). "
        "An x slab is one contiguous run of the file; a y or z slab touches every page of it.",
        f"- haarvol *cold*: a fresh `open_vol(path, budget={args.budget_mib} MiB)` per pass ("
        + (f"out of core: the budget is {budget / file_bytes:.0%} of the file, so the y and z slab passes read "
           "the whole file again for every slab" if budget < file_bytes else
           f"the budget is {budget / file_bytes:.1f}× the file, so this run is not out of core; use a larger "
           "--size or a smaller --budget-mib")
        + "). *OS cache dropped*: `posix_fadvise(POSIX_FADV_DONTNEED)` on the file before each pass"
        + (f" (fincore after a drop: {after_drop:.0%} of the file resident)" if after_drop is not None else "")
        + "; the first touch of each page then goes to the disk, later touches within the pass hit the OS page "
        "cache again. *OS cache warm*: the file is in the OS page cache (a pass over it first), so "
        "\"cold\" then means only that haarvol's own page cache starts empty.",
        f"- haarvol *warm*: budget {warm_budget / MiB:.0f} MiB (larger than the file), one untimed pass, then "
        "the timed passes (every page a hit, checked with the miss counter).",
        "- `np.memmap`: a fresh read-only map per pass, sliced, transposed and copied; same cache states.",
        "- In RAM: the whole file already in an ndarray (`numpy.fromfile`), sliced and copied the same way: "
        "the cost of building the output alone.",
        f"- MB/s = 10⁶ bytes of voxels delivered per second; best of {args.repeat} passes (`time.perf_counter`, "
        "gc disabled in a pass). Ratios: haarvol ÷ memmap in the same OS cache state (above 1 = haarvol faster).",
        f"- First and last region of every pass compared with the in-RAM array: {checks} checks, all equal.",
        "",
        "## Whole-file read",
        "",
        "| reader | OS cache dropped | OS cache warm |",
        "|---|---:|---:|",
        f"| `numpy.fromfile` of the whole file ({file_bytes / MiB:.0f} MiB) | "
        f"{fmt(mb_s(file_bytes, fromfile_cold)) + ' MB/s' if fromfile_cold else dash} | "
        f"{fmt(mb_s(file_bytes, fromfile_warm))} MB/s |",
        "",
        "## Regions (MB/s)",
        "",
        "| pattern | MB | haarvol cold, OS dropped | memmap, OS dropped | ratio | haarvol cold, OS warm "
        "| memmap, OS warm | ratio | haarvol warm | ratio to memmap warm | in RAM | haarvol cold: read ÷ delivered |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, nbytes, s, amplification in rows:
        dropped = (fmt(s["hv_cold_drop"]), fmt(s["mm_drop"]), ratio(s["hv_cold_drop"], s["mm_drop"])) \
            if s["hv_cold_drop"] is not None else (dash, dash, "")
        lines.append(
            f"| {name} | {nbytes / 1e6:,.0f} | {dropped[0]} | {dropped[1]} | {dropped[2]} | {fmt(s['hv_cold'])} | "
            f"{fmt(s['mm'])} | {ratio(s['hv_cold'], s['mm'])} | {fmt(s['hv_warm'])} | "
            f"{ratio(s['hv_warm'], s['mm'])} | {fmt(s['ram'])} | {amplification:.1f}× |"
        )
    ff_warm = mb_s(file_bytes, fromfile_warm)
    ff_cold = mb_s(file_bytes, fromfile_cold) if fromfile_cold else None
    lines += [
        "",
        "*read ÷ delivered*: bytes haarvol's page cache read from the file (whole 1 MiB pages) per byte returned,",
        "in one cold pass with the out-of-core budget.",
        "",
        "## haarvol against `numpy.fromfile` of the whole file",
        "",
        "haarvol's rate for each pattern divided by `numpy.fromfile`'s whole-file rate in the same OS cache state",
        "(fromfile returns the raw file-order bytes and builds no transposed regions; it is the plain-read ceiling).",
        "",
        "| pattern | haarvol cold, OS dropped ÷ fromfile, OS dropped | haarvol cold, OS warm ÷ fromfile, OS warm "
        "| haarvol warm ÷ fromfile, OS warm |",
        "|---|---:|---:|---:|",
    ]
    for name, _, s, _ in rows:
        lines.append(
            f"| {name} | {ratio(s['hv_cold_drop'], ff_cold) if ff_cold and s['hv_cold_drop'] else dash} | "
            f"{ratio(s['hv_cold'], ff_warm)} | {ratio(s['hv_warm'], ff_warm)} |"
        )
    lines += ["", f"Total run time: {elapsed:.0f} s.", ""]
    text = "\n".join(lines)
    print(text)
    write_atomic(args.output, text)
    print(f"written to {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

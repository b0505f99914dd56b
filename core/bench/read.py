"""Section 9: paged access: haarvol's paged VOL reader (``VolumeProxy(open_vol(...))``)
against ``numpy.memmap`` of the same file, an in-memory array and ``numpy.fromfile``:
slabs along each axis, random boxes and the whole volume, with the OS page cache warm
and (where the kernel drops it) cold, in MB/s and pages read."""

from __future__ import annotations

import gc
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.data import SAMPLE_VOLS, write_ct_vols
from haarvol.bench.report import Context, Section, Table, save_plot
from haarvol.io.sources.vol import open_vol
from haarvol.volume.source import RawLayout, VolumeProxy

__all__ = ["run", "drop_os_cache", "resident_fraction"]

MiB = 1 << 20
SEED = 20240607
Box = tuple[int, int, int, int, int, int]   # z0, z1, y0, y1, x0, x1
Reader = Callable[[Box], NDArray[Any]]
Prepare = Callable[[], tuple[Reader, Callable[[], Any]]]   # untimed: a fresh reader and what closes it
MEMMAP = "np.memmap"


def drop_os_cache(path: Path) -> bool:
    """Ask the kernel to drop the file's clean pages from its cache; False where it cannot."""
    if not hasattr(os, "posix_fadvise"):
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    except OSError:
        return False
    finally:
        os.close(fd)
    return True


def resident_fraction(path: Path) -> float | None:
    """The fraction of the file in the OS page cache, from util-linux ``fincore`` (None without it)."""
    tool = shutil.which("fincore")
    if tool is None:
        return None
    try:
        out = subprocess.run([tool, "--bytes", "--noheadings", "--output", "RES,SIZE", str(path)],
                             capture_output=True, text=True, timeout=10, check=True).stdout.split()
        return int(out[0]) / max(1, int(out[1]))
    except (subprocess.SubprocessError, ValueError, IndexError, OSError):
        return None


def patterns(shape: tuple[int, ...], slab: int, count: int) -> dict[str, list[Box]]:
    """One pass of ``slab``-thick slabs along each axis, ``count`` random 64³ boxes and the whole volume."""
    nz, ny, nx = shape[:3]
    side = min(64, nz, ny, nx)
    rng = np.random.default_rng(SEED)
    boxes = []
    for _ in range(count):
        z0, y0, x0 = (int(rng.integers(0, n - side + 1)) for n in (nz, ny, nx))
        boxes.append((z0, z0 + side, y0, y0 + side, x0, x0 + side))
    return {
        "x slabs": [(0, nz, 0, ny, a, min(nx, a + slab)) for a in range(0, nx, slab)],
        "y slabs": [(0, nz, a, min(ny, a + slab), 0, nx) for a in range(0, ny, slab)],
        "z slabs": [(a, min(nz, a + slab), 0, ny, 0, nx) for a in range(0, nz, slab)],
        f"random {side}³ boxes": boxes,
        "whole volume": [(0, nz, 0, ny, 0, nx)],
    }


def voxels(boxes: list[Box]) -> int:
    return sum((z1 - z0) * (y1 - y0) * (x1 - x0) for z0, z1, y0, y1, x0, x1 in boxes)


@dataclass
class Pass:
    seconds: float
    ends: list[NDArray[Any]]   # the first and last region of the last pass, for the check
    pages: int = 0           # haarvol: pages its cache read from the file in that pass
    bytes_read: int = 0


def best_pass(prepare: Prepare, boxes: list[Box], repeat: int) -> Pass:
    """Best of ``repeat`` passes over ``boxes``; ``prepare()`` (untimed: drops the OS
    cache, opens a fresh reader) returns the region reader and what closes it, whose
    result (page counters) the pass keeps."""
    best: Pass | None = None
    for _ in range(repeat):
        read, close = prepare()
        gc.collect()
        gc.disable()   # its pauses are not the reader's
        try:
            t0 = time.perf_counter()
            first = last = read(boxes[0])
            for box in boxes[1:]:
                last = read(box)
            seconds = time.perf_counter() - t0
        finally:
            gc.enable()
        counters = close()
        if best is None or seconds < best.seconds:
            best = Pass(seconds, [first, last], *(counters or (0, 0)))
    assert best is not None
    return best


def file_reader(array: NDArray[Any], layout: RawLayout) -> Reader:
    """Regions of a file-order array as C-contiguous ``(z, y, x)``: the copy VolumeProxy makes too."""
    def read(box: Box) -> NDArray[Any]:
        file_slices: list[slice] = [slice(0)] * 3
        for axis in range(3):
            file_slices[layout.axes[axis]] = slice(box[2 * axis], box[2 * axis + 1])
        return np.ascontiguousarray(array[tuple(file_slices)].transpose(layout.axes))
    return read


@dataclass
class Case:
    name: str
    path: Path
    budget: int
    note: str


@dataclass
class Measured:
    warm: Table
    dropped: Table | None          # None where the OS cache of the file cannot be dropped
    pages: Table
    plot: dict[str, dict[str, float]]   # pattern -> reader -> MB/s
    resident: float | None         # the fraction still in the OS cache after a drop (None: unknown)
    page_size: int


def measure(ctx: Context, case: Case, slab: int, count: int, repeat: int) -> Measured:
    """Every reader on every pattern of one file."""
    probe = open_vol(case.path, budget=case.budget)
    layout, shape, page = probe.layout, probe.shape, probe.paged.page_size
    probe.close()
    size = case.path.stat().st_size
    with open(case.path, "rb") as handle:
        handle.seek(layout.offset)
        in_ram = np.fromfile(handle, dtype=layout.dtype).reshape(layout.file_shape)
    warm_budget = size + 16 * MiB
    drops = drop_os_cache(case.path)
    resident = resident_fraction(case.path) if drops else None
    cold_os = drops and (resident is None or resident < 0.5)

    def haarvol(budget: int, drop: bool) -> Prepare:
        def prepare() -> tuple[Reader, Callable[[], Any]]:
            if drop:
                drop_os_cache(case.path)
            source = open_vol(case.path, budget=budget)
            proxy = VolumeProxy(source)

            def close() -> tuple[int, int]:
                stats = source.paged.stats
                source.close()
                return stats.misses, stats.bytes_read
            return (lambda b: proxy[b[0]:b[1], b[2]:b[3], b[4]:b[5]]), close
        return prepare

    def memmap(drop: bool) -> Prepare:
        def prepare() -> tuple[Reader, Callable[[], Any]]:
            if drop:
                drop_os_cache(case.path)
            mapped = np.memmap(case.path, dtype=layout.dtype, mode="r", offset=layout.offset,
                               shape=layout.file_shape)
            return file_reader(mapped, layout), lambda: None   # the map goes with the reader
        return prepare

    def warm_haarvol(boxes: list[Box]) -> Prepare:
        def prepare() -> tuple[Reader, Callable[[], Any]]:
            read, close = haarvol(warm_budget, False)()
            for box in boxes:   # untimed: every page in haarvol's cache
                read(box)
            return read, close
        return prepare

    def fromfile(drop: bool) -> Prepare:
        def prepare() -> tuple[Reader, Callable[[], Any]]:
            if drop:
                drop_os_cache(case.path)

            def read(box: Box) -> NDArray[Any]:   # the whole payload, whatever the box
                with open(case.path, "rb") as handle:
                    handle.seek(layout.offset)
                    return np.fromfile(handle, dtype=layout.dtype).reshape(layout.file_shape)
            return read, lambda: None
        return prepare

    cold = f"haarvol, cold (budget {case.budget / MiB:g} MiB)"
    warm = f"haarvol, warm (budget {warm_budget / MiB:.0f} MiB)"
    ram = "in RAM (ndarray)"
    raw = "numpy.fromfile (file order)"
    names = list(patterns(shape, slab, count))
    columns = [f"{name} MB/s" for name in names]
    tables = {state: Table(["reader", *columns]) for state in ("warm", "dropped")}
    plot: dict[str, dict[str, float]] = {}
    pages = Table(["pattern", "regions", "MB delivered", "pages read", "MB read", "read per byte delivered"])
    speeds: dict[tuple[str, str], dict[str, Any]] = {}
    for name, boxes in patterns(shape, slab, count).items():
        ctx.log(f"[9] {case.name}: {name}")
        delivered = voxels(boxes) * layout.dtype.itemsize
        reference = [file_reader(in_ram, layout)(boxes[0]), file_reader(in_ram, layout)(boxes[-1])]
        case.path.read_bytes()   # the OS cache warm again after the last pattern's dropped passes
        runs = {("warm", MEMMAP): best_pass(memmap(False), boxes, repeat),
                ("warm", cold): best_pass(haarvol(case.budget, False), boxes, repeat),
                ("warm", warm): best_pass(warm_haarvol(boxes), boxes, repeat),
                ("warm", ram): best_pass(lambda: (file_reader(in_ram, layout), lambda: None), boxes, repeat)}
        if cold_os:
            runs[("dropped", MEMMAP)] = best_pass(memmap(True), boxes, repeat)
            runs[("dropped", cold)] = best_pass(haarvol(case.budget, True), boxes, repeat)
        if name == "whole volume":   # the plain-read ceiling: raw bytes, no transposed copy
            runs[("warm", raw)] = best_pass(fromfile(False), boxes, repeat)
            if cold_os:
                runs[("dropped", raw)] = best_pass(fromfile(True), boxes, repeat)
        for (state, reader), result in runs.items():
            want = [np.ascontiguousarray(in_ram)] * 2 if reader == raw else reference
            for got, expected in zip(result.ends, want):
                if not (got.flags.c_contiguous and np.array_equal(got, expected)):
                    raise AssertionError(f"{case.path}: {reader} returned other voxels for {name}")
            speeds.setdefault((state, reader), {})[name] = delivered / result.seconds / 1e6
        plot[name] = {f"{reader}{', OS cache dropped' if state == 'dropped' else ''}": speeds[(state, reader)][name]
                      for state, reader in runs if reader != raw}
        hv = runs[("warm", cold)]
        pages.add(name, len(boxes), delivered / 1e6, hv.pages, hv.bytes_read / 1e6, hv.bytes_read / delivered)
    for (state, reader), by_name in speeds.items():
        tables[state].add(reader, *[by_name.get(name, "") for name in names])
    for state in tables:
        for column in columns:
            tables[state].ratio(column, MEMMAP)
    return Measured(tables["warm"], tables["dropped"] if cold_os else None, pages, plot, resident, page)


def run(ctx: Context) -> Section:
    section = Section("9. Paged access")
    repeat, slab = (1 if ctx.quick else 2), 32
    cases = [Case("Colin27 T1 MRI", SAMPLE_VOLS, 2 * MiB, f"`{SAMPLE_VOLS.name}`, the sample as a VOL file")]
    if not ctx.quick:
        edge = 512
        path = ctx.work / f"read-ct_like_{edge}.vols"
        painted = write_ct_vols(path, edge)
        cases.append(Case(f"CT-like {edge}³ uint8", path, 32 * MiB,
                          f"the CT-like volume of section 4, painted into a `.vols` ({painted:.1f} s)"))
    count = 16 if ctx.quick else 64
    section.text(
        "The same regions of a `.vols` file read as C-contiguous `(z, y, x)` arrays (haarvol's axis order) by: "
        "`VolumeProxy(open_vol(path, budget=B))`, haarvol's paged reader, *cold* (a fresh reader per pass, its "
        "page cache empty; B a quarter of the file or so: out of core) and *warm* (a budget larger than the "
        "file, one untimed pass first: every page a hit); `np.memmap` of the file (a fresh map per pass), "
        "sliced, transposed and copied: the same work the proxy does, and the **baseline** of every ratio; the "
        "whole file already in an ndarray, sliced and copied the same way (the cost of building the output "
        "alone); `numpy.fromfile` of the payload in file order, whole volume only (the plain-read ceiling, no "
        "transposed copy). A VOL file stores x slowest and z fastest: an x slab is one contiguous run of the "
        f"file, a y or z slab touches all of it. Patterns: one pass of {slab}-voxel slabs along each axis, "
        f"{count} random boxes (seed {SEED}), the whole volume in one read. MB/s = 10⁶ bytes delivered ÷ "
        f"seconds, best of {repeat} pass(es) with the garbage collector off; the first and last region of "
        "every pass are compared with the in-memory array. *OS cache dropped*: "
        "`posix_fadvise(POSIX_FADV_DONTNEED)` on the file before each pass, so each page's first touch goes "
        "to the disk (later touches in the pass find it in the OS cache again).",
        "")
    plots: dict[str, dict[str, dict[str, float]]] = {}
    for case in cases:
        m = measure(ctx, case, slab, count, repeat)
        size = case.path.stat().st_size
        about = (f"{case.note}: {size:,} bytes, budget {case.budget / MiB:g} MiB "
                 f"({case.budget / size:.0%} of the file), pages of {m.page_size // 1024} KiB")
        section.table(f"{case.name}, OS cache warm", m.warm, about + ".")
        if m.dropped is not None:
            drop_note = (f"After a drop, `fincore` found {m.resident:.0%} of the file resident."
                         if m.resident is not None else "`fincore` is missing here: the drop was not verified.")
            section.table(f"{case.name}, OS cache dropped", m.dropped, drop_note)
        else:
            section.text(f"*{case.name}: the OS cache of this file could not be dropped here (no posix_fadvise, "
                         f"or `fincore` still found {m.resident or 0:.0%} resident), so only warm figures.*", "")
        section.table(f"{case.name}: what haarvol's cold reader read from the file (one pass, OS cache warm)",
                      m.pages, "*read per byte delivered*: bytes read from the file per byte returned; 1 "
                               "where a box is gathered run by run (a file larger than the budget), above 1 where "
                               "whole pages are cached and the budget was too small to keep those a pattern "
                               "revisits.")
        plots[case.name] = m.plot

    def draw(axes: list[Any]) -> None:
        for ax, (name, by_pattern) in zip(axes, plots.items()):
            readers = list(dict.fromkeys(r for speeds in by_pattern.values() for r in speeds))
            width = 0.8 / len(readers)
            for i, reader in enumerate(readers):
                values = [speeds.get(reader, 0.0) for speeds in by_pattern.values()]
                ax.bar([j + i * width for j in range(len(by_pattern))], values, width, label=reader,
                       hatch="//" if "dropped" in reader else None)
            ax.set_xticks([j + 0.4 - width / 2 for j in range(len(by_pattern))])
            ax.set_xticklabels(list(by_pattern), fontsize=8)
            ax.set_yscale("log")
            ax.set_ylabel("MB/s delivered")
            ax.set_title(name)
            ax.grid(True, axis="y", alpha=0.3)
            ax.legend(fontsize=6, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.1))

    save_plot(ctx, section, "bench-read.png", draw, panels=len(plots),
              title="Paged reads: MB/s per access pattern, haarvol against np.memmap")
    return section

#!/usr/bin/env python
"""Progressive Haar store: bytes, time and error per level, first preview, size, encode speed.

Two volumes:

* the Colin27 T1 MRI sample (``samples/data/colin27_t1.vols``, 181x217x181 uint8);
* a ``--size``\\ ³ uint8 CT-like volume (512³ by default, 256³ with ``--quick``),
  generated slab by slab into a ``.vols`` in a temporary directory: haarvol's
  Shepp-Logan-style head phantom (the ellipsoids of :mod:`haarvol.phantom`, painted
  per x slab and checked against ``shepp_logan`` on a 64³ grid), plus Gaussian noise of
  ``--noise-hu`` HU, mapped to uint8 through a soft-tissue window (``--window``).

For each volume, the script

1. encodes it serially (the store the rest of the run reads), then through Dask
   (``scheduler=`` a LocalCluster of 2 worker processes on 127.0.0.1 started outside the
   timed region, and ``workers=2``, which starts and stops its own cluster inside it),
   checking every file of every store byte-identical to the serial one;
2. refines the whole volume from the coarsest level to level 0 with ``haarvol.open`` +
   ``refine(request(0))``, from the store folder and over loopback HTTP
   (``haarvol.serve.serve_in_thread``), recording each level's stored bytes, the bytes
   and chunks fetched, the time of each refinement step and the error, and recomputes
   the error of every delivered level against the source independently;
3. times the first preview (the coarsest level) against reading the raw volume file
   whole locally and downloading it whole from a plain ``http.server``;
4. compares the store's size with Blosc-zstd (clevel 5, byte shuffle) and plain zstd
   (level 3) on the raw voxels.

Usage::

    python benchmarks/bench_stream.py [--quick] [-o docs/BENCHMARKS-stream.md]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import gc
import http.server
import logging
import math
import os
import platform
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

import haarvol
from haarvol.encoder import brick_boxes
from haarvol.io.registry import open_volume
from haarvol.io.vol import create_vol
from haarvol.phantom import AIR_HU, _ELLIPSOIDS, shepp_logan
from haarvol.serve import serve_in_thread
from haarvol.store import ByteStore
from machine import cpu_model, filesystem_of, memory_total, report_header, write_atomic  # noqa: E402 - beside this script

MiB = 1 << 20
VOL_HEADER = 17  # b"VOLS\n" + three big-endian int32
ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "data" / "colin27_t1.vols"
DEFAULT_OUTPUT = ROOT / "docs" / "BENCHMARKS-stream.md"


# --- machine -------------------------------------------------------------------------



def source_revision() -> str:
    """The repository's commit, and whether tracked files differ from it."""
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%h %s"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (no git)"
    return f"commit {commit[:90]}{'…' if len(commit) > 90 else ''}" + (
        " (tracked files modified)" if dirty else " (tracked files unmodified)")


def version(module: str) -> str:
    try:
        return __import__(module).__version__
    except Exception:  # noqa: BLE001 - a missing optional module is reported, not fatal
        return "not installed"


# --- the OS page cache ---------------------------------------------------------------


def drop_os_cache(paths: list[Path]) -> bool:
    """Ask the kernel to drop the files' clean pages from its cache."""
    if not hasattr(os, "posix_fadvise"):
        return False
    for path in paths:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
    return True


def cpu_self() -> float:
    """User + system CPU seconds of this process (also run on the Dask workers)."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def cpu_children() -> float:
    """User + system CPU seconds of this process's terminated, reaped children."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def warm_imports() -> int:
    """Run on the Dask workers before the timing: the modules a brick task needs."""
    import numcodecs  # noqa: F401
    import zarr  # noqa: F401

    import haarvol.encoder  # noqa: F401
    import haarvol.io.registry  # noqa: F401

    return os.getpid()


def machine_cpu() -> tuple[float, float]:
    """Machine-wide busy and steal CPU seconds so far, from /proc/stat (0, 0 if unreadable)."""
    try:
        with open("/proc/stat") as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
    except (OSError, ValueError):
        return 0.0, 0.0
    tick = os.sysconf("SC_CLK_TCK")
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / tick, steal / tick


def files_under(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


# --- the CT-like volume --------------------------------------------------------------


def phantom_hu(n: int, x0: int, x1: int) -> np.ndarray:
    """Columns ``x0:x1`` of ``shepp_logan((n, n, n))``, painted with the same ellipsoids
    and the same float64 arithmetic, restricted to each ellipsoid's bounding box."""
    axis = np.linspace(-1.0, 1.0, n, dtype=np.float64) if n > 1 else np.zeros(1)
    z, y, x = axis, axis, axis[x0:x1]
    yy, xx = y[:, None], x[None, :]
    out = np.full((n, n, x1 - x0), AIR_HU, dtype=np.int16)
    for (cx, cy, cz), (a, b, c), angle, value in _ELLIPSOIDS:
        cos, sin = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        dx, dy = xx - cx, yy - cy
        u = (dx * cos + dy * sin) / a
        v = (-dx * sin + dy * cos) / b
        uv = u * u + v * v                      # (y, x)
        w = (z - cz) / c
        ww = w * w                              # (z,)
        zs = np.flatnonzero(ww <= 1.0)
        ys, xs = np.nonzero(uv <= 1.0)
        if not (zs.size and ys.size):
            continue
        zsl = slice(zs[0], zs[-1] + 1)
        ysl, xsl = slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1)
        inside = uv[None, ysl, xsl] + ww[zsl, None, None] <= 1.0
        out[zsl, ysl, xsl][inside] = value
    return out


def check_phantom_painter(n: int = 64) -> None:
    slabs = [phantom_hu(n, x0, min(n, x0 + 16)) for x0 in range(0, n, 16)]
    assert np.array_equal(np.concatenate(slabs, axis=2), shepp_logan((n, n, n))), "phantom painter differs"


def window_u8(hu: np.ndarray, level: float, width: float) -> np.ndarray:
    low = level - width / 2.0
    return np.clip(np.rint((hu - low) * (255.0 / width)), 0, 255).astype(np.uint8)


def write_ct_volume(path: Path, n: int, noise_hu: float, level: float, width: float, seed: int) -> float:
    """Write the CT-like uint8 volume slab by slab (x slabs: contiguous runs of a VOL file)."""
    start = time.perf_counter()
    slab = 16
    with create_vol(path, (n, n, n), budget=64 * MiB) as writer:
        for x0 in range(0, n, slab):
            x1 = min(n, x0 + slab)
            hu = phantom_hu(n, x0, x1).astype(np.float32)
            if noise_hu:
                hu += np.random.default_rng([seed, x0]).standard_normal(hu.shape, dtype=np.float32) * noise_hu
            writer.write_box((0, 0, x0), window_u8(hu, level, width))
    return time.perf_counter() - start


# --- counting the bytes a store reader asks for --------------------------------------


@dataclass
class Counter:
    requests: int = 0
    nbytes: int = 0
    metadata_requests: int = 0  # zarr.json documents


@contextlib.contextmanager
def counting_gets() -> Iterator[Counter]:
    """Count every ByteStore.get (metadata and chunks) while the block runs."""
    counter = Counter()
    original = ByteStore.get

    def get(self: ByteStore, key: str) -> bytes | None:
        data = original(self, key)
        counter.requests += 1
        counter.metadata_requests += key.endswith("zarr.json")
        counter.nbytes += len(data) if data is not None else 0
        return data

    ByteStore.get = get  # type: ignore[method-assign]
    try:
        yield counter
    finally:
        ByteStore.get = original  # type: ignore[method-assign]


# --- measurements --------------------------------------------------------------------


@dataclass
class LevelRun:
    level: int
    shape: tuple[int, ...]
    bytes_fetched: int     # cumulative
    chunks_read: int       # cumulative
    seconds: float         # cumulative since the refinement started


def refine_once(url: str, keep: bool = False) -> tuple[list[LevelRun], list[np.ndarray], float]:
    """One full refinement (coarsest -> 0) from a freshly opened store."""
    gc.collect()
    t0 = time.perf_counter()
    store = haarvol.open(url)
    opened = time.perf_counter() - t0
    runs, data = [], []
    last = None
    for result in store.refine(store.request(0)):
        runs.append(LevelRun(result.level, result.data.shape, result.bytes_fetched, result.chunks_read,
                             result.seconds))
        if keep:
            data.append(result.data)
        last = result.data
    if not keep:
        data = [last]
    return runs, data, opened


def median_run(runs: list[list[LevelRun]]) -> list[LevelRun]:
    """The run whose total time is the median (a whole, consistent run)."""
    ordered = sorted(runs, key=lambda r: r[-1].seconds)
    return ordered[(len(ordered) - 1) // 2]


def first_preview(url: str, level: int | None = 0) -> tuple[float, Counter, tuple[int, ...]]:
    """Seconds from ``haarvol.open`` to the first LevelResult, and what was fetched."""
    gc.collect()
    with counting_gets() as counter:
        t0 = time.perf_counter()
        store = haarvol.open(url)
        request = store.request(store.levels if level is None else level)
        result = next(iter(store.refine(request)))
        seconds = time.perf_counter() - t0
    return seconds, counter, result.data.shape


def timed(fn: Callable[[], Any], repeat: int, before: Callable[[], Any] | None = None) -> tuple[float, Any]:
    times, value = [], None
    for _ in range(repeat):
        if before is not None:
            before()
        gc.collect()
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), value


def error_figures(reference: np.ndarray, approx: np.ndarray, level: int, peak: float) -> tuple[float, float, float]:
    """Max abs, RMSE, PSNR of ``approx`` (each voxel repeated 2**level times per axis,
    cropped) against ``reference``; an independent check of the store's figures."""
    f = 1 << level
    step = max(f, (8 * MiB // max(1, reference.shape[1] * reference.shape[2])) // f * f)
    max_abs, squares = 0.0, 0.0
    for z0 in range(0, reference.shape[0], step):
        ref = reference[z0 : z0 + step].astype(np.float64)
        block = approx[z0 // f : -(-(z0 + ref.shape[0]) // f)]
        est = np.repeat(np.repeat(np.repeat(block, f, 0), f, 1), f, 2)[: ref.shape[0], : ref.shape[1], : ref.shape[2]]
        diff = np.abs(ref - est)
        max_abs = max(max_abs, float(diff.max()))
        squares += float(np.vdot(diff, diff))
    rmse = math.sqrt(squares / reference.size)
    psnr = math.inf if rmse == 0 else 20 * math.log10(peak / rmse)
    return max_abs, rmse, psnr


def store_files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in files_under(root)}


def compare_stores(a: Path, b: Path) -> tuple[bool, int, str]:
    fa, fb = store_files(a), store_files(b)
    if sorted(fa) != sorted(fb):
        return False, len(fa), f"file lists differ: {sorted(set(fa) ^ set(fb))[:5]}"
    differing = [k for k in fa if fa[k] != fb[k]]
    return not differing, len(fa), (f"{len(differing)} files differ, e.g. {differing[:5]}" if differing else "")


class QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002
        pass


@contextlib.contextmanager
def plain_http_server(folder: Path) -> Iterator[str]:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(QuietHandler, directory=str(folder)))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="raw-http", daemon=True)
    thread.start()
    try:
        host, port = server.server_address[:2]
        yield f"http://{host}:{port}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


@contextlib.contextmanager
def store_http_server(store: Path) -> Iterator[str]:
    server, url = serve_in_thread(store)
    try:
        yield url
    finally:
        server.shutdown()
        server.server_close()


def chunked_sizes(volume: np.ndarray, chunk: tuple[int, ...], codecs: dict[str, Any]) -> dict[str, tuple[int, int]]:
    """Compressed bytes of ``volume`` in a regular chunk grid, edge chunks zero-padded to the
    full chunk shape as zarr stores them; per codec (bytes, chunks)."""
    sizes = {name: 0 for name in codecs}
    count = 0
    for lo in _grid(volume.shape, chunk):
        part = volume[tuple(slice(a, a + c) for a, c in zip(lo, chunk))]
        if part.shape != tuple(chunk):
            padded = np.zeros(chunk, volume.dtype)
            padded[tuple(slice(0, n) for n in part.shape)] = part
            part = padded
        part = np.ascontiguousarray(part)
        for name, codec in codecs.items():
            sizes[name] += len(codec.encode(part))
        count += 1
    return {name: (n, count) for name, n in sizes.items()}


def _grid(shape: tuple[int, ...], chunk: tuple[int, ...]) -> Iterator[tuple[int, ...]]:
    for z in range(0, shape[0], chunk[0]):
        for y in range(0, shape[1], chunk[1]):
            for x in range(0, shape[2], chunk[2]):
                yield (z, y, x)


# --- one volume ----------------------------------------------------------------------


@dataclass
class VolumeReport:
    name: str
    description: str
    path: Path
    shape: tuple[int, ...]
    dtype: str
    source_bytes: int
    file_bytes: int
    meta: Any = None
    levels_local: list[LevelRun] = field(default_factory=list)
    levels_http: list[LevelRun] = field(default_factory=list)
    open_local: float = 0.0
    open_http: float = 0.0
    errors_checked: list[tuple[float, float, float]] = field(default_factory=list)
    exact_local: bool = False
    exact_http: bool = False
    preview: dict[str, Any] = field(default_factory=dict)
    sizes: dict[str, Any] = field(default_factory=dict)
    encode: dict[str, Any] = field(default_factory=dict)


def bench_volume(report: VolumeReport, work: Path, args: argparse.Namespace) -> None:
    path = report.path
    reference = open_volume(path)[...]
    assert reference.shape == report.shape
    peak = float(reference.max()) - float(reference.min())
    big = report.source_bytes > 64 * MiB
    repeat = args.repeat
    enc_repeat = args.encode_repeat_large if big else args.encode_repeat
    print(f"\n== {report.name}: {report.shape} {report.dtype}", flush=True)

    # 4. encode: serial (this store is read below), then Dask
    slug = "".join(c if c.isascii() and c.isalnum() else "-" for c in report.name)
    stores = work / f"stores-{slug}"
    stores.mkdir()
    serial_times, serial_cpu = [], []
    for i in range(enc_repeat):
        target = stores / f"serial-{i}"
        gc.collect()
        c0, t0 = cpu_self(), time.perf_counter()
        meta = haarvol.encode(path, target)
        serial_times.append(time.perf_counter() - t0)
        serial_cpu.append(cpu_self() - c0)
    store = stores / "serial-0"
    report.meta = meta
    bricks = len(brick_boxes(report.shape[:3], meta.brick))
    tasks = -(-bricks // 4)
    print(f"serial encode: {statistics.median(serial_times):.2f} s ({bricks} bricks of {meta.brick}³)", flush=True)

    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, silence_logs=logging.ERROR)
    cluster_start = time.perf_counter() - t0
    scheduler_times, scheduler_cpu, identical = [], [], []
    try:
        probe = Client(cluster)  # to import the task's modules on the workers, and read their CPU time
        assert len(set(probe.run(warm_imports).values()) - {os.getpid()}) == 2
        for i in range(enc_repeat):
            target = stores / f"scheduler-{i}"
            gc.collect()
            w0 = sum(probe.run(cpu_self).values())
            c0, t0 = cpu_self(), time.perf_counter()
            remote = haarvol.encode(path, target, scheduler=cluster.scheduler_address)
            scheduler_times.append(time.perf_counter() - t0)
            scheduler_cpu.append(cpu_self() - c0 + sum(probe.run(cpu_self).values()) - w0)
            identical.append((f"scheduler=ADDRESS run {i + 1}", remote == meta, *compare_stores(store, target)))
        probe.close()
    finally:
        t0 = time.perf_counter()
        cluster.close()
        cluster_close = time.perf_counter() - t0
    workers_times, workers_cpu = [], []
    for i in range(enc_repeat):
        target = stores / f"workers-{i}"
        gc.collect()
        c0, k0, t0 = cpu_self(), cpu_children(), time.perf_counter()
        local = haarvol.encode(path, target, workers=2)
        workers_times.append(time.perf_counter() - t0)
        workers_cpu.append(cpu_self() - c0 + cpu_children() - k0)
        identical.append((f"workers=2 run {i + 1}", local == meta, *compare_stores(store, target)))
    for i in range(1, enc_repeat):
        identical.append((f"serial run {i + 1}", True, *compare_stores(store, stores / f"serial-{i}")))
    report.encode = {
        "serial": statistics.median(serial_times), "scheduler": statistics.median(scheduler_times),
        "workers": statistics.median(workers_times), "cluster_start": cluster_start, "cluster_close": cluster_close,
        "serial_cpu": statistics.median(serial_cpu), "scheduler_cpu": statistics.median(scheduler_cpu),
        "workers_cpu": statistics.median(workers_cpu),
        "repeat": enc_repeat, "bricks": bricks, "tasks": tasks, "identical": identical,
    }
    print(f"dask: cluster start {cluster_start:.2f} s, scheduler= {report.encode['scheduler']:.2f} s, "
          f"workers=2 {report.encode['workers']:.2f} s; identical: {all(i[1] and i[2] for i in identical)}",
          flush=True)
    for name in list(os.listdir(stores)):
        if name != "serial-0":
            shutil.rmtree(stores / name)

    # 1. refinement, local and over HTTP
    runs, kept, _ = refine_once(str(store), keep=True)  # untimed warm-up; keeps every level for checking
    report.exact_local = kept[-1].dtype == reference.dtype and np.array_equal(kept[-1], reference)
    for data, run in zip(kept, runs):
        report.errors_checked.append(error_figures(reference, data, run.level, peak))
    del kept
    local_runs, opens = [], []
    for _ in range(repeat):
        run, _, opened = refine_once(str(store))
        local_runs.append(run)
        opens.append(opened)
    report.levels_local = median_run(local_runs)
    report.open_local = statistics.median(opens)
    with store_http_server(store) as url:
        refine_once(url)  # warm-up: fsspec's HTTP session and the server thread
        http_runs, opens = [], []
        for _ in range(repeat):
            run, data, opened = refine_once(url)
            http_runs.append(run)
            opens.append(opened)
        report.exact_http = data[-1].dtype == reference.dtype and np.array_equal(data[-1], reference)
        del data
        report.levels_http = median_run(http_runs)
        report.open_http = statistics.median(opens)

        # 2. first preview over HTTP, then locally
        preview = report.preview
        preview["http"] = _preview_stats(lambda: first_preview(url), repeat)
        preview["http_coarsest"] = _preview_stats(lambda: first_preview(url, None), repeat)
    store_list = files_under(store)
    preview["local_warm"] = _preview_stats(lambda: first_preview(str(store)), repeat)
    can_drop = drop_os_cache(store_list)
    preview["local_cold"] = _preview_stats(lambda: first_preview(str(store)), repeat,
                                           before=lambda: drop_os_cache(store_list)) if can_drop else None
    print(f"levels: {[(r.level, r.bytes_fetched, round(r.seconds * 1e3, 1)) for r in report.levels_local]} (local ms)"
          f"; http ms {[round(r.seconds * 1e3, 1) for r in report.levels_http]}", flush=True)

    def read_bytes() -> int:
        return len(path.read_bytes())

    def read_volume() -> int:
        return open_volume(path)[...].nbytes

    preview["raw_warm"] = timed(read_bytes, repeat, before=read_bytes)[0]  # before: the file stays cached
    preview["raw_cold"] = timed(read_bytes, repeat, before=lambda: drop_os_cache([path]))[0] if can_drop else None
    preview["raw_volume_warm"] = timed(read_volume, repeat)[0]
    import fsspec

    with plain_http_server(path.parent) as base:
        url = f"{base}/{path.name}"
        fs = fsspec.filesystem("http")
        got = fs.cat_file(url)  # warm-up (and a check)
        assert len(got) == report.file_bytes, (len(got), report.file_bytes)
        del got
        preview["raw_http_fsspec"] = timed(lambda: len(fs.cat_file(url)), repeat)[0]

        def urllib_get() -> int:
            with urllib.request.urlopen(url) as response:
                return len(response.read())

        preview["raw_http_urllib"] = timed(urllib_get, repeat)[0]
    print("preview: " + ", ".join(f"{k} {_ms(v[0] if isinstance(v, tuple) else v)} ms"
                                  for k, v in preview.items() if v is not None), flush=True)

    # 3. size against the same codec on the raw voxels
    import numcodecs

    codecs = {
        "blosc": numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE),
        "zstd": numcodecs.Zstd(level=3),
    }
    level1_chunk = tuple(meta.chunks[0][:3])
    brick = (meta.brick,) * 3
    sizes: dict[str, Any] = {}
    t0 = time.perf_counter()
    sizes["level-1 chunks"] = (level1_chunk, chunked_sizes(reference, level1_chunk, codecs))
    if brick != level1_chunk:
        sizes["brick chunks"] = (brick, chunked_sizes(reference, brick, codecs))
    whole = np.ascontiguousarray(reference)
    sizes["whole (z, y, x)"] = (whole.shape, {k: (len(c.encode(whole)), 1) for k, c in codecs.items()})
    payload = np.frombuffer(path.read_bytes(), np.uint8, offset=VOL_HEADER) if path.suffix == ".vols" else None
    if payload is not None:
        sizes["whole file payload"] = (None, {k: (len(c.encode(payload)), 1) for k, c in codecs.items()})
    report.sizes = {
        "rows": sizes,
        "chunk_bytes": sum(i.stored_bytes for i in meta.level_info),
        "store_bytes": sum(p.stat().st_size for p in store_list),
        "store_files": len(store_list),
        "chunks": sum(1 for p in store_list if p.name != "zarr.json"),
        "seconds": time.perf_counter() - t0,
    }
    print(f"sizes: store {report.sizes['chunk_bytes']:,} chunk bytes; raw blosc level-1 chunks "
          f"{sizes['level-1 chunks'][1]['blosc'][0]:,}", flush=True)
    del reference, whole, payload


def _preview_stats(fn: Callable[[], tuple[float, Counter, tuple[int, ...]]], repeat: int,
                   before: Callable[[], Any] | None = None) -> tuple[float, int, int, tuple[int, ...], int]:
    times, counter, shape = [], None, ()
    for _ in range(repeat):
        if before is not None:
            before()
        seconds, counter, shape = fn()
        times.append(seconds)
    assert counter is not None
    return statistics.median(times), counter.nbytes, counter.requests, shape, counter.metadata_requests


# --- formatting ----------------------------------------------------------------------


def _ms(seconds: float | None) -> str:
    if seconds is None:
        return "n/a"
    ms = seconds * 1e3
    return f"{ms:,.0f}" if ms >= 100 else f"{ms:,.1f}" if ms >= 10 else f"{ms:.2f}"


def _num(n: float) -> str:
    return f"{n:,.0f}"


def _x(a: float | None, b: float | None) -> str:
    if not a or not b:
        return "n/a"
    r = a / b
    return f"{r:,.0f}×" if r >= 100 else f"{r:.1f}×" if r >= 10 else f"{r:.2f}×"


def _pct(store: int, raw: int) -> str:
    p = (store / raw - 1) * 100
    return f"{abs(p):.1f}% {'smaller' if p < 0 else 'larger'}"


def _psnr(p: float) -> str:
    return "∞ (exact)" if math.isinf(p) else f"{p:.2f}"


def level_table(r: VolumeReport) -> list[str]:
    meta = r.meta
    voxels = math.prod(r.shape[:3])
    info = {i.level: i for i in meta.level_info}
    lines = [
        "| level | shape (z, y, x) | stored bytes | cumulative bytes | chunks (cum.) "
        "| bits/voxel (cum. ÷ full-res voxels) | bits per level voxel | local step ms | local cum. ms "
        "| HTTP step ms | HTTP cum. ms | max abs | RMSE | PSNR dB |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    prev_l = prev_h = 0.0
    for loc, hyp in zip(r.levels_local, r.levels_http):
        i = info[loc.level]
        level_voxels = math.prod(loc.shape[:3])
        lines.append(
            f"| {loc.level} | {'×'.join(map(str, loc.shape[:3]))} | {_num(i.stored_bytes)} "
            f"| {_num(loc.bytes_fetched)} "
            f"| {loc.chunks_read} | {loc.bytes_fetched * 8 / voxels:.3f} | {loc.bytes_fetched * 8 / level_voxels:.2f} "
            f"| {_ms(loc.seconds - prev_l)} | {_ms(loc.seconds)} | {_ms(hyp.seconds - prev_h)} | {_ms(hyp.seconds)} "
            f"| {i.max_abs:g} | {i.rmse:.3f} | {_psnr(i.psnr)} |"
        )
        prev_l, prev_h = loc.seconds, hyp.seconds
    return lines


def level_checks(r: VolumeReport) -> tuple[bool, bool, float]:
    """(bytes fetched per level == stored bytes, errors recomputed == store figures, worst rel. diff)"""
    info = {i.level: i for i in r.meta.level_info}
    prev, bytes_ok = 0, True
    for run in r.levels_local:
        bytes_ok &= run.bytes_fetched - prev == info[run.level].stored_bytes
        prev = run.bytes_fetched
    worst, errors_ok = 0.0, True
    for run, (max_abs, rmse, psnr) in zip(r.levels_local, r.errors_checked):
        i = info[run.level]
        errors_ok &= max_abs == i.max_abs and (math.isinf(psnr) == math.isinf(i.psnr))
        if rmse or i.rmse:
            worst = max(worst, abs(rmse - i.rmse) / max(rmse, i.rmse))
    return bytes_ok, errors_ok and worst < 1e-9, worst


def preview_table(r: VolumeReport) -> list[str]:
    p = r.preview
    coarsest = r.meta.levels
    shape = "×".join(map(str, p["local_warm"][3][:3]))
    raw_bytes = r.file_bytes

    def store_row(label: str, stats: tuple | None, raw_s: float | None, raw_label: str) -> str:
        if stats is None:
            return f"| {label} | n/a | | | | | |"
        seconds, nbytes, requests, _, metadata = stats
        return (f"| {label} | {_ms(seconds)} | {_num(nbytes)} | {requests} ({metadata} zarr.json) | {raw_label} "
                f"| {_x(raw_s, seconds)} "
                f"| {_x(raw_bytes, nbytes)} |")

    lines = [
        "| what | ms (median) | bytes | requests / files | compared with | raw ÷ preview: time "
        "| raw ÷ preview: bytes |",
        "|---|---:|---:|---:|---|---:|---:|",
        store_row(f"preview (level {coarsest}, {shape}): `haarvol.open` + first result of `refine(request(0))`, "
                  "local, OS cache warm", p["local_warm"], p["raw_warm"], "raw file read, warm"),
        store_row("the same, local, OS cache dropped", p["local_cold"], p["raw_cold"], "raw file read, dropped"),
        store_row("the same, loopback HTTP (`serve_in_thread`)", p["http"], p["raw_http_fsspec"],
                  "raw download, fsspec"),
        store_row(f"loopback HTTP, `refine(request({coarsest}))`: only the approximation's metadata",
                  p["http_coarsest"], p["raw_http_fsspec"], "raw download, fsspec"),
        f"| raw file: `Path.read_bytes()`, OS cache warm | {_ms(p['raw_warm'])} | {_num(raw_bytes)} | 1 file | | | |",
        f"| raw file: `Path.read_bytes()`, OS cache dropped | {_ms(p['raw_cold'])} | {_num(raw_bytes)} "
        "| 1 file | | | |",
        f"| raw file: `open_volume(path)[...]` ((z, y, x) array), warm | {_ms(p['raw_volume_warm'])} | "
        f"{_num(raw_bytes)} | 1 file | | | |",
        f"| raw file downloaded whole over loopback HTTP (`http.server`), fsspec `cat_file` | "
        f"{_ms(p['raw_http_fsspec'])} | {_num(raw_bytes)} | 1 | | | |",
        f"| the same, `urllib.request.urlopen().read()` | {_ms(p['raw_http_urllib'])} | {_num(raw_bytes)} | 1 | | | |",
        "",
        "*raw ÷ preview* above 1: the preview arrives that many times sooner (or with that many times fewer bytes) "
        "than the whole raw volume read the same way. Requests: every `ByteStore.get` (the root zarr.json, "
        "the array zarr.json documents the reader fetched and the chunks), one after another.",
    ]
    return lines


def size_table(r: VolumeReport) -> list[str]:
    s = r.sizes
    chunk_bytes, store_bytes = s["chunk_bytes"], s["store_bytes"]
    lines = [
        f"Store: {_num(chunk_bytes)} bytes in {s['chunks']} chunks (the levels' stored bytes; 4 bytes of crc32c each "
        f"included), {_num(store_bytes)} bytes in all {s['store_files']} files with the zarr.json metadata; "
        f"source voxels {_num(r.source_bytes)} bytes ({chunk_bytes * 8 / math.prod(r.shape[:3]):.3f} bits/voxel).",
        "",
        "| raw voxels compressed with | chunking | chunks | raw compressed bytes | bits/voxel | store chunks vs raw "
        "| store incl. metadata vs raw |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    names = {"blosc": "Blosc zstd clevel 5, byte shuffle (the store's codec)", "zstd": "plain zstd level 3"}
    for key in ("blosc", "zstd"):
        for label, (chunk, by_codec) in s["rows"].items():
            nbytes, count = by_codec[key]
            if label == "whole file payload":
                how = "whole volume, the file's own order (x slowest, z fastest)"
            elif label.startswith("whole"):
                how = "whole volume, (z, y, x) C order"
            else:
                how = (f"{'×'.join(map(str, chunk))} (z, y, x), "
                       + ("the level-1 chunk shape" if label == "level-1 chunks" else
                          "the brick: the footprint of one level-1 chunk") + "; edge chunks zero-padded")
            lines.append(f"| {names[key]} | {how} | {count} | {_num(nbytes)} | "
                         f"{nbytes * 8 / math.prod(r.shape[:3]):.3f} | {_pct(chunk_bytes, nbytes)} | "
                         f"{_pct(store_bytes, nbytes)} |")
    return lines


def encode_table(r: VolumeReport) -> list[str]:
    e = r.encode
    mb = r.source_bytes / 1e6
    serial = e["serial"]
    def cpu(key: str, wall: float) -> str:
        return f"{e[key]:.1f} | {e[key] / wall:.2f}"

    start_plus = e["cluster_start"] + e["scheduler"]
    lines = [
        "| encoder | seconds (median) | MB/s of source | speed-up vs serial | CPU s (user + sys) | cores busy |",
        "|---|---:|---:|---:|---:|---:|",
        f"| serial (`haarvol.encode(src, store)`) | {serial:.2f} | {mb / serial:.1f} | 1.00× "
        f"| {cpu('serial_cpu', serial)} |",
        f"| Dask, `scheduler=` running LocalCluster (2 worker processes, started outside the timing) "
        f"| {e['scheduler']:.2f} | {mb / e['scheduler']:.1f} | {_x(serial, e['scheduler'])} "
        f"| {cpu('scheduler_cpu', e['scheduler'])} |",
        f"| Dask, cluster start ({e['cluster_start']:.2f} s) + the run above "
        f"| {start_plus:.2f} | {mb / start_plus:.1f} | {_x(serial, start_plus)} | | |",
        f"| Dask, `workers=2` (starts and closes its own cluster inside the timing) | {e['workers']:.2f} "
        f"| {mb / e['workers']:.1f} | {_x(serial, e['workers'])} | {cpu('workers_cpu', e['workers'])} |",
    ]
    return lines


def render(reports: list[VolumeReport], args: argparse.Namespace, command: str, elapsed: float,
           generation: dict[str, Any]) -> str:
    lines = [
        "# haarvol progressive store: bytes, time and error per level",
        *report_header("bench_stream.py", command),
        f"- Platform: {platform.platform()} ({platform.machine()})",
        f"- CPU: {cpu_model()}; logical CPUs: {os.cpu_count()} (usable: {len(os.sched_getaffinity(0))}); "
        f"memory: {memory_total()}",
        f"- Python {platform.python_version()} ({platform.python_implementation()}), `{sys.executable}`",
        f"- numpy {np.__version__}; zarr {version('zarr')}; numcodecs {version('numcodecs')}; dask {version('dask')}; "
        f"distributed {version('distributed')}; fsspec {version('fsspec')}; aiohttp {version('aiohttp')}; "
        f"haarvol {haarvol.__version__} (compiled kernel: {'yes' if haarvol.compiled_kernel_available() else 'no'})",
        f"- haarvol source: {generation['revision']}",
        f"- Temporary files: {generation['tmp_fs']}",
        _contention_line(generation["contention"]),
        "",
        "## Volumes",
        "",
    ]
    for r in reports:
        m = r.meta
        lines.append(f"- **{r.name}**: {r.description} {'×'.join(map(str, r.shape))} {r.dtype}, "
                     f"{_num(r.source_bytes)} bytes of voxels; `.vols` file {_num(r.file_bytes)} bytes. "
                     f"Store: `haarvol.encode` defaults — {m.levels} levels, lossless, bricks of {m.brick}³ "
                     f"({r.encode['bricks']} brick{'s' if r.encode['bricks'] > 1 else ''}), chunks per level "
                     f"{', '.join(f'L{k + 1} ' + '×'.join(map(str, c)) for k, c in enumerate(m.chunks[:-1]))}, "
                     f"approximation {'×'.join(map(str, m.chunks[-1]))}; codec Blosc {m.codec.cname} clevel "
                     f"{m.codec.clevel} {m.codec.shuffle} + crc32c, zigzag details "
                     f"({m.approx_dtype} approximation, {m.detail_dtype} details stored as "
                     f"u{m.detail_dtype.itemsize}).")
    g = generation
    lines += [
        "",
        f"The CT-like volume was generated for this run, slab by slab (16-voxel x slabs, the file's contiguous "
        f"axis) into a `.vols` in the temporary directory, in {g['seconds']:.1f} s: the ellipsoids of "
        f"`haarvol.phantom.shepp_logan` (the slab painter reproduces `shepp_logan((64, 64, 64))` exactly; "
        f"checked) in HU, plus white Gaussian noise of σ = {g['noise']:g} HU (numpy `default_rng([{g['seed']}, x0])` "
        f"per slab), mapped to uint8 through a soft-tissue window (level {g['level']:g} HU, width {g['width']:g} HU: "
        f"air is 0, bone saturates at 255, brain ≈ 121 ± {g['noise'] * 255 / g['width']:.1f} grey levels). "
        "Its noise is uncorrelated, which makes the detail coefficients inside the head hard to compress: "
        "a pessimistic case for the store, an easy one for any codec outside it (air is all zeros).",
        "",
        "## Method",
        "",
        f"- Refinement: `store = haarvol.open(url)` then `for result in store.refine(store.request(0))` — the whole "
        "volume from the coarsest level to level 0. *Step* = the difference of consecutive `result.seconds` "
        "(cumulative since the refinement started): fetching, verifying (crc32c) and decompressing that level's "
        "detail chunks (and the zarr.json of each array the reader has not read yet) plus one inverse Haar "
        "cycle; for the coarsest level, the approximation's chunks. A fresh `haarvol.open` (empty chunk "
        f"cache) for every run; one untimed warm-up run, then {args.repeat} timed runs; the table shows the run "
        "with the median total time. Stored bytes, max abs, RMSE and PSNR are the store's own figures "
        "(`result.stored`, written by the encoder); PSNR uses the source's value range as the peak.",
        "- *Local* reads the store folder (OS page cache warm); *HTTP* reads it over loopback from "
        "`haarvol.serve.serve_in_thread(store)` on 127.0.0.1 (HTTP/1.0, one connection per file; fsspec/aiohttp "
        "client, its session opened by the warm-up run).",
        "- *bits/voxel* = cumulative bytes × 8 ÷ the volume's full-resolution voxels (raw is 8); *bits per level "
        "voxel* = cumulative bytes × 8 ÷ the voxels delivered at that level.",
        f"- First preview: wall time from before `haarvol.open(url)` to the first `LevelResult` (the coarsest "
        f"level), median of {args.repeat}; bytes and requests count every `ByteStore.get` (metadata included; a "
        "counting wrapper installed only for these runs). *OS cache dropped*: `posix_fadvise(POSIX_FADV_DONTNEED)` "
        "on every file of the store (or on the raw file) before each run. Raw: `Path.read_bytes()` of the `.vols`, "
        "`open_volume(path)[...]` (the whole volume as a (z, y, x) array, haarvol's paged reader), and a whole-file "
        "GET from a plain `http.server.ThreadingHTTPServer` serving the file's folder on 127.0.0.1.",
        "- Size: the raw voxels compressed with `numcodecs.Blosc(cname='zstd', clevel=5, shuffle=Blosc.SHUFFLE)` "
        "(the store's codec; byte shuffle is a no-op on uint8, typesize 1) and `numcodecs.Zstd(level=3)`, in the "
        "store's level-1 chunk shape, in bricks (the source footprint of one level-1 chunk) and whole; edge chunks "
        "are zero-padded to the full chunk shape, as zarr stores the store's own edge chunks. The store's chunks "
        "carry 4 bytes of crc32c each; the raw figures carry none.",
        f"- Encode: MB/s = source voxel bytes ÷ 10⁶ ÷ seconds; median of {args.encode_repeat} runs per row for a "
        f"volume up to 64 MiB, {args.encode_repeat_large} for a larger one (to keep the default run short). "
        "*CPU s*: user + system CPU time of this process plus, for `scheduler=`, the workers' (read with "
        "`client.run(getrusage)` around each run) and, for `workers=2`, its reaped worker processes' "
        "(`RUSAGE_CHILDREN`, their start-up included); *cores busy* = CPU s ÷ seconds. Blosc compresses with "
        "numcodecs' default 2 threads in every process. Each run writes a fresh "
        "store folder (the encoder also computes every level's error figures). Dask: "
        "`LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host='127.0.0.1')`, started (and "
        "haarvol, zarr and numcodecs imported on its workers) before the timed "
        "`haarvol.encode(src, store, scheduler=cluster.scheduler_address)` runs; `workers=2` starts and closes "
        "a cluster of its own inside the timing. The encoder hands Dask one task per 4 bricks. Every store is "
        "compared with the first serial store file by file (every chunk and zarr.json) and its returned metadata "
        "with the serial one.",
        "",
    ]
    for r in reports:
        bytes_ok, errors_ok, worst = level_checks(r)
        e = r.encode
        all_identical = all(i[1] and i[2] for i in e["identical"])
        lines += [
            f"## {r.name}",
            "",
            f"### Per level (coarsest first), local and loopback HTTP",
            "",
            *level_table(r),
            "",
            f"`haarvol.open` itself (root zarr.json; before the timings above): local {_ms(r.open_local)} ms, "
            f"HTTP {_ms(r.open_http)} ms.",
            "",
            "Checks: level 0 equals the source bit for bit — local "
            f"{'yes' if r.exact_local else '**NO**'}, HTTP {'yes' if r.exact_http else '**NO**'}; bytes fetched per "
            f"level equal the level's stored bytes: {'yes' if bytes_ok else '**NO**'}; error figures recomputed "
            "independently from the delivered levels (each voxel repeated 2^level times per axis) match the store's: "
            f"{'yes' if errors_ok else '**NO**'} (max abs equal, RMSE within {worst:.1e} relative).",
            "",
            "### Time and bytes to the first preview",
            "",
            *preview_table(r),
            "",
            "### Store size against the same codec on the raw voxels",
            "",
            *size_table(r),
            "",
            "### Encode throughput, serial and Dask",
            "",
            f"Source {_num(r.source_bytes)} bytes; {e['bricks']} brick(s) of {r.meta.brick}³ → {e['tasks']} Dask "
            f"task(s) for 2 workers; {e['repeat']} run(s) per row. Cluster start {e['cluster_start']:.2f} s, "
            f"close {e['cluster_close']:.2f} s.",
            "",
            *encode_table(r),
            "",
            f"Byte-identical to the serial store: {'yes, every file' if all_identical else '**NO**'} ("
            + "; ".join(f"{name}: {count} files{', ' + why if why else ''}{'' if same_meta else ', metadata differs'}"
                        for name, same_meta, same, count, why in e["identical"]) + ").",
            "",
        ]
        if e["tasks"] < 2:
            lines += [f"With {e['bricks']} brick(s) there is a single Dask task: one worker does all the work and "
                      "the other idles, so Dask can only add overhead here.", ""]
    lines += [f"Total run time: {elapsed:.0f} s.", ""]
    return "\n".join(lines)


def _contention_line(c: dict[str, Any]) -> str:
    others = max(0.0, c["busy"] - c["ours"])
    return (f"- Other load during the run: load average {c['load_start'][0]:.2f} at the start, "
            f"{c['load_end'][0]:.2f} at the end; of {c['capacity']:.0f} CPU-seconds available, this benchmark's "
            f"processes used {c['ours']:.0f} and the rest of the machine {others:.0f} "
            f"({others / c['capacity']:.0%}; /proc/stat busy time minus this process tree's), steal "
            f"{c['steal']:.1f} s. A large share of other load makes every timing here slower and noisier.")




def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a 256³ CT-like volume instead of 512³")
    parser.add_argument("--size", type=int, default=None, help="edge of the CT-like volume (default 512; 256 quick)")
    parser.add_argument("--repeat", type=int, default=3, help="timed refinement / preview / read runs (default 3)")
    parser.add_argument("--encode-repeat", type=int, default=3,
                        help="encode runs per encoder for volumes up to 64 MiB (default 3; larger: 1)")
    parser.add_argument("--encode-repeat-large", type=int, default=2,
                        help="encode runs per encoder for volumes over 64 MiB (default 2)")
    parser.add_argument("--noise-hu", type=float, default=10.0, help="noise of the CT-like volume (default 10 HU)")
    parser.add_argument("--window", type=float, nargs=2, default=(40.0, 400.0), metavar=("LEVEL", "WIDTH"),
                        help="uint8 window of the CT-like volume in HU (default 40 400)")
    parser.add_argument("--seed", type=int, default=20240607)
    parser.add_argument("--tmpdir", default=None, help="where the generated volume and stores go")
    parser.add_argument("-o", "--output", default=str(DEFAULT_OUTPUT), help="markdown report (written atomically)")
    args = parser.parse_args(argv)
    size = args.size or (256 if args.quick else 512)
    if args.quick:
        args.repeat = min(args.repeat, 2)
        args.encode_repeat = min(args.encode_repeat, 2)
        args.encode_repeat_large = 1
    started = time.perf_counter()
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(shlex.quote(a) for a in [sys.executable, "benchmarks/bench_stream.py", *given])

    warnings.filterwarnings("ignore", message="Port .* is already in use")  # another process's dashboard
    load_start = os.getloadavg()
    busy0, steal0 = machine_cpu()
    ours0 = cpu_self() + cpu_children()
    check_phantom_painter()
    reports = []
    with tempfile.TemporaryDirectory(prefix="haarvol-bench-stream-", dir=args.tmpdir) as folder:
        work = Path(folder)
        ct_path = work / "raw" / f"ct_phantom_{size}.vols"
        ct_path.parent.mkdir()
        level, width = args.window
        gen_s = write_ct_volume(ct_path, size, args.noise_hu, level, width, args.seed)
        generation = {"seconds": gen_s, "noise": args.noise_hu, "level": level, "width": width, "seed": args.seed,
                      "tmp_fs": filesystem_of(os.path.realpath(folder)), "revision": source_revision()}
        print(f"generated {ct_path.name} in {gen_s:.1f} s", flush=True)
        volumes = [
            ("Colin27 T1 MRI", "the sample `samples/data/colin27_t1.vols`,", SAMPLE),
            (f"CT-like phantom {size}³", "a generated CT-like volume (below),", ct_path),
        ]
        for name, description, path in volumes:
            src = open_volume(path)
            shape, dtype = tuple(src.shape), np.dtype(src.dtype)
            src.source.close()
            report = VolumeReport(name, description, path, shape,
                                  str(dtype), math.prod(shape) * dtype.itemsize, path.stat().st_size)
            bench_volume(report, work, args)
            reports.append(report)
    elapsed = time.perf_counter() - started
    busy1, steal1 = machine_cpu()
    ours = cpu_self() + cpu_children() - ours0  # every Dask worker has been reaped by now
    generation["contention"] = {
        "load_start": load_start, "load_end": os.getloadavg(), "busy": busy1 - busy0, "steal": steal1 - steal0,
        "ours": ours, "capacity": elapsed * os.cpu_count(),
    }
    end_revision = source_revision()
    if end_revision != generation["revision"]:
        generation["revision"] += (f" at the start; **{end_revision} at the end: the source changed during the "
                                   "run, so processes started later (Dask workers) may have run other code**")
    text = render(reports, args, command, elapsed, generation)
    print(text)
    write_atomic(Path(args.output), text)
    print(f"written to {args.output} ({elapsed:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

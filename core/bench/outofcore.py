"""Section 4: out-of-core encoding: peak resident memory and throughput of encoding a
source several times larger than the memory budget, serially and on a 2-worker Dask
LocalCluster; then the encoder's scaling (1 and 2 cores of brick threads in one process,
1 and 2 Dask worker processes) on a CT-like int16 volume at the default budget, against
compressing that store's coefficients on all cores. Each encode runs in a fresh child
process, so that its peak is its own."""

from __future__ import annotations

import json
import math
import os
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from haarvol.bench.ceilings import COMPRESS_ALL, _compressing, store_chunks
from haarvol.bench.data import SAMPLE_VOLS, phantom_hu, write_ct_vols
from haarvol.bench.machine import Load, child_figures, usable_cpus
from haarvol.bench.report import CEILING, Context, Section, Table, optional, save_plot
from haarvol.io.sources.vol import open_vol
from haarvol.store.chunks import decode_stored_chunk

__all__ = ["run", "peak_kib"]

MiB = 1 << 20


def peak_kib() -> int:
    """This process's peak resident set in KiB: VmHWM, which starts afresh at exec (a
    forked child's ru_maxrss would start from its parent's), else ru_maxrss."""
    try:
        with open("/proc/self/status") as handle:
            return int(handle.read().split("VmHWM:")[1].split()[0])
    except (OSError, IndexError, ValueError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _warm_worker() -> int:
    """Run on each Dask worker before the timing: import what a brick task needs."""
    import numcodecs  # noqa: F401
    import zarr  # noqa: F401

    import haarvol.encoder.runner  # noqa: F401
    import haarvol.io.sources.formats  # noqa: F401

    return peak_kib()


def child(source: str, store: str, budget: int, workers: int, cores: int = 0) -> dict[str, Any]:
    """One encode, in this (fresh) process: the figures as a dict for JSON. ``workers``:
    on a LocalCluster of that many processes; ``cores`` > 0: this process (its brick and
    codec threads) pinned to that many CPUs first."""
    import logging

    if cores:
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:cores])

    import numcodecs  # noqa: F401 - imported before the baseline, as the encode needs them
    import zarr  # noqa: F401

    import haarvol

    out: dict[str, Any] = {}
    cluster = client = None
    if workers:
        from distributed import Client, LocalCluster

        t0 = time.perf_counter()
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
        out["worker_after_imports_kib"] = max(client.run(_warm_worker).values())
        out["cluster_start"] = time.perf_counter() - t0
    try:
        out["before_kib"] = peak_kib()   # the peak so far: imports (and the Dask client), no voxel read yet
        t0 = time.perf_counter()
        meta = haarvol.encode(source, store, budget=budget, scheduler=cluster.scheduler_address if cluster else None)
        out["seconds"] = time.perf_counter() - t0
        out["stored_bytes"] = sum(info.stored_bytes for info in meta.level_info)
        if client is not None:
            out["worker_peak_kib"] = max(client.run(peak_kib).values())
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    out["peak_kib"] = peak_kib()
    return out


def run_child(source: Path, store: Path, budget: int, workers: int, cores: int = 0) -> dict[str, Any]:
    return child_figures([sys.executable, "-m", __name__, "--child", str(source), str(store), str(budget),
                          str(workers), str(cores)], "out-of-core")


def write_ct_int16(path: Path, n: int, *, noise_hu: float = 10.0, seed: int = 20240607) -> None:
    """A CT-like int16 ``.npy`` of ``n``³ in HU: the phantom plus Gaussian noise, painted
    64 x-columns at a time into a memory map."""
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.int16, shape=(n, n, n))  # type: ignore[no-untyped-call]  # untyped in numpy 1.26
    for x0 in range(0, n, 64):
        hu = phantom_hu(n, x0, min(n, x0 + 64)).astype(np.float32)
        hu += np.random.default_rng([seed, x0]).standard_normal(hu.shape, dtype=np.float32) * noise_hu
        out[:, :, x0 : x0 + 64] = np.rint(hu).astype(np.int16)
    out.flush()
    del out


def ceiling_of(store: Path, cores: int) -> tuple[float, int]:
    """Seconds to compress ``store``'s coefficient chunks with its codec on ``cores``
    threads (best of 3, the ceilings section's measure) and their bytes."""
    arrays = [decode_stored_chunk(raw, info, key) for key, info, raw in store_chunks(store)]
    compress = _compressing(arrays, cores)
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        compress()
        best = min(best, time.perf_counter() - t0)
    return best, sum(a.nbytes for a in arrays)


def scaling(ctx: Context, section: Section) -> None:
    """The encode's scaling table: brick threads on 1 and 2 cores, Dask on 1 and 2 worker
    processes, each against the ceiling measured on its store in this run."""
    edge = 192 if ctx.quick else 512
    source = ctx.work / f"ct_int16_{edge}.npy"
    write_ct_int16(source, edge)
    size = edge**3 * 2
    cores = usable_cpus()
    has_dask = optional("distributed") is not None
    load = Load()
    t0 = time.perf_counter()
    table = Table(["encoder", "workers", "seconds", "MB/s", "peak RSS MiB", "stored bytes", "÷ ceiling"])
    rows = [("threads (in-process, the default)", 1, 0, 1), ("threads (in-process, the default)", cores, 0, cores),
            ("Dask LocalCluster processes", 1, 1, 0), ("Dask LocalCluster processes", 2, 2, 0)]
    ceiling = None
    stores = [ctx.work / f"scaling-{i}.zarr" for i in range(len(rows))]
    try:
        for (label, count, workers, pinned), store in zip(rows, stores):
            if workers and not has_dask:
                table.add(label, count, "dask[distributed] not installed", None, None, None, "")
                continue
            ctx.log(f"[4] scaling: {label}, {count}")
            r = run_child(source, store, 0, workers, pinned)  # budget 0: the default
            if ceiling is None:
                ceiling = ceiling_of(store, cores)
            table.add(label, count, r["seconds"], size / r["seconds"] / 1e6, r["peak_kib"] / 1024,
                      r["stored_bytes"], f"{ceiling[0] / r['seconds']:.3g}×")
    finally:
        source.unlink()
        for store in stores:
            shutil.rmtree(store, ignore_errors=True)
    table.ratio("seconds", "threads (in-process, the default)")
    elapsed = time.perf_counter() - t0
    section.table(
        f"Encode scaling: CT-like {edge}³ int16", table,
        f"The phantom in HU plus Gaussian noise (σ 10 HU), {size:,} bytes as `.npy`, default budget and settings "
        f"(`haarvol.encode(source, store)`). *threads*: one process, its brick threads and codec threads on 1 "
        f"or {cores} CPUs (`sched_setaffinity` in the child before the encode); *Dask*: `scheduler=` a LocalCluster "
        "of N single-threaded worker processes started outside the timing. *÷ ceiling*: the time to compress this "
        f"store's {ceiling[1] if ceiling else 0:,} coefficient bytes with its codec on all {cores} cores "
        f"({ceiling[0] if ceiling else math.nan:.3f} s, best of 3, in this run) ÷ the encode's time. "
        "In-process threads are the default because Dask's workers each pay for their own process "
        "(imports, a reopened source, the results pickled back) and each encodes one brick at a time, while "
        "the threads share one page cache and overlap the transform of one brick with another's compression.\n"
        + load.line(elapsed))


def run(ctx: Context) -> Section:
    section = Section("4. Out-of-core encoding")
    edge = 192 if ctx.quick else 512
    ct = ctx.work / f"ct_like_{edge}.vols"
    painted = write_ct_vols(ct, edge)
    # 2.75 MiB is about the least a 64³ uint8 brick needs (choose_brick)
    small = 11 * MiB // 4
    colin, phantom = ctx.volumes
    # (name, source, budget, the volume whose ceiling bounds it, whether that is another volume's)
    cases = [("Colin27 T1 MRI", SAMPLE_VOLS, small, colin, ctx.quick),   # quick: the ceilings saw a crop
             (f"CT-like {edge}³ uint8", ct, small if ctx.quick else 32 * MiB, phantom, True)]
    has_dask = optional("distributed") is not None
    section.text(
        "`haarvol.encode(source, store, budget=B)` of a `.vols` read through haarvol's paged reader, the source "
        "several times larger than the budget B, each encode in a fresh `python -m haarvol.bench.outofcore` "
        "child process. Peak RSS = the child's VmHWM (and each Dask worker's, read with `client.run` before "
        "the cluster closes); *before encode* is the peak just before `haarvol.encode` is called (numpy, zarr, "
        "numcodecs, haarvol and for Dask the client imported, no voxel read), so *peak − before* is what the "
        "encode itself added. Dask: "
        "`LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host='127.0.0.1')` started (and the "
        "task's modules imported on its workers) outside the timing; `scheduler=` its address. MB/s = source "
        "bytes ÷ 10⁶ ÷ seconds. The budget bounds the encoder's bricks and page cache, not the interpreter "
        "and its libraries. *÷ ceiling*: against section 0's store codec compressing on every core (the CT-like "
        "source against the CT phantom's, voxels per second).",
        "",
        f"The CT-like source is the phantom's ellipsoids in HU plus Gaussian noise (σ 10 HU) through a "
        f"soft-tissue window (level 40, width 400) to uint8, painted 16 x-columns at a time into the `.vols` "
        f"({painted:.1f} s; never whole in memory).",
        "")
    figures: dict[str, dict[str, dict[str, Any]]] = {}
    for name, source, budget, volume, borrowed in cases:
        ctx.log(f"[4] {name}")
        size = source.stat().st_size
        probe = open_vol(source)
        voxels = math.prod(probe.shape)
        probe.close()
        table = Table(["encoder", "seconds", "MB/s", "peak RSS MiB", "before encode MiB", "peak − before MiB",
                       "worker peak RSS MiB", "stored bytes", CEILING])
        figures[name] = {}
        rows = [("serial", 0)] + [("Dask, 2 workers", 2)]
        for label, workers in rows:
            if workers and not has_dask:
                table.add(label, "dask[distributed] not installed", None, None, None, None, None, None, "")
                continue
            r = run_child(source, ctx.work / f"ooc-{source.stem}-{workers}.zarr", budget, workers)
            figures[name][label] = r
            table.add(label, r["seconds"], size / r["seconds"] / 1e6, r["peak_kib"] / 1024,
                      r["before_kib"] / 1024, (r["peak_kib"] - r["before_kib"]) / 1024,
                      r["worker_peak_kib"] / 1024 if workers else "", r["stored_bytes"],
                      ctx.bound(volume, COMPRESS_ALL, voxels, r["seconds"], borrowed=borrowed))
        table.ratio("seconds", "serial")
        table.ratio("MB/s", "serial")
        note = (f"Source {size:,} bytes, budget {budget / MiB:g} MiB: {size / budget:.1f}× the budget."
                + (f" Dask cluster start (not timed above): {figures[name]['Dask, 2 workers']['cluster_start']:.1f} s; "
                   f"a worker's peak after its imports: "
                   f"{figures[name]['Dask, 2 workers']['worker_after_imports_kib'] / 1024:.0f} MiB."
                   if "Dask, 2 workers" in figures[name] else ""))
        section.table(f"{name}", table, note)

    def draw(axes: list[Any]) -> None:
        names = list(figures)
        for ax, (key, ylabel) in zip(axes, (("peak", "MiB the encode added to the peak"), ("speed", "MB/s"))):
            for i, name in enumerate(names):
                budget = cases[i][2] / MiB
                for j, (label, r) in enumerate(figures[name].items()):
                    value = ((r["peak_kib"] - r["before_kib"]) / 1024 if key == "peak"
                             else cases[i][1].stat().st_size / r["seconds"] / 1e6)
                    ax.bar(i + 0.4 * j, value, 0.4, color=("tab:blue", "tab:orange")[j],
                           label=label if i == 0 else None)
                    if key == "peak" and "worker_peak_kib" in r:
                        ax.bar(i + 0.4 * j, (r["worker_peak_kib"] - r["worker_after_imports_kib"]) / 1024, 0.15,
                               color="tab:red", label="a Dask worker" if i == 0 else None)
                if key == "peak":
                    ax.hlines(budget, i - 0.2, i + 0.6, colors="black", linestyles="--",
                              label="memory budget" if i == 0 else None)
            ax.set_xticks([i + 0.2 for i in range(len(names))])
            ax.set_xticklabels(names)
            ax.set_ylabel(ylabel)
            ax.grid(True, axis="y", alpha=0.3)
            ax.legend(fontsize=7)

    save_plot(ctx, section, "bench-outofcore.png", draw, panels=2,
              title="Encoding a source larger than the budget: memory added and throughput")
    scaling(ctx, section)
    return section


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        source, store, budget, workers, cores = sys.argv[2:7]
        print(json.dumps(child(source, store, int(budget), int(workers), int(cores))), flush=True)
        os._exit(0)   # the Dask cluster's threads are closed; skip interpreter teardown
    sys.exit(f"usage: python -m {__name__} --child SOURCE STORE BUDGET WORKERS CORES")

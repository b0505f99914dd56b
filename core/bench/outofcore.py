"""Section 4: out-of-core encoding: peak resident memory and throughput of encoding a
source several times larger than the memory budget, serially and on a 2-worker Dask
LocalCluster, each run in a fresh child process so that its peak is its own."""

from __future__ import annotations

import json
import math
import os
import resource
import sys
import time
from pathlib import Path
from typing import Any

from haarvol.bench.ceilings import COMPRESS_ALL
from haarvol.bench.data import SAMPLE_VOLS, write_ct_vols
from haarvol.bench.machine import child_figures
from haarvol.bench.report import CEILING, Context, Section, Table, optional, save_plot
from haarvol.io.sources.vol import open_vol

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


def child(source: str, store: str, budget: int, workers: int) -> dict[str, Any]:
    """One encode, in this (fresh) process: the figures as a dict for JSON."""
    import logging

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


def run_child(source: Path, store: Path, budget: int, workers: int) -> dict[str, Any]:
    return child_figures([sys.executable, "-m", __name__, "--child", str(source), str(store), str(budget),
                          str(workers)], "out-of-core")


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
    return section


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        source, store, budget, workers = sys.argv[2:6]
        print(json.dumps(child(source, store, int(budget), int(workers))), flush=True)
        os._exit(0)   # the Dask cluster's threads are closed; skip interpreter teardown
    sys.exit(f"usage: python -m {__name__} --child SOURCE STORE BUDGET WORKERS")

"""Section 2: speed against error.

The time to each level of the store (open, fetch, reconstruct), from the store folder
and over loopback HTTP, against the error reached; the first level (the preview)
against reading or downloading the whole raw volume.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import http.server
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from haarvol.bench.ceilings import NP_LOAD
from haarvol.bench.report import CEILING, Context, Section, Table, Volume, median_of, save_plot

__all__ = ["run", "timed_refinement", "plain_http_server"]


@dataclass
class LevelTime:
    level: int
    shape: tuple[int, ...]
    bytes: int            # cumulative
    max_abs: float
    psnr: float
    fetch: float = 0.0    # this level's step()s that read chunks
    reconstruct: float = 0.0   # this level's step()s that ran an inverse cycle
    total: float = 0.0    # since before haarvol.open


@dataclass
class Run:
    opened: float
    levels: list[LevelTime] = field(default_factory=list)


def timed_refinement(url: str) -> Run:
    """Open the store and refine it to level 0 one ``step()`` at a time, splitting each
    level's time into steps that fetched chunks and steps that reconstructed."""
    import haarvol

    gc.collect()
    t0 = time.perf_counter()
    store = haarvol.open(url)
    run = Run(time.perf_counter() - t0)
    refinement = store.refine(store.request(0))
    stats = store.reader.stats
    fetch = reconstruct = 0.0
    seen = None
    while not refinement.done:
        before = stats.chunks_read + stats.cache_hits
        s0 = time.perf_counter()
        refinement.step()
        spent = time.perf_counter() - s0
        if stats.chunks_read + stats.cache_hits != before:
            fetch += spent
        else:
            reconstruct += spent
        current = refinement.current
        if current is not None and current is not seen:
            seen = current
            run.levels.append(LevelTime(current.level, current.data.shape, current.bytes_fetched,
                                        current.stored.max_abs, current.stored.psnr, fetch, reconstruct,
                                        time.perf_counter() - t0))
            fetch = reconstruct = 0.0
    return run


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        pass


@contextlib.contextmanager
def plain_http_server(folder: Path) -> Iterator[str]:
    """A plain ``http.server`` for ``folder`` on 127.0.0.1: the raw-download baseline."""
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(folder)))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, name="bench-raw-http", daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


@contextlib.contextmanager
def store_server(store: Path) -> Iterator[str]:
    from haarvol.store.serve import serve_in_thread

    server, url = serve_in_thread(store)
    try:
        yield url
    finally:
        server.shutdown()
        server.server_close()


def median_run(url: str, repeat: int) -> Run:
    """One untimed warm-up, then the run with the median total time of ``repeat``."""
    timed_refinement(url)
    runs = sorted((timed_refinement(url) for _ in range(repeat)), key=lambda r: r.levels[-1].total)
    return runs[(len(runs) - 1) // 2]


def level_table(ctx: Context, volume: Volume, run: Run, raw_label: str, raw_seconds: float, raw_bytes: int) -> Table:
    """The levels' times against the raw volume's; the raw read and level 0 (the whole
    volume) also against the warm ``numpy.load`` ceiling."""
    table = Table(["what", "shape (z, y, x)", "bytes", "bits/voxel", "max abs", "PSNR dB", "open ms", "fetch ms",
                   "reconstruct ms", "total ms", CEILING])
    table.add(raw_label, "×".join(map(str, volume.data.shape)), raw_bytes, raw_bytes * 8 / volume.data.size, 0.0,
              math.inf, "", "", "", raw_seconds * 1e3, ctx.bound(volume, NP_LOAD, volume.data.size, raw_seconds))
    for i, lt in enumerate(run.levels):
        whole = lt.level == 0
        table.add(f"L{lt.level}" + (" (preview)" if i == 0 else ""), "×".join(map(str, lt.shape)), lt.bytes,
                  lt.bytes * 8 / volume.data.size, lt.max_abs, lt.psnr, run.opened * 1e3 if i == 0 else "",
                  lt.fetch * 1e3, lt.reconstruct * 1e3, lt.total * 1e3,
                  ctx.bound(volume, NP_LOAD, volume.data.size, lt.total) if whole else "")
    table.ratio("total ms", raw_label)
    table.ratio("bytes", raw_label)
    return table


def run(ctx: Context) -> Section:
    from haarvol.store.bytes import open_byte_store

    section = Section("2. Speed against error")
    repeat = 2 if ctx.quick else 3
    section.text(
        "The store refined from the coarsest level to level 0, one `Refinement.step()` at a time: *open* is "
        "`haarvol.open(url)` (the root metadata), *fetch* the steps that read chunks (fetch, crc32c check, "
        "decompress; the first of each array also reads its zarr.json), *reconstruct* the steps that ran an "
        "inverse Haar cycle; *total* is the wall time from before `haarvol.open` to that level in hand. "
        f"One untimed warm-up, then the run with the median total of {repeat}; local runs read the store "
        "folder with the OS page cache warm. HTTP: `haarvol.store.serve.serve_in_thread(store)` on 127.0.0.1 "
        "(haarvol's HTTP client, `http.client` with retries and timeouts). The baselines read the raw volume "
        "whole: `numpy.load` of the `.npy` (page cache warm), and its download from a plain `http.server` with "
        "the same client. *÷ ceiling*: the whole volume's rate (the raw read, level 0) against section 0's warm "
        "`numpy.load` of the same `.npy`.",
        "")
    plot: dict[str, dict[str, Any]] = {}
    for volume in ctx.volumes:
        ctx.log(f"[2] {volume.name}")
        store = ctx.store(volume)
        raw = Path(volume.source)
        raw_bytes = raw.stat().st_size
        np.load(raw)   # warm the page cache, as the store's files are
        local_raw = median_of(functools.partial(np.load, raw), repeat)
        local = median_run(str(store), repeat)
        with plain_http_server(raw.parent) as base:
            client = open_byte_store(base)
            downloaded = client.get(raw.name)   # warm-up, and a check of the baseline itself
            if downloaded is None or len(downloaded) != raw_bytes:
                raise AssertionError(f"{base}/{raw.name}: downloaded size differs from {raw_bytes}")
            http_raw = median_of(functools.partial(client.get, raw.name), repeat)
        with store_server(store) as url:
            remote = median_run(url, repeat)
        section.table(f"{volume.name} — local", level_table(ctx, volume, local, "raw .npy, numpy.load", local_raw,
                                                           raw_bytes))
        section.table(f"{volume.name} — loopback HTTP", level_table(ctx, volume, remote, "raw .npy, HTTP download",
                                                                   http_raw, raw_bytes))
        plot[volume.name] = {"local": (local, local_raw), "HTTP": (remote, http_raw)}

    def draw(axes: list[Any]) -> None:
        for ax, (name, runs) in zip(axes, plot.items()):
            for (label, (timed, raw_s)), colour in zip(runs.items(), ("tab:blue", "tab:orange")):
                points = [(lt.total * 1e3, lt.psnr) for lt in timed.levels if math.isfinite(lt.psnr)]
                ax.plot([t for t, _ in points], [p for _, p in points], "o-", color=colour,
                        label=f"haarvol levels, {label}")
                ax.axvline(timed.levels[-1].total * 1e3, color=colour, linestyle="--", linewidth=1,
                           label=f"haarvol level 0 (exact), {label}")
                ax.axvline(raw_s * 1e3, color=colour, linestyle=":", linewidth=1, label=f"raw volume whole, {label}")
            ax.set_xscale("log")
            ax.set_xlabel("ms from open")
            ax.set_ylabel("PSNR dB reached")
            ax.set_title(name)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6)

    save_plot(ctx, section, "bench-speed-error.png", draw, panels=len(plot),
              title="Time to each level against its error, local and loopback HTTP")
    return section

"""Section: scale. A source of at least 4 GiB (``quick``: 128 MiB), the bundled real
Colin27 T1 MRI as a 12-bit int16 signal tiled with flips and Gaussian noise (so its
entropy is a scan's, not a piecewise-constant phantom's): the encode's time and peak
RSS (a fresh child process), the time to the first preview and to full resolution, from
the folder and over loopback HTTP, and the store's size against the raw bytes and zstd."""

from __future__ import annotations

import gc
import math
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.data import SAMPLE_VOLS
from haarvol.bench.machine import Load, usable_cpus
from haarvol.bench.outofcore import run_child
from haarvol.bench.report import Context, Section, Table

__all__ = ["run", "write_tiled_scan"]

GiB = 1 << 30
SEED = 20240607
NOISE = 8.0   # σ of the added noise, in the 12-bit signal's units (its range 0..4095)
ZSTD_PIECE = 16 << 20


def _scan(ctx: Context) -> NDArray[np.int16]:
    """The bundled Colin27 T1 (uint8, 181x217x181) scaled to a 12-bit int16 signal."""
    from haarvol.io import open_volume

    mri = next((v for v in ctx.volumes if v.slug.startswith("colin27")), None)
    data = mri.data if mri is not None else open_volume(str(SAMPLE_VOLS))[...]
    return (np.asarray(data, np.int16) * 16).astype(np.int16)


def write_tiled_scan(path: Path, scan: NDArray[np.int16], shape: tuple[int, int, int]) -> None:
    """``shape`` voxels of int16 as ``.npy``: copies of ``scan``, each flipped along the
    axes its tile index picks, plus Gaussian noise, clipped to 0..4095; painted one row of
    tiles (``scan``'s depth in z) at a time into a memory map."""
    out = np.lib.format.open_memmap(  # type: ignore[no-untyped-call]  # untyped in numpy 1.26
        path, mode="w+", dtype=np.int16, shape=shape)
    tz, ty, tx = scan.shape
    for z0 in range(0, shape[0], tz):
        z1 = min(shape[0], z0 + tz)
        for y0 in range(0, shape[1], ty):
            for x0 in range(0, shape[2], tx):
                index = (z0 // tz, y0 // ty, x0 // tx)
                tile = scan[:: (-1) ** index[0], :: (-1) ** index[1], :: (-1) ** index[2]]
                y1, x1 = min(shape[1], y0 + ty), min(shape[2], x0 + tx)
                piece = tile[: z1 - z0, : y1 - y0, : x1 - x0].astype(np.float32)
                piece += np.random.default_rng([SEED, *index]).standard_normal(piece.shape, dtype=np.float32) * NOISE
                out[z0:z1, y0:y1, x0:x1] = np.clip(np.rint(piece), 0, 4095).astype(np.int16)
    out.flush()
    del out


def _zstd_bytes(path: Path, threads: int) -> tuple[int, float]:
    """The raw file's bytes compressed with zstd level 1 (numcodecs) in 16 MiB pieces on
    ``threads`` threads: total compressed bytes and seconds."""
    from numcodecs import Zstd

    codec = Zstd(level=1)
    size = path.stat().st_size

    def piece(offset: int) -> int:
        with open(path, "rb") as handle:
            handle.seek(offset)
            return len(codec.encode(handle.read(ZSTD_PIECE)))

    t0 = time.perf_counter()
    with ThreadPoolExecutor(threads) as pool:
        total = sum(pool.map(piece, range(0, size, ZSTD_PIECE)))
    return total, time.perf_counter() - t0


def _stream(url: str) -> dict[str, float]:
    """Seconds from opening ``url`` to its first (coarsest) level, and to full resolution."""
    import haarvol

    t0 = time.perf_counter()
    refinement = haarvol.open(url).refine()
    first: float | None = None
    voxels = 0
    for result in refinement:
        if first is None:
            first = time.perf_counter() - t0
        voxels = int(result.data.size)
        del result
    return {"first": first or math.nan, "full": time.perf_counter() - t0, "voxels": voxels}


def run(ctx: Context) -> Section:
    from haarvol.store.serve import serve_in_thread

    section = Section("14. Scale: a real scan tiled past 4 GiB")
    scan = _scan(ctx)
    edge = (256, 256, 512) if ctx.quick else (1024, 1024, 2048)
    shape = (edge[0], edge[1], edge[2])
    source = ctx.work / "tiled_scan.npy"
    store = ctx.work / "tiled_scan.zarr"
    load = Load()
    started = time.perf_counter()
    ctx.log(f"[scale] writing the {shape} int16 source")
    write_tiled_scan(source, scan, shape)
    raw = math.prod(shape) * 2
    try:
        ctx.log("[scale] encoding (fresh child process)")
        encoded = run_child(source, store, 0, 0)
        stored = int(encoded["stored_bytes"])
        ctx.log("[scale] zstd of the raw bytes")
        zstd, zstd_seconds = _zstd_bytes(source, usable_cpus())
        source.unlink()   # the page cache it held goes: the reads below are the store's
        gc.collect()
        ctx.log("[scale] streaming from the folder")
        local = _stream(str(store))
        gc.collect()
        ctx.log("[scale] streaming over loopback HTTP")
        server, url = serve_in_thread(store)
        try:
            remote = _stream(url)
        finally:
            server.shutdown()
            server.server_close()
    finally:
        source.unlink(missing_ok=True)
        shutil.rmtree(store, ignore_errors=True)
    elapsed = time.perf_counter() - started

    sizes = Table(["what", "bytes", "÷ raw"])
    for label, size in (("raw int16", raw), (f"zstd level 1, whole file ({zstd_seconds:.1f} s)", zstd),
                        ("haarvol store (default settings)", stored)):
        sizes.add(label, size, f"{size / raw:.3g}×")
    times = Table(["step", "seconds", "MB/s of source"])
    times.add(f"encode (peak RSS {encoded['peak_kib'] / 1024:.0f} MiB)", encoded["seconds"],
              raw / encoded["seconds"] / 1e6)
    for where, figures in (("folder", local), ("loopback HTTP", remote)):
        times.add(f"first preview, {where}", figures["first"], math.nan)
        times.add(f"full resolution, {where}", figures["full"], raw / figures["full"] / 1e6)
    note = (f"{shape[0]}×{shape[1]}×{shape[2]} int16 = {raw:,} bytes: the Colin27 T1 ×16 (a 12-bit signal), tiled "
            f"with a flip per tile index and Gaussian noise σ {NOISE:g}, clipped to 0..4095. Encode: "
            "`haarvol.encode(source, store)` with the default budget and settings in a fresh process (its peak "
            "RSS its own). Streams: `haarvol.open(url).refine()` to the end, each level dropped once the next "
            "arrives; the first preview is the coarsest level. zstd: numcodecs' Zstd level 1 over 16 MiB pieces "
            f"on {usable_cpus()} threads.\n" + load.line(elapsed))
    section.table("Sizes", sizes)
    section.table("Times", times, note)
    return section


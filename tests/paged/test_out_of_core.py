"""Out-of-core: write and read a 512 MiB VOL file within a 32 MiB page budget.

Each phase runs in a fresh interpreter (the ``fresh_process`` fixture of
tests/conftest.py) so that ``ru_maxrss`` is the peak of that process alone, with ``VmHWM``
as a cross-check. The script measures its own baseline (interpreter + numpy + haarvol
imported, before any work), then

* ``write``: streams the volume slab by slab along haarvol's x axis (the file's slowest
  axis, so every slab is one contiguous run of the file) through ``create_vol`` with a
  32 MiB budget; voxel values are ``(x*7 + y*13 + z*31) & 255``, computed per slab;
* ``read``: opens it with a fresh 32 MiB-budget reader and checks, against the same
  function, every voxel (x slabs over the whole file), slabs along y and z, cross-
  sections along all three axes and 20 random subvolumes of up to 64**3 voxels.

It prints one JSON line: baseline and peak RSS (KiB), page statistics, timings.

Why the bound holds: pages are held only up to the budget (32 MiB); beyond that a read
holds its output box in file order, the C-contiguous box VolumeProxy returns, the
expected values and the comparison, plus one file plane (512 KiB) of read buffers; the
largest box checked is 8 MiB (a z slab of 8 planes, 8 x 1024 x 1024), so about
4 x 8 MiB = 32 MiB of arrays. Writing holds the slab (4 MiB), its file-order copy and the
dirty pages (within the budget). Hence the asserted bound, per phase:

    peak <= baseline + 32 MiB (budget) + 48 MiB (6 x the largest 8 MiB array) + 16 MiB slack
         = baseline + 96 MiB, and in any case < 160 MiB,

against a 512 MiB file: a reader that held the file, or even half the pages it
touches, could not pass.
"""

from __future__ import annotations

import json
import os
import shutil
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import pytest

MiB = 1 << 20
SHAPE = (512, 1024, 1024)  # (z, y, x) uint8: 512 MiB
FILE_BYTES = 17 + SHAPE[0] * SHAPE[1] * SHAPE[2]
BUDGET = 32 * MiB
LARGEST_ARRAY = 8 * MiB  # the z slab of 8 planes
ALLOWANCE = BUDGET + 6 * LARGEST_ARRAY + 16 * MiB  # above the baseline
ABSOLUTE_BOUND = 160 * MiB

SCRIPT = textwrap.dedent(
    r'''
    import json, sys, time
    import numpy as np
    import haarvol
    from haarvol.io.sources.vol import create_vol, open_vol
    from haarvol.volume.source import VolumeProxy

    mode, path, budget = sys.argv[1], sys.argv[2], int(sys.argv[3])
    Z, Y, X = (int(n) for n in sys.argv[4].split(","))
    baseline = rss_kib()  # interpreter + numpy + haarvol, before any work
    t0 = time.perf_counter()

    def expected(z0, z1, y0, y1, x0, x1):
        """(x*7 + y*13 + z*31) & 255 on a box: uint8 arithmetic wraps modulo 256."""
        z = (np.arange(z0, z1, dtype=np.int64) * 31 & 255).astype(np.uint8)[:, None, None]
        y = (np.arange(y0, y1, dtype=np.int64) * 13 & 255).astype(np.uint8)[None, :, None]
        x = (np.arange(x0, x1, dtype=np.int64) * 7 & 255).astype(np.uint8)[None, None, :]
        return z + y + x

    report = {"mode": mode, "baseline_kib": baseline}
    if mode == "write":
        slab = 8  # x planes per write_box: 512 x 1024 x 8 = 4 MiB
        with create_vol(path, (Z, Y, X), budget=budget) as writer:
            paged = writer.volume.paged
            for x0 in range(0, X, slab):
                writer.write_box((0, 0, x0), expected(0, Z, 0, Y, x0, min(X, x0 + slab)))
                assert paged.cached_bytes <= budget
            stats = paged.stats
        report.update(slabs=X // slab, bytes_written=stats.bytes_written, evictions=stats.evictions)
    else:
        source = open_vol(path, budget=budget)
        vol = VolumeProxy(source)
        assert vol.shape == (Z, Y, X) and vol.dtype == np.uint8
        paged = source.paged
        checked = {"voxels": 0, "reads": 0}
        timings = {}

        def check(z0, z1, y0, y1, x0, x1, key=None):
            got = vol[key if key is not None else (slice(z0, z1), slice(y0, y1), slice(x0, x1))]
            want = expected(z0, z1, y0, y1, x0, x1)
            if key is not None:  # an integer index drops its axis
                want = want.reshape(got.shape)
            assert got.shape == want.shape, (key, got.shape, want.shape)
            bad = np.count_nonzero(got != want)
            assert bad == 0, f"{bad} wrong voxels in box z {z0}:{z1} y {y0}:{y1} x {x0}:{x1}"
            assert paged.cached_bytes <= budget
            checked["voxels"] += got.size
            checked["reads"] += 1

        def phase(name, fn):
            start = time.perf_counter()
            misses = paged.stats.misses
            fn()
            timings[name] = {"s": round(time.perf_counter() - start, 2),
                             "pages_read": paged.stats.misses - misses,
                             "rss_peak_kib": rss_kib()}

        # x slabs (contiguous in the file), over the whole volume: every voxel checked
        phase("x_slabs_all", lambda: [check(0, Z, 0, Y, x0, min(X, x0 + 8)) for x0 in range(0, X, 8)])
        # y slabs and z slabs: each touches every page (z is the file's fastest axis)
        phase("y_slabs", lambda: [check(0, Z, y0, y0 + 8, 0, X) for y0 in (0, Y // 2 - 3, Y - 8)])
        phase("z_slabs", lambda: [check(z0, z0 + 8, 0, Y, 0, X) for z0 in (0, Z // 2 + 1, Z - 8)])
        # cross-sections along all three axes (integer index)
        phase("x_sections", lambda: [check(0, Z, 0, Y, x, x + 1, key=(Ellipsis, x)) for x in (0, 517, X - 1)])
        phase("y_sections", lambda: [check(0, Z, y, y + 1, 0, X, key=(slice(None), y)) for y in (3, Y - 1)])
        phase("z_sections", lambda: [check(z, z + 1, 0, Y, 0, X, key=z) for z in (0, Z - 1)])
        rng = np.random.default_rng(2024)
        def subvolumes():
            for _ in range(20):
                size = rng.integers(1, 65, 3)
                lo = [int(rng.integers(0, n - s + 1)) for n, s in zip((Z, Y, X), size)]
                check(lo[0], lo[0] + size[0], lo[1], lo[1] + size[1], lo[2], lo[2] + size[2])
        phase("subvolumes_20", subvolumes)
        assert checked["voxels"] >= Z * Y * X
        stats = paged.stats
        report.update(checked, timings=timings, misses=stats.misses, hits=stats.hits,
                      evictions=stats.evictions, bytes_read=stats.bytes_read)
        source.close()
    report.update(peak_kib=rss_kib(), vmhwm_kib=hwm_kib(), seconds=round(time.perf_counter() - t0, 2),
                  numpy=np.__version__, haarvol=haarvol.__version__)
    print(json.dumps(report))
    '''
)


def _run(fresh_process: Callable[..., dict], mode: str, path: Path) -> dict:
    report = fresh_process(SCRIPT, mode, path, BUDGET, ",".join(map(str, SHAPE)), timeout=300)
    baseline, peak = report["baseline_kib"] * 1024, report["peak_kib"] * 1024
    summary = (f"{mode}: baseline RSS {baseline / MiB:.1f} MiB, peak {peak / MiB:.1f} MiB "
               f"(+{(peak - baseline) / MiB:.1f} MiB; allowed +{ALLOWANCE / MiB:.0f} MiB and < "
               f"{ABSOLUTE_BOUND / MiB:.0f} MiB) for a {FILE_BYTES / MiB:.0f} MiB file, {report['seconds']} s")
    if report["vmhwm_kib"] is not None:
        summary += f"; VmHWM {report['vmhwm_kib'] / 1024:.1f} MiB"
    print(summary)
    print(json.dumps(report, indent=1))
    if report["vmhwm_kib"] is not None:
        assert report["vmhwm_kib"] * 1024 < ABSOLUTE_BOUND, summary
    assert baseline < 64 * MiB, f"{summary}: the baseline is not that of a fresh interpreter"
    assert peak - baseline <= ALLOWANCE, summary
    assert peak < ABSOLUTE_BOUND, summary
    assert peak < FILE_BYTES / 3, summary
    return report


def test_write_and_read_a_512_mib_vol_file_within_a_32_mib_budget(tmp_path: Path,
                                                                 fresh_process: Callable[..., dict]) -> None:
    need = FILE_BYTES + 64 * MiB
    free = shutil.disk_usage(tmp_path).free
    if free < need:
        pytest.fail(f"{tmp_path}: {free / MiB:.0f} MiB free, the out-of-core test needs {need / MiB:.0f} MiB "
                    "(a 512 MiB VOL file); free disk space or point --basetemp elsewhere")
    path = tmp_path / "big.vols"
    started = time.perf_counter()

    written = _run(fresh_process, "write", path)
    assert path.stat().st_size == FILE_BYTES
    assert not list(tmp_path.glob(".big.vols.*"))  # the temporary name is gone after the commit
    assert written["evictions"] > 0 and written["bytes_written"] >= FILE_BYTES
    with open(path, "rb") as handle:
        assert handle.read(17) == b"VOLS\n" + (1024).to_bytes(4, "big") + (1024).to_bytes(4, "big") + (
            512).to_bytes(4, "big")

    read = _run(fresh_process, "read", path)
    assert read["voxels"] >= SHAPE[0] * SHAPE[1] * SHAPE[2]
    pages = -(-FILE_BYTES // MiB)
    # the x slabs read each page once (cold cache, sequential); a y or z slab or section touches every page
    assert read["timings"]["x_slabs_all"]["pages_read"] <= pages + 1
    assert read["timings"]["z_sections"]["pages_read"] >= pages
    assert read["evictions"] > 0  # the reader really did work out of core
    print(f"total {time.perf_counter() - started:.1f} s")
    os.unlink(path)

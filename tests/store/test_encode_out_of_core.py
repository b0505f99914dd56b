"""Out-of-core encoding: a 160 MiB VOL file encoded within a 24 MiB memory budget.

The source is written slab by slab (8 x planes at a time, the file's slowest axis) with
``create_vol``; its voxels are a function of the coordinates, :func:`voxels`, so any box
of it can be recomputed without the file. The encode runs in a fresh interpreter (the
``fresh_process`` fixture of tests/conftest.py), so its ``ru_maxrss`` is its own. The
script measures its baseline after importing numpy, zarr, numcodecs and haarvol, then
encodes with ``tracemalloc`` running and reports ``ru_maxrss``, ``VmHWM`` and the peak
of traced allocations (numpy reports its buffers to tracemalloc).

The bounds, and why (budget B = 24 MiB, source S = 160 MiB):

* traced allocations <= B + 4 MiB: ``choose_brick`` picks 128**3 bricks whose working
  set (about 8x the brick's 2 MiB) is at most 3/4 B, the source's page cache takes the
  other B / 4 and the coordinator only the coarse levels (under 1 MiB here).
* RSS above the baseline <= 2 B + 32 MiB = S / 2 (80 MiB): the same allocations, plus
  what glibc keeps in the per-thread malloc arenas of zarr's codec threads after the
  buffers are freed (measured +54 MiB in all on a 2-core machine; on a 48 MiB source,
  +50 MiB with zarr's default thread pool and +29 MiB with it cut to one worker, while
  the traced peak stayed at 22 MiB: the rest is the allocator, not the encoder).
* the absolute peak < S: an encoder that held the source, or half of it on top of
  the interpreter, could not pass.

Then the store is checked against the source: full-resolution ROI reads of random boxes
(unaligned, corners and edges included) against :func:`voxels`, and, on 2**L-aligned
boxes (one of them ending at the volume's odd far corner), the stored coefficients and
every level's refinement against ``haarvol.forward`` / ``haarvol.inverse`` of that box.
"""

from __future__ import annotations

import itertools
import shutil
import textwrap
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.base import unzigzag
from haarvol.io.sources.vol import create_vol

zarr = pytest.importorskip("zarr")

MiB = 1 << 20
SHAPE = (333, 497, 1013)  # (z, y, x) uint8: 159.9 MiB, odd lengths, partial bricks on every axis
SOURCE_BYTES = SHAPE[0] * SHAPE[1] * SHAPE[2]
BUDGET = 24 * MiB
LEVELS = 4
TRACED_BOUND = BUDGET + 4 * MiB
RSS_ALLOWANCE = 2 * BUDGET + 32 * MiB  # = SOURCE_BYTES / 2 here
KEYS = tuple("".join(k) for k in itertools.product("ad", repeat=3))[1:]


def voxels(z0: int, z1: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """The source's voxels on a box: smooth ramps plus a hashed 5-bit texture, mod 256."""
    z = np.arange(z0, z1, dtype=np.int64)[:, None, None]
    y = np.arange(y0, y1, dtype=np.int64)[None, :, None]
    x = np.arange(x0, x1, dtype=np.int64)[None, None, :]
    texture = (((z * 73856093) ^ (y * 19349663) ^ (x * 83492791)) >> 7) & 31
    return ((x + 2 * y + 3 * z + texture) & 255).astype(np.uint8)


SCRIPT = textwrap.dedent(
    r'''
    import json, sys, time, tracemalloc
    import numpy as np, numcodecs, zarr
    import haarvol, haarvol.encoder.runner

    source, store, budget, levels = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    baseline = rss_kib()
    tracemalloc.start()
    t0 = time.perf_counter()
    meta = haarvol.encode(source, store, levels=levels, budget=budget)
    seconds = time.perf_counter() - t0
    _, traced = tracemalloc.get_traced_memory()
    print(json.dumps({"baseline_kib": baseline, "peak_kib": rss_kib(), "vmhwm_kib": hwm_kib(),
                      "traced_peak": traced, "seconds": round(seconds, 2), "brick": meta.brick,
                      "levels": meta.levels}))
    '''
)


def write_source(path: Path) -> None:
    with create_vol(path, SHAPE, budget=BUDGET) as writer:
        for x0 in range(0, SHAPE[2], 8):
            writer.write_box((0, 0, x0), voxels(0, SHAPE[0], 0, SHAPE[1], x0, min(SHAPE[2], x0 + 8)))


def test_encode_a_source_several_times_the_budget(tmp_path: Path, fresh_process: Callable[..., dict]) -> None:
    need = 3 * SOURCE_BYTES
    if shutil.disk_usage(tmp_path).free < need:
        pytest.fail(f"{tmp_path}: the out-of-core test needs {need / MiB:.0f} MiB of free disk")
    source = tmp_path / "big.vols"
    started = time.perf_counter()
    write_source(source)
    written = time.perf_counter() - started
    assert source.stat().st_size == 17 + SOURCE_BYTES
    store = tmp_path / "big.zarr"
    report = fresh_process(SCRIPT, source, store, BUDGET, LEVELS)
    baseline, peak = report["baseline_kib"] * 1024, report["peak_kib"] * 1024
    extra = peak - baseline
    summary = (f"source {SOURCE_BYTES / MiB:.1f} MiB, budget {BUDGET / MiB:.0f} MiB, brick {report['brick']}: "
               f"baseline RSS {baseline / MiB:.1f} MiB, peak {peak / MiB:.1f} MiB (+{extra / MiB:.1f} MiB; "
               f"allowed +{RSS_ALLOWANCE / MiB:.0f}), traced allocations peak "
               f"{report['traced_peak'] / MiB:.1f} MiB (allowed {TRACED_BOUND / MiB:.0f}), "
               f"encode {report['seconds']} s, source written in {written:.1f} s")
    if report["vmhwm_kib"] is not None:
        summary += f", VmHWM {report['vmhwm_kib'] / 1024:.1f} MiB"
    print("\n" + summary)
    assert report["levels"] == LEVELS and report["brick"] == 128
    assert baseline < 128 * MiB, f"{summary}: not the baseline of a fresh interpreter"
    assert report["traced_peak"] <= TRACED_BOUND, summary
    assert extra <= RSS_ALLOWANCE, summary
    assert extra <= SOURCE_BYTES / 2, summary
    assert peak < SOURCE_BYTES, summary
    if report["vmhwm_kib"] is not None:
        assert report["vmhwm_kib"] * 1024 < SOURCE_BYTES, summary

    checked = time.perf_counter()
    opened = haarvol.open(str(store))
    meta = opened.meta
    assert meta.complete and meta.shape == SHAPE and meta.levels == LEVELS and meta.brick == 128
    assert (meta.level_info[-1].max_abs, meta.level_info[-1].rmse) == (0.0, 0.0)  # level 0 is exact
    bricks = 1
    for n in SHAPE:
        bricks *= -(-n // 128)
    assert bricks == 96

    # full-resolution reads of random boxes, corners and edges against the source function
    rng = np.random.default_rng(2025)
    boxes = [((0, 5), (0, 7), (0, 9)), ((SHAPE[0] - 3, SHAPE[0]), (SHAPE[1] - 40, SHAPE[1]), (SHAPE[2] - 1, SHAPE[2])),
             ((120, 140), (250, 262), (0, SHAPE[2]))]  # a slab across every brick along x
    for _ in range(10):
        size = rng.integers(1, 49, 3)
        lo = [int(rng.integers(0, n - s + 1)) for n, s in zip(SHAPE, size)]
        boxes.append(tuple((a, a + int(s)) for a, s in zip(lo, size)))
    for box in boxes:
        got = haarvol.open(str(store)).read(0, roi=box)
        want = voxels(*itertools.chain(*box))
        assert got.shape == want.shape and np.count_nonzero(got != want) == 0, box

    # 2**L-aligned boxes: coefficients and every level against the in-memory transform
    unit = 1 << LEVELS
    group = zarr.open_group(str(store), mode="r")
    for units_lo, units_hi in [((3, 7, 20), (7, 11, 25)), ((19, 29, 61), (21, 32, 64))]:
        lo = tuple(a * unit for a in units_lo)
        hi = tuple(min(b * unit, n) for b, n in zip(units_hi, SHAPE))
        box = tuple(zip(lo, hi))
        data = voxels(*itertools.chain(*box))
        dec = haarvol.forward(data, LEVELS)

        def region(level: int, shape, lo=lo) -> tuple[slice, ...]:
            return tuple(slice(a >> level, (a >> level) + n) for a, n in zip(lo, shape))

        np.testing.assert_array_equal(group["approx"][region(LEVELS, dec.approx.shape)], dec.approx)
        for level, bands in enumerate(dec.details, start=1):
            for key, band in bands.items():
                stored = unzigzag(group[f"levels/{level}/{key}"][region(level, band.shape)], meta.detail_dtype)
                np.testing.assert_array_equal(stored, band, err_msg=f"{box} levels/{level}/{key}")
        for level in range(LEVELS, -1, -1):
            got = haarvol.open(str(store)).read(level, roi=box)
            np.testing.assert_array_equal(got, haarvol.inverse(dec, level), err_msg=f"{box} level {level}")
    assert hi == (SHAPE[0], SHAPE[1], SHAPE[2])  # the last box ends at the volume's far corner
    print(f"store checked in {time.perf_counter() - checked:.1f} s; total {time.perf_counter() - started:.1f} s")

"""Concurrency: 8 reader threads and 8 reader processes stream one store, locally and
over HTTP, and every result is bit-exact; the chunk cache (``ChunkReader``) and the
page cache (``PagedFile``) stay within their byte budgets under that load, and their
accounting matches what they hold."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import haarvol
from haarvol.io.sources.formats import open_volume
from haarvol.store.serve import serve_in_thread

READERS = 8
SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"
ROIS = [((0, 64), (0, 64), (0, 64)), ((5, 40), (10, 60), (3, 33)), ((30, 64), (0, 20), (40, 64)),
        ((0, 17), (33, 64), (0, 64)), ((16, 48), (16, 48), (16, 48)), ((60, 64), (0, 64), (0, 5)),
        ((0, 64), (31, 33), (0, 64)), ((1, 63), (1, 63), (1, 63))]


def run_all(work: Callable[[int], Any], seconds: float = 60) -> list[Any]:
    """``work(i)`` for i in 0..READERS-1 in as many threads, released together."""
    barrier = threading.Barrier(READERS)
    results: list[Any] = [None] * READERS
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            barrier.wait(10)
            results[i] = work(i)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(READERS)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + seconds
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
    assert not any(t.is_alive() for t in threads), "a reader thread hangs"
    if errors:
        raise errors[0]
    return results


@pytest.fixture(scope="module")
def store(phantom_store) -> tuple[Path, np.ndarray]:
    """A noisy CT phantom of 64^3 int16, 2 levels, 4x4x4 chunks of 16 at level 1."""
    return phantom_store((64, 64, 64), 2, 16)


def expected(data: np.ndarray, i: int) -> np.ndarray:
    return data[tuple(slice(a, b) for a, b in ROIS[i])]


def check_cache(reader) -> int:
    """The cache's accounting equals what it holds, and stays within its budget; the peak."""
    with reader._lock:
        held = sum(v.nbytes for v in reader._cache.values())
        assert reader._cached == held, (reader._cached, held)
        largest = max((v.nbytes for v in reader._cache.values()), default=0)
    assert reader.peak_cached <= max(reader.cache_bytes, largest), (reader.peak_cached, reader.cache_bytes)
    return reader.peak_cached


@pytest.mark.parametrize("cache_bytes", [48 << 10, 256 << 20])
def test_threads_sharing_one_local_store(store, cache_bytes: int, record_property) -> None:
    """One HaarStore, one chunk cache, 8 threads each refining its own region, twice."""
    path, data = store
    shared = haarvol.open(str(path), cache_bytes=cache_bytes)
    results = run_all(lambda i: [shared.read(0, roi=ROIS[i]) for _ in range(2)])
    for i, pair in enumerate(results):
        for got in pair:
            assert got.dtype == data.dtype and np.array_equal(got, expected(data, i)), f"reader {i}"
    peak = check_cache(shared.reader)
    stats = shared.reader.stats
    if cache_bytes < 1 << 20:  # a few chunks' worth: hits are down to chance, refetches are certain
        assert stats.chunks_read > len(set(stats.keys)), "a small cache should have evicted and refetched"
    else:
        assert stats.cache_hits > 0 and len(shared.reader._cache) == len(set(stats.keys)) == 64
    record_property("peak_cache_bytes", peak)
    print(f"\n8 threads, one cache of {cache_bytes} bytes: peak {peak} bytes held, {stats.chunks_read} chunks "
          f"fetched ({len(set(stats.keys))} distinct), {stats.cache_hits} hits")


def test_threads_over_http(store) -> None:
    """8 threads, each its own reader, plus 8 sharing one, all against one served store."""
    path, data = store
    server, base = serve_in_thread(path)
    try:
        own = run_all(lambda i: haarvol.open(base, timeout=10).read(0, roi=ROIS[i]))
        shared = haarvol.open(base, cache_bytes=64 << 10, timeout=10)
        together = run_all(lambda i: shared.read(0, roi=ROIS[i]))
        levels = run_all(lambda i: [r.data for r in haarvol.open(base, timeout=10).refine()])
    finally:
        server.shutdown()
        server.server_close()
    for i in range(READERS):
        assert np.array_equal(own[i], expected(data, i)) and np.array_equal(together[i], expected(data, i)), i
    local = [r.data for r in haarvol.open(str(path)).refine()]
    assert all(len(l) == len(local) and all(np.array_equal(a, b) for a, b in zip(l, local)) for l in levels)
    check_cache(shared.reader)


PROCESS_SCRIPT = """
import hashlib, sys
import haarvol
store = haarvol.open(sys.argv[1], timeout=20)
for level in (0, 1):
    data = store.read(level)
    print(level, hashlib.sha256(data.tobytes()).hexdigest(), data.shape, data.dtype)
"""


def test_processes_locally_and_over_http(store) -> None:
    """8 processes at once, half on the folder, half over HTTP; each prints its digests."""
    path, data = store
    local = haarvol.open(str(path))
    want = [f"{level} {hashlib.sha256(d.tobytes()).hexdigest()} {d.shape} {d.dtype}"
            for level, d in ((0, data), (1, local.read(1)))]
    server, base = serve_in_thread(path)
    try:
        procs = [subprocess.Popen([sys.executable, "-c", PROCESS_SCRIPT, base if i % 2 else str(path)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(READERS)]
        outputs = []
        for p in procs:
            try:
                out, err = p.communicate(timeout=120)
            except subprocess.TimeoutExpired:
                for q in procs:
                    q.kill()
                raise AssertionError("a reader process hangs") from None
            outputs.append((p.returncode, out, err))
    finally:
        server.shutdown()
        server.server_close()
    for i, (code, out, err) in enumerate(outputs):
        assert code == 0, err
        assert out.split("\n")[:2] == want, (i, out)


@pytest.mark.parametrize("cached", [False, True], ids=["streaming", "cached"])
def test_page_cache_budget_under_eight_threads(cached: bool) -> None:
    """8 threads read random slabs of the real Colin27 VOL file through one PagedFile:
    bit-exact slabs and the budget never exceeded, both with a 256 KiB budget (smaller than
    the file: reads stream past the cache, which stays within it) and with a budget that
    holds the file (every page read is cached, then hit)."""
    size = os.path.getsize(SAMPLE)
    budget = (-(-size // (64 << 10)) * (64 << 10) + (1 << 20)) if cached else 256 << 10
    whole = open_volume(SAMPLE)[...]
    volume = open_volume(SAMPLE, budget=budget)
    paged = volume.source.paged
    peak = [0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            with paged._lock:
                peak[0] = max(peak[0], paged.cached_bytes)
            time.sleep(0.0005)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()

    def work(i: int) -> int:
        rng = np.random.default_rng(i)
        for _ in range(12):
            z0 = int(rng.integers(0, whole.shape[0] - 8))
            y0 = int(rng.integers(0, whole.shape[1] - 40))
            box = (slice(z0, z0 + 8), slice(y0, y0 + 40), slice(None))
            assert np.array_equal(volume[box], whole[box]), (i, z0, y0)
        return 0

    try:
        run_all(work)
    finally:
        stop.set()
        sampler.join(5)
    assert paged.budget == budget and peak[0] <= budget and paged.cached_bytes <= budget, peak
    assert paged.stats.misses > 0
    if cached:
        assert 0 < peak[0] and paged.stats.hits > 0 and paged.stats.evictions == 0, paged.stats
    print(f"\npage cache: budget {budget}, peak {peak[0]} bytes sampled, {paged.stats.misses} misses, "
          f"{paged.stats.evictions} evictions, {paged.stats.hits} hits")

"""Concurrent fetching over HTTP (127.0.0.1 only): several chunks in flight over a bounded
pool of persistent connections, and the finer levels' chunks fetched while the coarser ones
are reconstructed. The concurrent read returns, byte for byte, what one request at a time
returns (every level, region and store kind); the server sees at most the pool's requests
in flight and connections open, the connections carry many requests each, nothing finer
is asked for before the preview is in hand, and a stopped refinement leaves nothing in
flight. The servers are real (``serve_in_thread``), their handler counting what arrives."""

from __future__ import annotations

import functools
import gc
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.coef import CoefCodec
from haarvol.store.bytes import HTTP_CONNECTIONS, ByteStore
from haarvol.store.serve import ServeLimits, StoreRequestHandler, serve_in_thread
from haarvol.stream import refine as stream
from haarvol.volume.phantom import shepp_logan

ROIS = [None, ((3, 61), (0, 17), (5, 40)), ((40, 41), (30, 33), (0, 41))]
DELAY = 0.01  # seconds a chunk answer waits before it is sent: requests that overlap show as such


class CountingHandler(StoreRequestHandler):
    """The store handler, counting requests in flight (the most at once), the connections
    they came on (the client's port) and the chunk paths in order."""

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        server = self.server
        with server.lock:  # type: ignore[attr-defined]
            server.in_flight += 1  # type: ignore[attr-defined]
            server.peak = max(server.peak, server.in_flight)  # type: ignore[attr-defined]
            server.ports.add(self.client_address[1])  # type: ignore[attr-defined]
            server.paths.append(self.path)  # type: ignore[attr-defined]
        try:
            if "/c/" in self.path:
                time.sleep(server.delay)  # type: ignore[attr-defined]
            super().do_GET()
        finally:
            with server.lock:  # type: ignore[attr-defined]
                server.in_flight -= 1  # type: ignore[attr-defined]


def start(store: Path, delay: float = DELAY, **limits):
    server, base = serve_in_thread(store, limits=ServeLimits(**limits))
    server.RequestHandlerClass = functools.partial(CountingHandler, directory=str(Path(store).resolve()))
    server.lock = threading.Lock()
    server.in_flight = server.peak = 0
    server.ports, server.paths = set(), []
    server.delay = delay
    return server, base


def stop(server) -> None:
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, tuple[np.ndarray, Path]]:
    """Small stores with several chunks per array and two z rows of chunks at levels 1 and 2."""
    tmp = tmp_path_factory.mktemp("concurrency")
    ct = shepp_logan((70, 34, 41), noise_hu=15.0, seed=2)
    out = {}
    for name, options in {"i16": {}, "i16 coef predict": {"codec": CoefCodec(predict=True)}}.items():
        source = tmp / f"{name.replace(' ', '-')}.npy"
        np.save(source, ct)
        path = tmp / f"{name.replace(' ', '-')}.zarr"
        haarvol.encode(source, path, levels=3, chunk=32, **options)  # bricks of 64: chunks of 32, then 16
        out[name] = (ct, path)
    return out


def _refined(url: str | Path, level: int, roi, *, serial: bool) -> tuple[list, list[str]]:
    store = haarvol.open(str(url))
    if serial:
        store.reader.fetch_threads = 1
    results = list(store.refine(store.request(level, roi=roi)))
    figures = [(r.level, r.lo, r.bytes_fetched, r.chunks_read, r.data.dtype.str, r.data.shape, r.data.tobytes())
               for r in results]
    assert store.bytes.pool is None or store.bytes.pool.in_flight == 0
    return figures, store.reader.stats.keys


@pytest.mark.parametrize("name", ["i16", "i16 coef predict"])
def test_concurrent_read_equals_one_request_at_a_time(stores, monkeypatch, name: str) -> None:
    data, path = stores[name]
    server, base = start(path, delay=0.0)
    try:
        for slab in (None, 500):  # the default slabs, and many small ones between the chunks fetched
            if slab is not None:
                monkeypatch.setattr(stream, "_SLAB_VOXELS", slab)
            for roi in ROIS:
                for level in (0, 1):
                    serial = _refined(base, level, roi, serial=True)
                    assert _refined(base, level, roi, serial=False) == serial, (name, slab, roi, level)
                    # the folder's read: each level's chunks, then its slabs, nothing ahead across levels
                    assert _refined(path, level, roi, serial=True) == serial, (name, slab, roi, level)
        assert _refined(base, 0, None, serial=False)[0][-1][-1] == data.tobytes()
    finally:
        stop(server)


def test_requests_in_flight_and_connections_are_bounded_and_kept_alive(stores) -> None:
    data, path = stores["i16"]
    server, base = start(path)
    try:
        store = haarvol.open(base)
        assert np.array_equal(store.read(0), data)
        pool = store.bytes.pool
        assert pool is not None and pool.size == HTTP_CONNECTIONS == store.reader.fetch_threads
        with server.lock:
            peak, ports, requests = server.peak, len(server.ports), len(server.paths)
    finally:
        stop(server)
    assert 2 <= peak <= HTTP_CONNECTIONS, peak  # concurrent, within the pool
    assert pool.peak_in_flight <= HTTP_CONNECTIONS and pool.in_flight == 0
    assert ports == pool.opened <= HTTP_CONNECTIONS, (ports, pool.opened)
    assert requests == pool.requests > 4 * ports  # each connection carried many requests
    assert store.bytes.retried == 0


def test_a_pool_bounds_its_callers_however_many_threads_ask(stores) -> None:
    _, path = stores["i16"]
    server, base = start(path)
    keys = sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file() and p.name != "zarr.json")
    assert len(keys) > 30
    try:
        client = ByteStore(base, connections=3)
        answers: dict[str, bytes | None] = {}
        threads = [threading.Thread(target=lambda k=key: answers.__setitem__(k, client.get(k))) for key in keys]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30)
        with server.lock:
            peak, ports = server.peak, len(server.ports)
    finally:
        stop(server)
    assert all(answers[k] == (path / k).read_bytes() for k in keys)
    assert 2 <= peak <= 3 and ports <= 3 and client.pool is not None and client.pool.opened == ports


def test_the_preview_comes_before_any_finer_chunk_is_asked_for(stores, monkeypatch) -> None:
    monkeypatch.setattr(stream, "_SLAB_VOXELS", 500)  # many slabs per level
    data, path = stores["i16"]
    server, base = start(path)
    try:
        store = haarvol.open(base)
        refinement = store.refine(store.request(0))
        stats = store.reader.stats
        while refinement.current is None:
            before = stats.chunks_read
            report = refinement.step()
            assert stats.chunks_read - before <= 1  # one chunk a step, prefetch or not
        assert refinement.current.level == store.levels
        with server.lock:
            early = [p for p in server.paths if "/c/" in p]
        assert early and all(p.startswith("/approx/c/") for p in early), early
        finest: list[str] = []  # the last level's steps: a chunk fetched, or a slab reconstructed
        while not report.done:
            before, units = stats.chunks_read, report.units_done
            report = refinement.step()
            assert stats.chunks_read - before <= 1 and report.units_done - units <= 1
            if refinement.current.level == 1 and report.units_done > units:
                finest.append("chunk" if stats.chunks_read > before else "slab")
        assert np.array_equal(refinement.current.data, data)
        # the chunks of the lower rows still arrive after the first slabs are reconstructed
        assert "chunk" in finest[finest.index("slab"):], finest
    finally:
        stop(server)


def test_a_stopped_refinement_leaves_nothing_in_flight(stores) -> None:
    data, path = stores["i16"]
    server, base = start(path)
    try:
        store = haarvol.open(base)
        for steps in (3, 12, 40):
            abandoned = store.refine(store.request(0))
            for _ in range(steps):
                abandoned.step()
            abandoned.close()  # its fetches ahead are waited for
            assert store.bytes.pool.in_flight == 0 and abandoned.step().done
            dropped = store.refine(store.request(0))
            for _ in range(steps):
                dropped.step()
            del dropped
            gc.collect()  # a refinement dropped unfinished does the same when collected
            assert store.bytes.pool.in_flight == 0
        assert np.array_equal(store.read(0), data)
        assert len(store.reader.stats.keys) == len(set(store.reader.stats.keys))
    finally:
        stop(server)


def test_a_connection_the_server_closed_while_idle_is_replaced_without_a_retry(stores) -> None:
    _, path = stores["i16"]
    server, base = start(path, delay=0.0, idle_timeout=0.1)
    try:
        client = ByteStore(base, connections=1)
        assert client.get("zarr.json") == (path / "zarr.json").read_bytes()
        time.sleep(0.5)  # the server drops the kept-alive connection meanwhile
        assert client.get("approx/zarr.json") == (path / "approx" / "zarr.json").read_bytes()
        with server.lock:
            ports = len(server.ports)
    finally:
        stop(server)
    assert client.retried == 0 and ports == 2 and client.pool is not None and client.pool.opened == 2

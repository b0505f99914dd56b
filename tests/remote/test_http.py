"""Streaming a store over HTTP (127.0.0.1 only) and the read-only server's boundaries.

The store is served by :func:`haarvol.store.serve.serve_in_thread`; a handler that records every
request (path, status, bytes of body sent) is swapped in so that the tests see what
went over the wire, not only what the reader says it fetched.
"""

from __future__ import annotations

import functools
import http.client
import http.server
import shutil
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.bench.speed import plain_http_server
from haarvol.io.sources.formats import open_volume
from haarvol.store.serve import StoreRequestHandler, serve_in_thread

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"
ROI = ((10, 60), (20, 80), (30, 90))
SECRET = b"TOP-SECRET-OUTSIDE-THE-STORE"


class RecordingHandler(StoreRequestHandler):
    """The store handler, recording ``[method, path, status, body bytes]`` per request.

    The entry is written before the client can have the response (at the status line,
    the body size before the body), so a test that has its answer sees its entry."""

    def send_response(self, code, message=None) -> None:
        self._entry = [self.command, self.path, int(code), 0]
        with self.server.lock:  # type: ignore[attr-defined]
            self.server.requests.append(self._entry)  # type: ignore[attr-defined]
        super().send_response(code, message)

    def copyfile(self, source, outputfile) -> None:  # type: ignore[override]
        data = source.read()
        with self.server.lock:  # type: ignore[attr-defined]
            self._entry[3] = len(data)
        outputfile.write(data)


def start_recording(store: Path):
    server, base = serve_in_thread(store)
    server.lock = threading.Lock()  # type: ignore[attr-defined]
    server.requests = []  # type: ignore[attr-defined]
    server.RequestHandlerClass = functools.partial(RecordingHandler, directory=str(Path(store).resolve()))
    return server, base


def stop(server) -> None:
    server.shutdown()
    server.server_close()


def requests_since(server, mark: int) -> list[tuple[str, str, int, int]]:
    with server.lock:
        return [tuple(entry) for entry in server.requests[mark:]]


def chunk_paths(requests) -> list[str]:
    return sorted(path.lstrip("/") for _, path, _, _ in requests if "/c/" in path)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """The Colin27 MRI (181x217x181 uint8) in 2x2x2 bricks of 128: 3 levels."""
    path = tmp_path_factory.mktemp("http") / "colin27.haar"
    haarvol.encode(SAMPLE, path, chunk=64)
    return path


@pytest.fixture(scope="module")
def source() -> np.ndarray:
    return open_volume(SAMPLE)[...]


@pytest.fixture(scope="module")
def served(store):
    server, base = start_recording(store)
    try:
        yield server, base
    finally:
        stop(server)


@pytest.fixture(scope="module")
def raw_server():
    """A plain http.server over the sample folder, to download the raw volume for comparison."""
    with plain_http_server(SAMPLE.parent) as base:
        yield base


def test_server_binds_loopback_on_a_free_port(served) -> None:
    server, base = served
    host, port = server.server_address[:2]
    assert host == "127.0.0.1" and port != 0
    assert base == f"http://127.0.0.1:{port}"


def test_metadata_first_then_every_level_matches_the_local_refinement(served, store, source) -> None:
    server, base = served
    mark = len(server.requests)
    remote = haarvol.open(base)
    assert remote.reader.stats.chunks_read == 0 and remote.reader.stats.bytes_fetched == 0
    assert chunk_paths(requests_since(server, mark)) == [], "open fetched chunks"
    local = haarvol.open(store)
    assert remote.meta == local.meta
    assert remote.levels == 3 and remote.shape == (181, 217, 181)
    assert [i.level for i in remote.meta.level_info] == [3, 2, 1, 0]

    remote_levels = list(remote.refine(remote.request(0)))
    local_levels = list(local.refine(local.request(0)))
    assert [r.level for r in remote_levels] == [3, 2, 1, 0]
    for r, l in zip(remote_levels, local_levels):
        assert r.level == l.level and r.lo == l.lo
        assert r.data.dtype == l.data.dtype and r.data.shape == l.data.shape == remote.level_shape(r.level)
        assert np.array_equal(r.data, l.data), f"level {r.level} differs over HTTP"
        assert (r.bytes_fetched, r.chunks_read) == (l.bytes_fetched, l.chunks_read)
    final = remote_levels[-1].data
    assert final.dtype == source.dtype and np.array_equal(final, source)

    # the reader's count is what went over the wire: every chunk once, nothing else but metadata
    assert remote.reader.stats.keys == local.reader.stats.keys
    wire = requests_since(server, mark)
    assert chunk_paths(wire) == sorted(remote.reader.stats.keys)
    assert all(code == 200 for _, _, code, _ in wire), [w for w in wire if w[2] != 200]
    chunk_bytes = sum(sent for _, path, _, sent in wire if "/c/" in path)
    assert chunk_bytes == remote.reader.stats.bytes_fetched == remote_levels[-1].bytes_fetched


def test_first_preview_costs_a_small_fraction_of_the_raw_download(served, raw_server, record_property) -> None:
    server, base = served
    mark = len(server.requests)
    start = time.perf_counter()
    remote = haarvol.open(base)
    first = next(iter(remote.refine(remote.request(0))))
    preview_s = time.perf_counter() - start
    wire = requests_since(server, mark)
    preview_wire = sum(sent for *_, sent in wire)  # metadata documents included

    start = time.perf_counter()
    with urllib.request.urlopen(f"{raw_server}/{SAMPLE.name}", timeout=30) as response:
        raw = response.read()
    raw_s = time.perf_counter() - start
    assert len(raw) == SAMPLE.stat().st_size

    assert first.level == remote.levels and first.data.shape == remote.level_shape(remote.levels)
    assert first.chunks_read == 8  # the 23x28x23 approximation in chunks of 16
    assert first.bytes_fetched <= preview_wire < 0.05 * len(raw), (preview_wire, len(raw))
    figures = {"preview_chunk_bytes": first.bytes_fetched, "preview_wire_bytes": preview_wire,
               "preview_requests": len(wire), "preview_seconds": round(preview_s, 4),
               "raw_bytes": len(raw), "raw_seconds": round(raw_s, 4),
               "preview_fraction": round(preview_wire / len(raw), 5)}
    for key, value in figures.items():
        record_property(key, value)
    print(f"\nfirst preview over HTTP vs raw download: {figures}")


@pytest.mark.parametrize("level", [0, 1])
def test_roi_over_http_fetches_exactly_the_local_chunks(served, store, source, level) -> None:
    server, base = served
    local = haarvol.open(store)
    expected = local.read(level, roi=ROI)
    local_keys = sorted(local.reader.stats.keys)

    mark = len(server.requests)
    remote = haarvol.open(base)
    got = remote.read(level, roi=ROI)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)
    assert sorted(remote.reader.stats.keys) == local_keys
    assert chunk_paths(requests_since(server, mark)) == local_keys
    full = haarvol.open(store)
    full.read(level)
    assert len(local_keys) < full.reader.stats.chunks_read, "the ROI should need fewer chunks than the volume"
    if level == 0:
        assert np.array_equal(got, source[tuple(slice(a, b) for a, b in ROI)])


# --- the server's boundaries -----------------------------------------------------------------


def request(port: int, method: str, target: str, body: bytes | None = None) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.request(method, target, body=body)
        response = conn.getresponse()
        return response.status, response.read()
    except (http.client.RemoteDisconnected, ConnectionResetError) as exc:
        raise AssertionError(f"{method} {target[:80]}: the server dropped the connection ({exc!r})") from None
    finally:
        conn.close()


@pytest.fixture(scope="module")
def hostile_store(store, tmp_path_factory):
    """A copy of the store beside a secret file, with symlinks out of it, served."""
    tmp_path = tmp_path_factory.mktemp("hostile")
    root = tmp_path / "store"
    shutil.copytree(store, root)
    (tmp_path / "secret.txt").write_bytes(SECRET)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "f.txt").write_bytes(SECRET)
    (root / "leak.txt").symlink_to(tmp_path / "secret.txt")
    (root / "relative-leak.txt").symlink_to("../secret.txt")
    (root / "levels" / "outdir").symlink_to(outside, target_is_directory=True)
    (root / "approx" / "c" / "9").mkdir()
    (root / "approx" / "c" / "9" / "9").symlink_to(tmp_path / "secret.txt")  # where a chunk would be
    (root / "loop-a").symlink_to("loop-b")
    (root / "loop-b").symlink_to("loop-a")
    server, base = serve_in_thread(root)
    try:
        yield server.server_address[1], root, tmp_path
    finally:
        stop(server)


def test_store_files_are_served(hostile_store) -> None:
    port, root, _ = hostile_store
    for name in ("zarr.json", "approx/zarr.json", "approx/c/0/0/0"):
        status, body = request(port, "GET", "/" + name)
        assert status == 200 and body == (root / name).read_bytes(), name
    status, body = request(port, "HEAD", "/zarr.json")
    assert status == 200 and body == b""


def test_nothing_outside_the_store_nor_any_listing_is_served(hostile_store) -> None:
    port, root, tmp = hostile_store
    secret = tmp / "secret.txt"
    quoted_abs = urllib.parse.quote(str(secret), safe="")
    targets = [
        "/", "/levels", "/levels/", "/approx/", "/approx/c", "/levels/1/",  # folders: no listings
        "/../secret.txt", "/../../" + str(secret).lstrip("/"),
        "/%2e%2e/secret.txt", "/%2E%2E%2Fsecret.txt", "/..%2fsecret.txt", "/approx/..%2f..%2fsecret.txt",
        "/" + quoted_abs, "/%2F%2F" + quoted_abs.removeprefix("%2F"), "//" + str(secret).lstrip("/"),
        str(secret), f"http://127.0.0.1:{port}/../secret.txt",
        "/leak.txt", "/relative-leak.txt", "/levels/outdir", "/levels/outdir/", "/levels/outdir/f.txt",
        "/approx/c/9/9", "/loop-a",  # symlinks out of the store, and a symlink loop
        "/%00", "/zarr.json%00", "/" + "a" * 5000,  # malformed names: an answer, not a dropped connection
        "/%252e%252e/secret.txt", "/%252E%252E%252Fsecret.txt", "/approx/%252e%252e%252f%252e%252e%252fsecret.txt",
        "/..\\secret.txt", "/approx\\..\\..\\secret.txt", "/%5c..%5csecret.txt", "/..%5c..%5csecret.txt",
        "/.%2e/secret.txt", "/%2e./secret.txt", "/approx/./../../secret.txt", "/approx/c/0/../../../../secret.txt",
        "/file:" + str(secret), "/%2F" + str(secret).lstrip("/"), "/leak.txt?x=1", "/leak.txt#frag",
        "/zarr.json/../../secret.txt", "/levels/outdir/../../secret.txt",
    ]
    for method in ("GET", "HEAD"):
        for target in targets:
            status, body = request(port, method, target)
            assert status == 404, (method, target[:80], status)
            assert SECRET not in body and b"zarr.json" not in body, (method, target[:80])


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH"])
def test_writes_are_refused(hostile_store, method) -> None:
    port, root, _ = hostile_store
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and not p.is_symlink()}
    for target in ("/zarr.json", "/new.txt", "/approx/c/0/0/0"):
        status, body = request(port, method, target, body=b"overwritten")
        assert status == 405, (method, target, status)
    after = {p: p.read_bytes() for p in root.rglob("*") if p.is_file() and not p.is_symlink()}
    assert after == before and not (root / "new.txt").exists()


def test_other_methods_are_not_served(hostile_store) -> None:
    port, _, _ = hostile_store
    for method in ("OPTIONS", "TRACE", "CONNECT", "PROPFIND", "MKCOL", "COPY", "MOVE", "LOCK", "BREW"):
        status, body = request(port, method, "/zarr.json")
        assert status in (405, 501), (method, status)
        assert b'"haarvol"' not in body


def test_serve_binds_loopback_by_default(store) -> None:
    """``haarvol serve`` (a real process) and make_server both bind 127.0.0.1 unless told otherwise."""
    import inspect
    import select
    import subprocess
    import sys

    from haarvol.store.serve import make_server

    assert inspect.signature(make_server).parameters["host"].default == "127.0.0.1"
    server = make_server(store, port=0)
    try:
        assert server.server_address[0] == "127.0.0.1"
    finally:
        server.server_close()
    process = subprocess.Popen([sys.executable, "-m", "haarvol.cli", "serve", str(store), "--port", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert select.select([process.stdout], [], [], 30)[0], "haarvol serve printed nothing in 30 s"
        line = process.stdout.readline()  # printed once the socket is bound
        assert line.startswith(f"serving {store} read-only at http://127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1].split("/")[0])
        status, body = request(port, "GET", "/zarr.json")
        assert status == 200 and body == (store / "zarr.json").read_bytes()
        assert request(port, "PUT", "/zarr.json", body=b"x")[0] == 405
    finally:
        process.kill()
        process.communicate(timeout=10)


def test_a_missing_or_corrupt_chunk_over_http_is_an_error_naming_it(tmp_path) -> None:
    """A 404 for a chunk is never read as a chunk of fill values."""
    root = tmp_path / "store"
    haarvol.encode("phantom:40x36x44", root, levels=2, chunk=16)  # level 2 arrays: one chunk each
    corrupt = root / "levels" / "2" / "dad" / "c" / "0" / "0" / "0"
    raw = bytearray(corrupt.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    corrupt.write_bytes(bytes(raw))
    server, base = serve_in_thread(root)
    try:
        with pytest.raises(haarvol.HaarvolError, match=r"levels/2/dad/c/0/0/0: corrupt chunk"):
            haarvol.open(base).read(1)
        (root / "approx" / "c" / "0" / "0" / "0").unlink()
        with pytest.raises(haarvol.HaarvolError, match=r"approx/c/0/0/0: chunk missing"):
            haarvol.open(base).read(2)
    finally:
        stop(server)


def test_channels_of_an_rgba_volume_over_http(tmp_path) -> None:
    from haarvol.volume.ops import convert
    from haarvol.volume.source import ArraySource

    data = np.random.default_rng(3).integers(0, 256, (40, 50, 60, 4), dtype=np.uint8)
    convert(ArraySource(data), tmp_path / "rgba.volb")
    root = tmp_path / "rgba.haar"
    haarvol.encode(tmp_path / "rgba.volb", root, levels=2, chunk=16)
    roi = ((5, 30), (0, 20), (10, 40))
    local = haarvol.open(root)
    expected = local.read(0, roi=roi, channels=[1, 3])
    server, base = start_recording(root)
    try:
        remote = haarvol.open(base)
        got = remote.read(0, roi=roi, channels=[1, 3])
        assert np.array_equal(got, expected)
        assert np.array_equal(got, data[5:30, 0:20, 10:40][..., [1, 3]])
        keys = sorted(remote.reader.stats.keys)
        assert keys == sorted(local.reader.stats.keys) == chunk_paths(requests_since(server, 0))
        assert keys and all(key.rsplit("/", 1)[1] in ("1", "3") for key in keys)  # only those channels
    finally:
        stop(server)

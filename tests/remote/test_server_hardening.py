"""``haarvol serve`` against hostile and careless clients, over real sockets on 127.0.0.1.

A symlink swapped while it is requested, a FIFO, a flood of silent and trickling sockets,
clients that read nothing or hang up mid-body, and byte ranges, good and bad. Every socket
has a timeout and every server short limits where a test waits for one, so each test stops
by itself within seconds.
"""

from __future__ import annotations

import http.client
import os
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import InvalidInputError
from haarvol.store.serve import ServeLimits, byte_range, serve_in_thread

SECRET = b"TOP-SECRET-OUTSIDE-THE-STORE"
INSIDE = b"an ordinary file inside the store"
BLOB = np.random.default_rng(17).integers(0, 256, 100_003, dtype=np.uint8).tobytes()
BIG = 32 << 20  # more than loopback's socket buffers hold: a send must wait for the client


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """A real store with a few extra files in it, beside a secret file."""
    tmp = tmp_path_factory.mktemp("hardening")
    root = tmp / "store"
    haarvol.encode("phantom:24x20x16", root, levels=1, chunk=8)
    (root / "blob.bin").write_bytes(BLOB)
    (root / "empty.bin").write_bytes(b"")
    (root / "big.bin").write_bytes(bytes(BIG))
    (root / "inside.txt").write_bytes(INSIDE)
    (root / "sub").mkdir()
    (root / "sub" / "f.txt").write_bytes(INSIDE)
    (tmp / "secret.txt").write_bytes(SECRET)
    (tmp / "outside").mkdir()
    (tmp / "outside" / "f.txt").write_bytes(SECRET)
    return root


def served(store: Path, **limits: float):
    server, base = serve_in_thread(store, limits=ServeLimits(**limits))
    return server, server.server_address[1]


def stop(server) -> None:
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def port(store):
    server, port = served(store)
    try:
        yield port
    finally:
        stop(server)


def get(conn: http.client.HTTPConnection, target: str, method: str = "GET",
        **headers: str) -> http.client.HTTPResponse:
    conn.request(method, target, headers={key.replace("_", "-"): value for key, value in headers.items()})
    response = conn.getresponse()
    response.body = response.read()  # type: ignore[attr-defined]
    return response


# --- byte ranges ------------------------------------------------------------------------------


def test_ranges_are_bit_exact_slices_on_one_kept_alive_connection(port) -> None:
    size = len(BLOB)
    ranges = {"bytes=0-0": (0, 1), "bytes=0-99": (0, 100), "bytes=100-": (100, size), "bytes=-10": (size - 10, size),
              "bytes=-1000000": (0, size), "bytes=5-99999999": (5, size), f"bytes={size - 1}-{size - 1}":
              (size - 1, size), "bytes=65530-65545": (65530, 65546), "bytes=1-" + "9" * 5000: (1, size),
              "Bytes = 7-8": (7, 9)}
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        get(conn, "/blob.bin", Range="bytes=0-0")
        sock = conn.sock
        for header, (start, stop) in ranges.items():
            response = get(conn, "/blob.bin", Range=header)
            assert response.status == 206, (header, response.status)
            assert response.getheader("Content-Range") == f"bytes {start}-{stop - 1}/{size}", header
            assert response.getheader("Content-Length") == str(stop - start), header
            assert response.body == BLOB[start:stop], header  # type: ignore[attr-defined]
        whole = get(conn, "/blob.bin")
        assert whole.status == 200 and whole.body == BLOB  # type: ignore[attr-defined]
        assert whole.getheader("Accept-Ranges") == "bytes" and whole.getheader("Content-Range") is None
        assert conn.sock is sock, "the connection was not kept alive"
    finally:
        conn.close()


def test_bad_ranges_get_416_and_the_connection_goes_on(port) -> None:
    size = len(BLOB)
    bad = [f"bytes={size}-", f"bytes={size}-{size + 10}", "bytes=" + "9" * 5000 + "-", "bytes=-0", "bytes=abc",
           "bytes=5-3", "bytes=", "bytes", "bytes=-", "bytes=--1", "bytes=1-2-3", "bytes=0x10-20", "bytes=+1-2"]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        for header in bad:
            response = get(conn, "/blob.bin", Range=header)
            assert response.status == 416, (header, response.status)
            assert response.getheader("Content-Range") == f"bytes */{size}", header
            assert response.body == b"", header  # type: ignore[attr-defined]
        empty = get(conn, "/empty.bin", Range="bytes=0-")
        assert empty.status == 416 and empty.getheader("Content-Range") == "bytes */0"
        assert get(conn, "/empty.bin", Range="bytes=-5").status == 416
        last = get(conn, "/blob.bin", Range="bytes=3-5")
        assert last.status == 206 and last.body == BLOB[3:6]  # type: ignore[attr-defined]
    finally:
        conn.close()


def test_several_ranges_other_units_if_range_and_head_get_the_whole_file(port) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        for headers in ({"Range": "bytes=0-1,5-6"}, {"Range": "items=0-5"}, {"Range": "bytes=0-5", "If-Range": "x"}):
            response = get(conn, "/blob.bin", **headers)
            assert response.status == 200 and response.body == BLOB, headers  # type: ignore[attr-defined]
        for headers in ({}, {"Range": "bytes=0-5"}, {"Range": "bytes=999999999-"}):  # HEAD: ranges are GET's
            head = get(conn, "/blob.bin", "HEAD", **headers)
            assert head.status == 200 and head.body == b"", headers  # type: ignore[attr-defined]
            assert head.getheader("Content-Length") == str(len(BLOB)) and head.getheader("Accept-Ranges") == "bytes"
        assert get(conn, "/nothing-here", "HEAD").status == 404
    finally:
        conn.close()


def test_byte_range_parser() -> None:
    assert byte_range("bytes=2-4", 10) == (2, 5)
    assert byte_range("bytes=2-", 10) == (2, 10)
    assert byte_range("bytes=-3", 10) == (7, 10)
    assert byte_range("bytes=0-1, 3-4", 10) is None and byte_range("lines=1-2", 10) is None
    for header in ("bytes=10-", "bytes=-0", "bytes=4-2", "bytes=a-b", "bytes=1"):
        with pytest.raises(InvalidInputError, match="Range 'bytes="):
            byte_range(header, 10)


def test_pipelined_requests_are_answered_in_order(port) -> None:
    requests = (b"GET /blob.bin HTTP/1.1\r\nHost: x\r\nRange: bytes=0-9\r\n\r\n"
                b"GET /inside.txt HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(requests)
        received = b""
        while piece := sock.recv(65536):
            received += piece
    first, _, rest = received.partition(b"\r\n\r\n")
    assert first.startswith(b"HTTP/1.1 206 ") and rest.startswith(BLOB[:10] + b"HTTP/1.1 200 ")
    assert rest.endswith(b"\r\n\r\n" + INSIDE)


# --- what is served -------------------------------------------------------------------------


def test_a_symlink_swapped_during_requests_never_serves_outside(store) -> None:
    """A thread swaps links inside the store between inside and outside targets (a file and a
    folder) while 1200 requests ask for them: links are never followed, so each is a 404."""
    outside = store.parent
    links = {"swap": (store / "inside.txt", outside / "secret.txt"), "swapdir": (store / "sub", outside / "outside")}
    done = threading.Event()

    def swap() -> None:
        turn = 0
        while not done.is_set():
            for name, targets in links.items():
                temporary = store / f".{name}.tmp"
                temporary.symlink_to(targets[turn % 2])
                os.replace(temporary, store / name)  # atomic: the name is always a link to one of them
            turn += 1

    swapper = threading.Thread(target=swap, daemon=True)
    swapper.start()
    server, port = served(store)
    statuses: dict[int, int] = {}
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        for i in range(1200):
            response = get(conn, "/swap" if i % 2 else "/swapdir/f.txt")
            assert SECRET not in response.body, f"request {i} served the file outside"  # type: ignore[attr-defined]
            statuses[response.status] = statuses.get(response.status, 0) + 1
    finally:
        done.set()
        swapper.join(5)
        conn.close()
        stop(server)
        for name in links:
            (store / name).unlink()
    assert statuses == {404: 1200}
    print(f"\n1200 requests for links swapped in and out of the store: {statuses}")


def test_a_fifo_is_refused_at_once(store, port) -> None:
    fifo = store / "fifo"
    os.mkfifo(fifo)
    try:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=3)  # a hang would raise TimeoutError
        start = time.monotonic()
        try:
            assert get(conn, "/fifo").status == 404
            assert get(conn, "/fifo", "HEAD").status == 404
            assert get(conn, "/sub").status == 404 and get(conn, "/sub/").status == 404
        finally:
            conn.close()
        assert time.monotonic() - start < 1
    finally:
        fifo.unlink()


def test_the_http_reader_reads_the_served_store_bit_exactly(store, port) -> None:
    local = haarvol.open(store)
    remote = haarvol.open(f"http://127.0.0.1:{port}")
    for level in (0, 1):
        expected, got = local.read(level), remote.read(level)
        assert got.dtype == expected.dtype and np.array_equal(got, expected)
        assert got.tobytes() == expected.tobytes()


# --- slow and careless clients ----------------------------------------------------------------


def threads_of(port: int) -> list[threading.Thread]:
    return [thread for thread in threading.enumerate() if thread.name.startswith(f"127.0.0.1:{port} ")]


def test_500_slow_sockets_neither_make_threads_nor_delay_a_normal_request(store) -> None:
    server, port = served(store)
    slow: list[socket.socket] = []
    try:
        before = threading.active_count()
        assert len(threads_of(port)) == 32 + 1  # the workers and the reception
        for i in range(500):
            sock = socket.create_connection(("127.0.0.1", port), timeout=5)
            if i % 2:  # half trickle a request that never ends, half send nothing
                sock.sendall(b"GET /zarr.json HTTP/1.1\r\nHost: x\r\n")
            slow.append(sock)
        for sock in slow[1::2]:
            sock.sendall(b"X-Slow: 1\r\n")
        start = time.monotonic()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        try:
            response = get(conn, "/zarr.json")
        finally:
            conn.close()
        elapsed = time.monotonic() - start
        assert response.status == 200 and response.body == (store / "zarr.json").read_bytes()  # type: ignore
        assert elapsed < 1, f"a normal request took {elapsed:.2f} s beside 500 slow sockets"
        assert len(threads_of(port)) == 32 + 1 and threading.active_count() <= before, "the slow sockets made threads"
        print(f"\nbeside 500 slow sockets: a normal request in {elapsed * 1000:.1f} ms, {len(threads_of(port))} "
              "threads of the server")
    finally:
        for sock in slow:
            sock.close()
        stop(server)


def ended(sock: socket.socket) -> bool:
    """Whether the server closed ``sock`` (end of stream or reset), within the socket's timeout."""
    try:
        while sock.recv(65536):
            pass
    except ConnectionResetError:
        pass
    except TimeoutError:
        return False
    return True


def test_silent_trickling_and_idle_connections_are_cut_at_their_deadlines(store) -> None:
    server, port = served(store, header_timeout=0.5, idle_timeout=1.0)
    try:
        start = time.monotonic()
        silent = socket.create_connection(("127.0.0.1", port), timeout=3)
        trickling = socket.create_connection(("127.0.0.1", port), timeout=0.2)
        for byte in b"GET /zarr.json HTTP/1.1\r\n":  # one byte per 0.1 s: each recv is quick, the head never ends
            try:
                trickling.send(bytes([byte]))
            except OSError:  # cut: what the test is waiting for
                break
            time.sleep(0.1)
        trickling.settimeout(3)
        assert ended(silent) and ended(trickling)
        assert 0.4 < time.monotonic() - start < 2.5

        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=3)
        assert get(conn, "/inside.txt").status == 200
        idle_from = time.monotonic()
        assert conn.sock is not None and ended(conn.sock)  # kept alive, then closed once idle
        assert 0.8 < time.monotonic() - idle_from < 2.5
        conn.close()
    finally:
        stop(server)


def test_clients_that_read_nothing_hold_a_worker_only_until_the_send_timeout(store) -> None:
    server, port = served(store, workers=2, send_timeout=0.5)
    stuck = []
    try:
        for _ in range(2):  # both workers, each blocked sending 32 MiB nobody reads
            sock = socket.create_connection(("127.0.0.1", port), timeout=3)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.sendall(b"GET /big.bin HTTP/1.1\r\nHost: x\r\n\r\n")
            stuck.append(sock)
        time.sleep(0.1)
        start = time.monotonic()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        try:
            assert get(conn, "/inside.txt").status == 200
        finally:
            conn.close()
        assert 0.3 < time.monotonic() - start < 2.5  # waited for a send timeout, no more
    finally:
        for sock in stuck:
            sock.close()
        stop(server)


def test_connections_past_the_limit_get_503(store) -> None:
    server, port = served(store, max_connections=4)
    held = [socket.create_connection(("127.0.0.1", port), timeout=3) for _ in range(4)]
    try:
        time.sleep(0.2)  # accepted by now
        with socket.create_connection(("127.0.0.1", port), timeout=3) as extra:
            assert extra.recv(65536).startswith(b"HTTP/1.1 503 ")
        for sock in held:
            sock.close()
        time.sleep(0.2)
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=3)
        try:
            assert get(conn, "/inside.txt").status == 200  # the slots are free again
        finally:
            conn.close()
    finally:
        for sock in held:
            sock.close()
        stop(server)


@pytest.mark.parametrize("verbose", [False, True])
def test_clients_hanging_up_mid_body_print_no_traceback(store, capfd, verbose) -> None:
    server, port = served(store)
    server.verbose = verbose
    try:
        for _ in range(10):
            sock = socket.create_connection(("127.0.0.1", port), timeout=3)
            sock.sendall(b"GET /big.bin HTTP/1.1\r\nHost: x\r\n\r\n")
            assert sock.recv(1024).startswith(b"HTTP/1.1 200 ")
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close with a reset
            sock.close()
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        try:
            assert get(conn, "/inside.txt").body == INSIDE  # type: ignore[attr-defined]
        finally:
            conn.close()
    finally:
        stop(server)
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Exception" not in err, err
    ended_lines = [line for line in err.splitlines() if "connection ended" in line]
    assert len(ended_lines) == (10 if verbose else 0), err


def test_limits_are_validated() -> None:
    for bad in ({"workers": 0}, {"workers": 2.5}, {"header_timeout": 0}, {"idle_timeout": float("inf")},
                {"send_timeout": float("nan")}, {"max_connections": -1}):
        with pytest.raises(InvalidInputError, match=rf"ServeLimits\.{next(iter(bad))}: expected a positive"):
            ServeLimits(**bad)

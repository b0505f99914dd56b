"""Network faults, injected for real: a loopback HTTP server serving a real store drops
connections, answers 500/503, stalls past the client's timeout, truncates bodies and
flips bytes, at random from a seeded RNG. The reader retries with bounded backoff and
timeouts and ends bit-exact, or fails with a NetworkError naming the URL, the attempts
and the last cause once its retry budget is spent. No test can hang: each runs its
reads in a thread joined with a deadline.
"""

from __future__ import annotations

import functools
import random
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError, NetworkError
from haarvol.store.serve import StoreRequestHandler, serve_in_thread

TIMEOUT = 0.25  # the client's connect/read timeout in these tests (seconds)
FAULTS = ("drop", "500", "503", "stall", "truncate", "wrong-bytes")


def bounded(function: Callable[[], Any], seconds: float) -> Any:
    """``function()`` in a daemon thread; fails the test if it has not returned in ``seconds``."""
    outcome: dict[str, Any] = {}

    def run() -> None:
        try:
            outcome["value"] = function()
        except BaseException as exc:  # handed to the test's thread
            outcome["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still running after {seconds} s: the reader hangs"
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


class FaultyHandler(StoreRequestHandler):
    """The real store handler; a GET meets a fault with probability ``server.rate``."""

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        server = self.server
        with server.lock:  # type: ignore[attr-defined]
            server.requests += 1  # type: ignore[attr-defined]
            fault = server.rng.choice(server.kinds) if server.rng.random() < server.rate else None  # type: ignore
            if fault is not None:
                server.injected[fault] += 1  # type: ignore[attr-defined]
        if fault is None:
            return super().do_GET()
        if fault == "drop":
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
        elif fault in ("500", "503"):
            self.send_error(int(fault), "injected fault")
        elif fault == "stall":
            time.sleep(3 * TIMEOUT)  # beyond the client's read timeout, then give up
            self.close_connection = True
        else:
            body = self._body()
            if body is None:
                return
            if fault == "truncate":
                sent = body[: len(body) // 2]
            else:  # "wrong-bytes": only chunk bodies, whose crc32c must catch it (metadata has none)
                sent = bytearray(body)
                if "/c/" in self.path and sent:
                    sent[len(sent) // 2] ^= 0x5A
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(bytes(sent))
            self.close_connection = True

    def _body(self) -> bytes | None:
        """The file's bytes if the request is for a store file; otherwise answer normally."""
        target = Path(self.translate_path(self.path))
        root = Path(self.directory).resolve()
        if not target.is_file() or root not in target.resolve().parents:
            super().do_GET()
            return None
        return target.read_bytes()


def start_faulty(store: Path, rate: float, seed: int, kinds: tuple[str, ...] = FAULTS):
    server, base = serve_in_thread(store)
    server.RequestHandlerClass = functools.partial(FaultyHandler, directory=str(Path(store).resolve()))
    server.lock = threading.Lock()
    server.rng = random.Random(seed)
    server.rate, server.kinds = rate, kinds
    server.requests = 0
    server.injected = Counter()
    return server, base


def stop(server) -> None:
    server.shutdown()
    server.server_close()


@pytest.fixture(scope="module")
def store(phantom_store) -> tuple[Path, np.ndarray]:
    """A real store of a noisy CT phantom: 3 levels, 73 chunks."""
    return phantom_store((40, 36, 34), 3, 16)


FIGURES: Counter = Counter()  # faults injected over the module, printed for docs/RELIABILITY.md


@pytest.mark.parametrize("seed", range(2))
def test_bit_exact_under_random_faults(store, seed: int) -> None:
    """Every level, coarse to fine, equals the local store's; the last equals the source."""
    path, data = store
    server, base = start_faulty(path, rate=0.3, seed=seed)
    try:
        remote = bounded(lambda: haarvol.open(base, retries=10, timeout=TIMEOUT), 30)
        levels = bounded(lambda: [r.data for r in remote.refine()], 60)
    finally:
        stop(server)
    local = [r.data for r in haarvol.open(path).refine()]
    assert len(levels) == len(local) == 4 and all(np.array_equal(a, b) for a, b in zip(levels, local))
    assert levels[-1].dtype == data.dtype and np.array_equal(levels[-1], data)
    injected = sum(server.injected.values())
    assert injected >= 10, server.injected  # the faults did happen...
    assert remote.bytes.retried >= 1  # ...and the reader did retry
    FIGURES.update(server.injected)
    FIGURES["requests"] += server.requests
    print(f"\nseed {seed}: {server.requests} requests, faults injected {dict(server.injected)}, "
          f"retries by one reader {remote.bytes.retried}; totals so far {dict(FIGURES)}")


@pytest.mark.parametrize("kind", FAULTS)
def test_every_request_failing_is_a_clear_error_after_the_budget(store, kind: str) -> None:
    path, _ = store
    server, base = start_faulty(path, rate=1.0, seed=0, kinds=(kind,))
    try:
        if kind == "wrong-bytes":  # metadata passes unharmed: the chunk checksum is what fails
            # no stall here: a longer timeout keeps a loaded machine from adding retries to the count
            remote = bounded(lambda: haarvol.open(base, retries=2, timeout=5.0), 20)
            with pytest.raises(FormatError, match=r"approx/c/0/0/0: corrupt chunk.*fetched 3 times"):
                bounded(lambda: remote.read(3), 10)
        else:
            # only a stall needs the short timeout; the others fail at once, however loaded the machine
            timeout = TIMEOUT if kind == "stall" else 5.0
            start = time.monotonic()
            with pytest.raises(NetworkError) as info:
                bounded(lambda: haarvol.open(base, retries=2, timeout=timeout), 20)
            elapsed = time.monotonic() - start
            message = str(info.value)
            assert f"{base}/zarr.json" in message and "after 3 attempts" in message, message
            cause = {"drop": "RemoteDisconnected|ConnectionResetError|BadStatusLine", "500": "HTTP 500",
                     "503": "HTTP 503", "stall": "timed out|TimeoutError", "truncate": "Content-Length"}[kind]
            assert any(c in message for c in cause.split("|")), message
            # 3 attempts (a stall: each ends at the timeout), at most 0.05 + 0.1 s of backoff, 2 s of slack
            assert elapsed < 3 * TIMEOUT + 0.15 + 2.0, elapsed
    finally:
        stop(server)
    # wrong bytes: 2 metadata + 3 tries + the root read again (to tell a replaced store from a damaged one)
    assert server.requests == (6 if kind == "wrong-bytes" else 3), server.requests


def test_a_missing_key_is_not_retried(store) -> None:
    """404 means missing: one request, then the reader's 'chunk missing' error."""
    path, _ = store
    server, base = start_faulty(path, rate=0.0, seed=0)
    try:
        remote = haarvol.open(base, retries=5, timeout=TIMEOUT)
        before = server.requests
        assert remote.bytes.get("approx/c/9/9/9") is None
        assert server.requests == before + 1 and remote.bytes.retried == 0
    finally:
        stop(server)


def _silent_server(behaviour: str) -> tuple[socket.socket, str, threading.Event]:
    """A raw TCP server that accepts and then never answers (``stall``) or trickles one
    byte of an endless body every 50 ms (``trickle``)."""
    listener = socket.create_server(("127.0.0.1", 0))
    done = threading.Event()

    def serve() -> None:
        listener.settimeout(0.1)
        held = []
        while not done.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:  # the listener was closed: the test is over
                break
            held.append(conn)
            if behaviour == "trickle":
                threading.Thread(target=_trickle, args=(conn, done), daemon=True).start()
        for conn in held:
            conn.close()

    threading.Thread(target=serve, daemon=True).start()
    return listener, f"http://127.0.0.1:{listener.getsockname()[1]}", done


def _trickle(conn: socket.socket, done: threading.Event) -> None:
    try:
        conn.recv(65536)
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Length: 1000000\r\n\r\n")
        while not done.is_set():
            conn.sendall(b"x")
            time.sleep(0.05)
    except OSError:
        pass


@pytest.mark.parametrize("behaviour", ["stall", "trickle"])
def test_a_server_that_never_finishes_cannot_hang_the_reader(behaviour: str) -> None:
    listener, base, done = _silent_server(behaviour)
    try:
        start = time.monotonic()
        with pytest.raises(NetworkError, match=r"zarr\.json: cannot fetch after 2 attempts") as info:
            bounded(lambda: haarvol.open(base, retries=1, timeout=TIMEOUT), 10)
        elapsed = time.monotonic() - start
    finally:
        done.set()
        listener.close()
    # a stall ends at the read timeout; a trickle at the body deadline, 4 timeouts
    assert elapsed < 2 * 4 * TIMEOUT + 1.0, elapsed
    assert ("timed out" if behaviour == "stall" else "not received within 1 s") in str(info.value), info.value


def test_a_refused_connection_is_retried_then_named() -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        port = probe.getsockname()[1]  # closed again: nothing listens there now
    with pytest.raises(NetworkError, match=rf"127\.0\.0\.1:{port}/zarr\.json: cannot fetch after 3 attempts: "
                                          r"ConnectionRefusedError"):
        bounded(lambda: haarvol.open(f"http://127.0.0.1:{port}", retries=2, timeout=TIMEOUT), 10)


def test_forbidden_is_an_error_at_once(store) -> None:
    """A 4xx other than 404 will not change on retry: one request, a NetworkError naming it."""
    path, _ = store

    class Forbidden(StoreRequestHandler):
        def do_GET(self) -> None:  # noqa: N802
            self.server.hits += 1
            self.send_error(403, "forbidden")

    server, base = serve_in_thread(path)
    server.hits = 0
    server.RequestHandlerClass = functools.partial(Forbidden, directory=str(path.resolve()))
    try:
        with pytest.raises(NetworkError, match=r"zarr\.json: HTTP 403"):
            bounded(lambda: haarvol.open(base, retries=4, timeout=TIMEOUT), 10)
        assert server.hits == 1
    finally:
        stop(server)


def test_retry_options_are_validated() -> None:
    for kwargs in ({"retries": -1}, {"retries": 1.5}, {"timeout": 0}, {"timeout": float("inf")}):
        with pytest.raises(haarvol.HaarvolError, match="retries|timeout"):
            haarvol.open("http://127.0.0.1:9", **kwargs)

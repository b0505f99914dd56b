"""An HTTP server whose connections wait for their requests in one thread, not in a worker each.

A thread-per-connection server gives every client a thread for as long as it keeps its socket
open, so a flood of slow or silent sockets makes as many threads and starves the others. Here
one reception thread holds every connection while its request line and headers arrive (at most
``header_timeout`` seconds from the accept, or from the first byte of a keep-alive request) and
while it idles between keep-alive requests (at most ``idle_timeout``); a connection whose headers
are complete goes, through a bounded queue, to a fixed pool of workers, which hand it back to the
reception once answered. A slow client costs a socket, not a worker: a worker is held only while
it answers, and a send that makes no progress for ``send_timeout`` ends the connection. A
connection past ``max_connections``, or a request that finds the queue full, gets 503 at once.
"""

from __future__ import annotations

import http.server
import io
import math
import queue
import selectors
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

from haarvol.errors import InvalidInputError

__all__ = ["ServeLimits", "DEFAULT_LIMITS", "PooledHTTPServer", "PooledRequestHandler"]

_RECV = 1 << 16
_HEAD_LIMIT = 1 << 16  # gathered by the reception; a longer head is read on (or refused) by http.server
_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nRetry-After: 1\r\n"
         b"Connection: close\r\n\r\n")


@dataclass(frozen=True)
class ServeLimits:
    """A server's timeouts (seconds) and sizes."""

    header_timeout: float = 10.0  # request line and headers, from the accept or a keep-alive request's first byte
    idle_timeout: float = 30.0    # a keep-alive connection between two requests
    send_timeout: float = 30.0    # one send of a response that makes no progress
    workers: int = 32             # threads answering requests
    queue: int = 64               # requests with complete headers waiting for a worker
    max_connections: int = 512    # open at once, waiting, queued or being answered

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if not (value > 0 and math.isfinite(value)) or (field.type == "int" and not isinstance(value, int)):
                raise InvalidInputError(f"ServeLimits.{field.name}: expected a positive {field.type}, found {value!r}")


DEFAULT_LIMITS = ServeLimits()


class _Client(socket.socket):
    """An accepted connection, with the bytes received but not yet parsed and its current deadline."""

    address: Any
    pending: bytearray
    deadline: float
    idle: bool  # waiting between two keep-alive requests: the next byte starts a header deadline
    keep: bool  # set by its handler: the connection stays open for another request

    @classmethod
    def adopt(cls, sock: socket.socket, address: Any, deadline: float) -> _Client:
        client = cls(sock.family, sock.type, sock.proto, fileno=sock.detach())
        client.address, client.pending, client.deadline = address, bytearray(), deadline
        client.idle = client.keep = False
        return client

    def head_complete(self) -> bool:
        """Whether the pending bytes hold a whole request line and headers (an empty line ends them)."""
        return b"\n\n" in self.pending or b"\n\r\n" in self.pending


class _RequestReader(io.BufferedIOBase):
    """A client's reading side as ``http.server`` uses it: the pending bytes first, then ``recv``
    until the client's deadline. Bytes past the request stay pending for the next one."""

    def __init__(self, client: _Client) -> None:
        super().__init__()
        self._client = client

    def readable(self) -> bool:
        return True

    def readline(self, size: int | None = -1, /) -> bytes:
        pending = self._client.pending
        limit = -1 if size is None else size
        while True:
            end = pending.find(b"\n") + 1  # 0: no whole line yet
            if 0 <= limit <= len(pending) and not 0 < end <= limit:
                return self._take(limit)
            if end:
                return self._take(end)
            if not self._receive():
                return self._take(len(pending))

    def read(self, size: int | None = -1, /) -> bytes:
        pending = self._client.pending
        while (size is None or size < 0 or len(pending) < size) and self._receive():
            pass
        return self._take(len(pending) if size is None or size < 0 else min(size, len(pending)))

    def _take(self, count: int) -> bytes:
        data = bytes(self._client.pending[:count])
        del self._client.pending[:count]
        return data

    def _receive(self) -> bool:
        """Append the client's next bytes to its pending ones; False at the end of its stream."""
        client = self._client
        remaining = client.deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"request line and headers not received by their deadline ({client.address})")
        previous = client.gettimeout()
        client.settimeout(remaining)
        try:
            data = client.recv(_RECV)
        finally:
            client.settimeout(previous)
        client.pending += data
        return bool(data)


class PooledRequestHandler(http.server.BaseHTTPRequestHandler):
    """The handler side of :class:`PooledHTTPServer`: answers the request the reception gathered and
    those already received behind it, and ends quietly (one log line) when the client goes away."""

    protocol_version = "HTTP/1.1"  # keep-alive; every answer carries a Content-Length
    disable_nagle_algorithm = True  # headers and body are two sends: Nagle would hold the body for an ACK

    def setup(self) -> None:
        super().setup()
        if not isinstance(self.connection, _Client):
            raise InvalidInputError(f"{type(self).__name__}: expected a connection of a PooledHTTPServer, found "
                                    f"{type(self.connection).__name__}")
        self.rfile.close()  # the socket's own reader: replaced, the reception may have read past its buffer
        self.rfile = _RequestReader(self.connection)

    def handle(self) -> None:
        self.close_connection = True
        try:
            self.handle_one_request()
            while not self.close_connection and self.connection.head_complete():
                self.handle_one_request()
        except OSError as exc:  # reset, broken pipe, a send timed out: nothing to answer, nobody to tell
            self.close_connection = True
            self.log_message("connection ended: %r", exc)
        self.connection.keep = not self.close_connection


class PooledHTTPServer(http.server.HTTPServer):
    """An HTTP server with one reception thread and a fixed pool of workers (see the module)."""

    request_queue_size = 128  # listen backlog: a burst of connections is accepted, not dropped by the kernel

    def __init__(self, address: tuple[str, int], handler: Callable[..., socketserver.BaseRequestHandler],
                 limits: ServeLimits = DEFAULT_LIMITS) -> None:
        super().__init__(address, handler)  # binds first: nothing below is left to close if that fails
        self.limits = limits
        self._work: queue.Queue[_Client | None] = queue.Queue()  # bounded by _gather, so stopping never blocks
        self._inbox: queue.SimpleQueue[_Client] = queue.SimpleQueue()  # for the reception, from other threads
        self._selector = selectors.DefaultSelector()  # the reception's own, like _waiting
        self._waiting: set[_Client] = set()
        self._wake, self._waker = socket.socketpair()
        self._waker.setblocking(False)
        self._closing = threading.Event()
        self._lock = threading.Lock()
        self._open = 0
        host, port = self.server_address[:2]
        where = f"{host!s}:{port}"
        self._reception = threading.Thread(target=self._receive, name=f"{where} reception", daemon=True)
        self._reception.start()
        for number in range(limits.workers):
            threading.Thread(target=self._answer, name=f"{where} worker {number}", daemon=True).start()

    def get_request(self) -> tuple[_Client, Any]:
        sock, address = self.socket.accept()
        return _Client.adopt(sock, address, time.monotonic() + self.limits.header_timeout), address

    def process_request(self, request: Any, client_address: Any) -> None:
        with self._lock:
            self._open += 1
            over = self._open > self.limits.max_connections
        if over:
            self._refuse(request)
        else:
            self._to_reception(request)

    def server_close(self) -> None:
        """Stop listening, close every waiting connection and end the workers once they have answered."""
        super().server_close()
        if not hasattr(self, "_reception"):  # the bind failed (a busy port): socketserver closes before we began
            return
        with self._lock:
            self._closing.set()
        self._wake_reception()
        self._reception.join()
        while True:
            try:
                client = self._work.get_nowait()
            except queue.Empty:
                break
            if client is not None:
                self._close(client)
        for _ in range(self.limits.workers):
            self._work.put(None)
        self._wake.close()
        self._waker.close()

    def _to_reception(self, client: _Client) -> None:
        with self._lock:  # against server_close: once it has begun, the reception may have drained its inbox
            stopping = self._closing.is_set()
            if not stopping:
                self._inbox.put(client)
        if stopping:
            self._close(client)
        else:
            self._wake_reception()

    def _wake_reception(self) -> None:
        try:
            self._waker.send(b"\0")
        except OSError:  # full (a wake is pending anyway) or closed (the server is stopping)
            pass

    def _receive(self) -> None:
        """The reception thread: gathers request heads and idles keep-alive connections until their deadlines."""
        self._selector.register(self._wake, selectors.EVENT_READ)
        try:
            while not self._closing.is_set():
                deadline = min((client.deadline for client in self._waiting), default=None)
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                for key, _ in self._selector.select(timeout):
                    if key.fileobj is self._wake:
                        self._wake.recv(_RECV)
                        while not self._inbox.empty():
                            client = self._inbox.get()
                            client.setblocking(False)
                            self._selector.register(client, selectors.EVENT_READ, client)
                            self._waiting.add(client)
                    else:
                        self._gather(key.data)
                now = time.monotonic()
                for client in [client for client in self._waiting if client.deadline <= now]:
                    self._leave(client)
                    self._close(client)
        finally:
            self._selector.close()
            while not self._inbox.empty():
                self._waiting.add(self._inbox.get())
            for client in self._waiting:
                self._close(client)

    def _gather(self, client: _Client) -> None:
        """Receive what a waiting client sent; once its head is complete, or it has gone, it leaves the reception."""
        try:
            data = client.recv(_RECV)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if data:
            if client.idle:
                client.idle, client.deadline = False, time.monotonic() + self.limits.header_timeout
            client.pending += data
            if not client.head_complete() and len(client.pending) < _HEAD_LIMIT:
                return
        self._leave(client)
        if not data:
            self._close(client)
        elif self._work.qsize() >= self.limits.queue:
            self._refuse(client)
        else:
            self._work.put(client)

    def _leave(self, client: _Client) -> None:
        self._selector.unregister(client)
        self._waiting.discard(client)

    def _answer(self) -> None:
        """A worker: answers the queued clients, then hands each back to the reception or closes it."""
        while (client := self._work.get()) is not None:
            client.keep = False
            try:
                client.settimeout(self.limits.send_timeout)
                self.finish_request(client, client.address)
            except OSError:  # the client went away before or after its answer: nothing to report
                pass
            except Exception:
                self.handle_error(client, client.address)
            if client.keep:
                client.idle = not client.pending
                client.deadline = time.monotonic() + (
                    self.limits.idle_timeout if client.idle else self.limits.header_timeout)
                self._to_reception(client)
            else:
                self._close(client)

    def _refuse(self, client: _Client) -> None:
        """Answer 503 without waiting (whatever fits in the socket's buffer) and close."""
        try:
            client.setblocking(False)
            client.send(_BUSY)
        except OSError:
            pass
        self._close(client)

    def _close(self, client: _Client) -> None:
        self.shutdown_request(client)
        with self._lock:
            self._open -= 1

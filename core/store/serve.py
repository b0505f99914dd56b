"""Serve a store read-only over HTTP: GET and HEAD of the regular files inside it, nothing else.

Files are opened by :func:`haarvol.store.confine.open_inside` (no symlink is followed, so none
swapped in during a request can lead out), connections are scheduled by
:class:`haarvol.store.connections.PooledHTTPServer` (timeouts, a bounded pool of workers), and a
GET may ask for one byte range (``Range: bytes=a-b``, ``a-``, ``-n``): 206 with Content-Range;
416 with ``Content-Range: bytes */size`` when it is malformed or starts past the end; several
ranges, another unit, or an ``If-Range`` are answered with the whole file (200), as RFC 9110 allows.

Under ``/ngff/`` it serves, instead of files, the store's OME-Zarr view (:mod:`haarvol.ngff`),
computed on demand, with the same ranges. Every answer allows any origin to read it (CORS
``Access-Control-Allow-Origin: *``: a viewer on another port), and a CORS preflight (an
OPTIONS asking for GET or HEAD) is answered 204; any other OPTIONS is refused like a write.
"""

from __future__ import annotations

import errno
import functools
import http.server
import io
import ipaddress
import os
import re
import socket
import socketserver
import threading
import urllib.parse
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

from haarvol.errors import HaarvolError, InvalidInputError
from haarvol.store.confine import open_inside
from haarvol.store.connections import DEFAULT_LIMITS, PooledHTTPServer, PooledRequestHandler, ServeLimits

if TYPE_CHECKING:
    from _typeshed import WriteableBuffer

    from haarvol.ngff.view import NgffView

__all__ = ["StoreRequestHandler", "StoreServer", "StoreServer6", "ServeLimits", "make_server", "serve_in_thread",
           "server_url", "url_host", "is_loopback", "byte_range"]

_SPAN = re.compile(r"(\d*)-(\d*)")
_DIGITS = 18  # a bound of more digits exceeds any file's size
NGFF_PREFIX = "ngff"  # /ngff/KEY: the store's OME-Zarr view (haarvol.ngff), not a file of the folder


def byte_range(header: str, size: int) -> tuple[int, int] | None:
    """The bytes ``[start, stop)`` of a file of ``size`` bytes that a ``Range`` header asks for.

    None when the whole file is to be sent instead (another unit than bytes, several ranges);
    :class:`InvalidInputError` when the range is malformed or not satisfiable (416).
    """
    unit, _, spec = header.partition("=")
    if unit.strip().lower() != "bytes" or "," in spec:
        return None
    match = _SPAN.fullmatch(spec.strip())
    if match is None:
        raise InvalidInputError(f"Range {header!r}: expected bytes=first-last, bytes=first- or bytes=-suffix")
    first, last = (_bound(group, size) for group in match.groups())
    if first is None:  # -suffix: the last bytes
        if last is None:
            raise InvalidInputError(f"Range {header!r}: expected bytes=first-last, bytes=first- or bytes=-suffix")
        if last == 0 or size == 0:
            raise InvalidInputError(f"Range {header!r}: an empty suffix of a {size}-byte file")
        return max(0, size - last), size
    if first >= size:
        raise InvalidInputError(f"Range {header!r}: starts at or past the end of a {size}-byte file")
    if last is None:
        return first, size
    if last < first:
        raise InvalidInputError(f"Range {header!r}: last byte {last} before first byte {first}")
    return first, min(last, size - 1) + 1


def _bound(digits: str, size: int) -> int | None:
    """One bound of a range: None if absent, ``size`` if longer than any file's (Python's int() refuses
    thousands of digits)."""
    if not digits:
        return None
    return int(digits) if len(digits) <= _DIGITS else size


class _FileSlice(io.RawIOBase):
    """Bytes ``[start, stop)`` of an open file, read with ``preadv`` at their own offset; owns the descriptor."""

    def __init__(self, fd: int, start: int, stop: int, name: str) -> None:
        super().__init__()
        self._fd, self._offset, self._stop, self._name = fd, start, stop, name

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: WriteableBuffer, /) -> int:
        view = memoryview(buffer).cast("B")[: self._stop - self._offset]
        if not view:
            return 0
        got = os.preadv(self._fd, [view], self._offset)
        if got == 0:  # the Content-Length sent can no longer be met: the connection must end, not go on short
            raise OSError(errno.EIO, f"shorter than when its answer began (ends at byte {self._offset})", self._name)
        self._offset += got
        return got

    def close(self) -> None:
        if not self.closed:
            os.close(self._fd)
        super().close()


def _names(target: str) -> list[str] | None:
    """The path components a request target names inside the store; None for the root or a ``..``."""
    path = urllib.parse.unquote(target.split("?", 1)[0].split("#", 1)[0])
    names = [name for name in path.split("/") if name not in ("", ".")]
    return names if names and ".." not in names else None


class StoreRequestHandler(PooledRequestHandler, http.server.SimpleHTTPRequestHandler):
    """Regular files under the store's folder; no listings, no paths outside, no symlinks."""

    server_version = "haarvol"

    def send_head(self) -> BinaryIO | None:
        names = _names(self.path)
        if names is not None and names[0] == NGFF_PREFIX:
            return self._send_view_head("/".join(names[1:]))
        try:
            if names is None:
                raise IsADirectoryError(errno.EISDIR, "the store's folder", self.path)
            fd, found = open_inside(self.directory, names)
        except IsADirectoryError:
            self.send_error(404, "no listings")
            return None
        except (OSError, InvalidInputError):  # missing, a symlink, a FIFO, a NUL byte, a name too long
            self.send_error(404, "not found")
            return None
        name = "/".join(names)
        try:
            body = self._send_file_head(fd, found, name)
        except BaseException:
            os.close(fd)
            raise
        if body is None:
            os.close(fd)
        return body

    def _send_file_head(self, fd: int, found: os.stat_result, name: str) -> BinaryIO | None:
        """The head of a 200, 206 or 416 answer; the body (owning ``fd``) for the first two."""
        span = self._send_range_head(found.st_size, self.guess_type(name), int(found.st_mtime))
        return None if span is None else io.BufferedReader(_FileSlice(fd, *span, name), 1 << 16)

    def _send_range_head(self, size: int, content_type: str, modified: int | None) -> tuple[int, int] | None:
        """The head of a 200, 206 or 416 answer for a body of ``size`` bytes; the bytes
        ``[start, stop)`` to send for the first two, None for a 416."""
        ranged = self.command == "GET" and "Range" in self.headers and "If-Range" not in self.headers
        try:
            span = byte_range(self.headers["Range"], size) if ranged else None
        except InvalidInputError:
            self.send_response(416)
            self.send_header("Content-Range", f"bytes */{size}")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return None
        start, stop = span or (0, size)
        self.send_response(200 if span is None else 206)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(stop - start))
        if span is not None:
            self.send_header("Content-Range", f"bytes {start}-{stop - 1}/{size}")
        self.send_header("Accept-Ranges", "bytes")
        if modified is not None:
            self.send_header("Last-Modified", self.date_time_string(modified))
        self.end_headers()
        return start, stop

    def _send_view_head(self, key: str) -> BinaryIO | None:
        """The head of an answer of the OME-Zarr view's ``key`` (``/ngff/KEY``); its body."""
        server = self.server
        assert isinstance(server, StoreServer)
        try:
            body = server.ngff_view().get(key) if key else None
        except HaarvolError as exc:  # the store is incomplete or damaged: said in the log, not to the client
            self.log_error("OME-Zarr view, %s: %s", key, exc)
            server.forget_view()  # a store re-encoded in place is opened afresh by the next request
            self.send_error(500, "the store's OME-Zarr view cannot be read (see the server's log)")
            return None
        if body is None:
            self.send_error(404, "not found")
            return None
        kind = "application/json" if key.rpartition("/")[2] == "zarr.json" else "application/octet-stream"
        span = self._send_range_head(len(body), kind, None)
        return None if span is None else io.BytesIO(body[span[0] : span[1]])

    def end_headers(self) -> None:
        # every answer, errors included, may be read by a page of another origin (a viewer on another port)
        self.send_header("Access-Control-Allow-Origin", "*")
        self.send_header("Access-Control-Expose-Headers", "Content-Length, Content-Range, Accept-Ranges")
        super().end_headers()

    def do_OPTIONS(self) -> None:  # noqa: N802 - http.server's naming
        """A CORS preflight of a GET or HEAD: 204 allowing them (and a Range header); any other OPTIONS: 405."""
        if self.headers.get("Access-Control-Request-Method", "").upper() not in ("GET", "HEAD"):
            self.send_error(405, "read-only")
            return
        self.send_response(204)
        self.send_header("Access-Control-Allow-Methods", "GET, HEAD, OPTIONS")
        self.send_header("Access-Control-Allow-Headers", "Range, If-Range, Content-Type")
        self.send_header("Access-Control-Max-Age", "86400")
        self.send_header("Content-Length", "0")
        self.end_headers()

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
        if getattr(self.server, "verbose", False):
            super().log_message(format, *args)

    def do_POST(self) -> None:  # noqa: N802 - http.server's naming
        self.send_error(405, "read-only")

    do_PUT = do_DELETE = do_PATCH = do_POST  # noqa: N815


class StoreServer(PooledHTTPServer):
    """The server of one store; ``verbose`` logs every request to stderr. ``root`` is the
    store's folder, whose OME-Zarr view (:meth:`ngff_view`) is opened at its first request."""

    verbose = False
    root = ""

    def __init__(self, address: tuple[str, int], handler: Callable[..., socketserver.BaseRequestHandler],
                 limits: ServeLimits = DEFAULT_LIMITS) -> None:
        super().__init__(address, handler, limits)
        self._view: NgffView | None = None
        self._view_lock = threading.Lock()

    def ngff_view(self) -> NgffView:
        """The OME-Zarr view of the store (:mod:`haarvol.ngff`), opened once."""
        from haarvol.ngff.view import NgffView
        from haarvol.stream.refine import open_store

        with self._view_lock:
            if self._view is None:
                self._view = NgffView(open_store(self.root))
            return self._view

    def forget_view(self) -> None:
        """Let the view go: the next request opens the store again."""
        with self._view_lock:
            self._view = None


class StoreServer6(StoreServer):
    """The same on an IPv6 address (``::1``)."""

    address_family = socket.AF_INET6


def make_server(store: str | Path, host: str = "127.0.0.1", port: int = 0, *, verbose: bool = False,
                limits: ServeLimits = DEFAULT_LIMITS) -> StoreServer:
    """A server of ``store`` bound to ``host:port`` (0: a free port), not yet serving."""
    root = Path(store)
    if not (root / "zarr.json").is_file():
        raise InvalidInputError(f"{root}: not a store folder (no zarr.json)")
    handler = functools.partial(StoreRequestHandler, directory=str(root.resolve()))
    server_class = StoreServer6 if ":" in host else StoreServer
    try:
        server = server_class((host, port), handler, limits)
    except OSError as exc:  # a busy port, an address this machine does not have, a privileged port
        where = f"{url_host(host)}:{port}"
        busy = " (another program serves on it: choose another --port)" if exc.errno == errno.EADDRINUSE else ""
        raise InvalidInputError(f"{where}: cannot serve there: {exc.strerror or exc}{busy}") from None
    server.verbose = verbose
    server.root = str(root.resolve())
    return server


def serve_in_thread(store: str | Path, host: str = "127.0.0.1", port: int = 0, *,
                    limits: ServeLimits = DEFAULT_LIMITS) -> tuple[StoreServer, str]:
    """Start a server in a daemon thread; returns it and its base URL (call ``shutdown()``, then ``server_close()``)."""
    server = make_server(store, host, port, limits=limits)
    thread = threading.Thread(target=server.serve_forever, name="haarvol-serve", daemon=True)
    thread.start()
    return server, server_url(server)


def server_url(server: StoreServer) -> str:
    """The base URL a server answers on, its bound address and port."""
    address, bound = server.server_address[:2]
    assert isinstance(address, str)  # an IPv4 or IPv6 server's host is a str
    return f"http://{url_host(address)}:{bound}"


def url_host(address: str) -> str:
    """An address as a URL's host: an IPv6 one in brackets."""
    return f"[{address}]" if ":" in address else address


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable from this machine only (127.0.0.0/8, ``::1``, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

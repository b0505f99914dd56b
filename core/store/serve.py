"""Serve a store read-only over HTTP: GET and HEAD of files inside it, nothing else."""

from __future__ import annotations

import errno
import functools
import http.server
import ipaddress
import os
import socket
import threading
from pathlib import Path
from typing import BinaryIO

from haarvol.errors import InvalidInputError

__all__ = ["StoreRequestHandler", "StoreServer", "StoreServer6", "make_server", "serve_in_thread", "server_url",
           "url_host", "is_loopback"]


class StoreRequestHandler(http.server.SimpleHTTPRequestHandler):
    """Files under the store's folder; no listings, no paths outside, no symlinks out."""

    server_version = "haarvol"

    def list_directory(self, path: str | os.PathLike[str]) -> None:
        self.send_error(404, "no listings")
        return None

    def send_head(self) -> BinaryIO | None:
        root = Path(self.directory).resolve()
        try:
            target = Path(self.translate_path(self.path)).resolve()
            inside = target == root or root in target.parents
            is_dir = inside and target.is_dir()
        except (OSError, ValueError, RuntimeError):  # a NUL byte, a symlink loop, a name too long
            self.send_error(404, "not found")
            return None
        if not inside:
            self.send_error(404, "outside the store")
            return None
        if is_dir:
            self.send_error(404, "no listings")
            return None
        return super().send_head()

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 - the base class's name
        if getattr(self.server, "verbose", False):
            super().log_message(format, *args)

    def do_POST(self) -> None:  # noqa: N802 - http.server's naming
        self.send_error(405, "read-only")

    do_PUT = do_DELETE = do_PATCH = do_POST  # noqa: N815


class StoreServer(http.server.ThreadingHTTPServer):
    """The server of one store; ``verbose`` logs every request to stderr."""

    verbose = False


class StoreServer6(StoreServer):
    """The same on an IPv6 address (``::1``)."""

    address_family = socket.AF_INET6


def make_server(store: str | Path, host: str = "127.0.0.1", port: int = 0, *, verbose: bool = False
                ) -> StoreServer:
    root = Path(store)
    if not (root / "zarr.json").is_file():
        raise InvalidInputError(f"{root}: not a store folder (no zarr.json)")
    handler = functools.partial(StoreRequestHandler, directory=str(root.resolve()))
    server_class = StoreServer6 if ":" in host else StoreServer
    try:
        server = server_class((host, port), handler)
    except OSError as exc:  # a busy port, an address this machine does not have, a privileged port
        where = f"{url_host(host)}:{port}"
        busy = " (another program serves on it: choose another --port)" if exc.errno == errno.EADDRINUSE else ""
        raise InvalidInputError(f"{where}: cannot serve there: {exc.strerror or exc}{busy}") from None
    server.daemon_threads = True
    server.verbose = verbose
    return server


def serve_in_thread(store: str | Path, host: str = "127.0.0.1", port: int = 0
                    ) -> tuple[StoreServer, str]:
    """Start a server in a daemon thread; returns it and its base URL (call ``shutdown()``)."""
    server = make_server(store, host, port)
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

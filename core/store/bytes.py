"""The one byte layer of readers and the encoder: :class:`ByteStore`, key -> bytes over a
folder, an fsspec URL or ``http(s)://`` (read-only), remote reads retried."""

from __future__ import annotations

import http.client
import json
import math
import os
import random
import shutil
import tempfile
import threading
import time
import urllib.parse
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from haarvol.atomic import atomic_path, directory_mode
from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError, NetworkError

T = TypeVar("T")

# requests in flight at once to one HTTP store, each on its own persistent connection: fetching is
# I/O, so more than the cores (on loopback 8 reach what 16 do; docs/BENCHMARKS.md section 11)
HTTP_CONNECTIONS = 8

# what names a volume to read, not a store: neuroglancer's data-source prefixes, which haarvol.io's
# OME-Zarr and precomputed readers take before a URL (``zarr://https://...``) or a folder
VOLUME_URL_PREFIXES = ("zarr://", "precomputed://")


class ByteStore:
    """Key -> bytes over a folder or a URL (``None`` for a missing key); the one byte layer
    of readers and the encoder, the only code that tells a folder from an object store.
    Writes (atomic ``put``, ``sync``, folders, removals, :meth:`replace_tree`) work on
    folders and fsspec URLs; an ``http(s)://`` store is read-only.

    ``http(s)://`` is fetched with :mod:`http.client` (a connect and read ``timeout`` in
    seconds, a whole-body deadline of ``4 * timeout``, the body checked against its
    Content-Length) over a pool of at most ``connections`` persistent (keep-alive)
    connections, one request in flight on each: callers in more threads wait for a free
    one; other URLs go through fsspec. A remote fetch that fails
    transiently (connection error, timeout, 5xx, short body, or a body that fails its
    check in :meth:`get_checked`) is retried up to ``retries`` times with exponential
    backoff from ``backoff`` seconds, capped at 2 s, with full jitter; then it is a
    :class:`NetworkError` naming the URL, the attempts and the last cause. A 404 is a
    missing key at once; other 4xx are errors at once.
    """

    def __init__(self, url: str, *, retries: int = 3, timeout: float = 10.0, backoff: float = 0.05,
                 connections: int = HTTP_CONNECTIONS) -> None:
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise InvalidInputError(f"retries must be a non-negative integer, got {retries!r}")
        if isinstance(connections, bool) or not isinstance(connections, int) or connections < 1:
            raise InvalidInputError(f"connections must be a positive integer, got {connections!r}")
        if not (isinstance(timeout, (int, float)) and 0 < timeout < math.inf):
            raise InvalidInputError(f"timeout must be a positive number of seconds, got {timeout!r}")
        if not (isinstance(backoff, (int, float)) and 0 <= backoff < math.inf):
            raise InvalidInputError(f"backoff must be a non-negative number of seconds, got {backoff!r}")
        self.url = url.rstrip("/")
        self.retries, self.timeout, self.backoff = retries, float(timeout), float(backoff)
        self.retried = 0  # fetches repeated after a transient failure (figures for the tests and docs)
        self._count_lock = threading.Lock()
        self._rng = random.Random()
        self._fs: Any = None  # an fsspec filesystem for other URLs (fsspec is untyped)
        self.root = self.url  # the store's path on that filesystem, or its local folder
        self._local: Path | None = None
        self._http: urllib.parse.SplitResult | None = None
        self.pool: HTTPPool | None = None  # an http(s) store's connections
        if url.startswith(("http://", "https://")):
            self._http = urllib.parse.urlsplit(self.url)
            if not self._http.hostname:
                raise InvalidInputError(f"{url}: no host in the URL")
            try:
                self._http.port  # noqa: B018 - parsed now: a bad port is the caller's error, not the network's
            except ValueError as exc:
                raise InvalidInputError(f"{url}: {exc}") from None
            self.pool = HTTPPool(self._http, self.timeout, connections)
        elif "://" in url and not url.startswith("file://"):
            try:
                import fsspec
            except ImportError:
                raise MissingDependencyError(f"{url}: remote stores need fsspec; pip install haarvol[io]") from None
            try:
                self._fs, self.root = fsspec.core.url_to_fs(self.url)
            except ImportError as exc:  # fsspec knows the protocol; its backend (s3fs, gcsfs...) is missing
                extra = "; pip install haarvol[s3]" if url.startswith(("s3://", "s3a://")) else ""
                raise MissingDependencyError(f"{url}: {exc}{extra}") from None
            except ValueError as exc:  # "Protocol not known"
                raise InvalidInputError(f"{url}: not a store location fsspec knows: {exc}") from None
        else:
            self.root = self.url.removeprefix("file://")
            self._local = Path(self.root)

    @property
    def local(self) -> bool:
        """Whether the store is a local folder (reads there are cheap to run side by side)."""
        return self._local is not None

    @property
    def concurrency(self) -> int | None:
        """Fetches worth running at once: an HTTP store's ``connections``, 1 for another
        remote store (fsspec), None for a folder (bounded by the cores, not the store)."""
        if self.pool is not None:
            return self.pool.size
        return None if self._local is not None else 1

    def close(self) -> None:
        """Close an HTTP store's idle connections (a later fetch opens new ones)."""
        if self.pool is not None:
            self.pool.close()

    def get(self, key: str) -> bytes | None:
        """The bytes of ``key``, or ``None`` if the store has no such key."""
        found = self.get_checked(key, lambda raw: None)
        return None if found is None else found[0]

    def get_checked(self, key: str, check: Callable[[bytes], T]) -> tuple[bytes, T] | None:
        """``(raw, check(raw))`` for ``key``, or ``None`` if missing. A remote body that
        ``check`` rejects with a :class:`FormatError` (a chunk damaged in transit) is
        fetched again within the retry budget before the error is raised."""
        if self._local is not None:
            try:
                raw = (self._local / key).read_bytes()
            except FileNotFoundError:
                return None
            except OSError as exc:
                raise FormatError(f"{self.url}/{key}: cannot read ({exc.strerror})") from exc
            return raw, check(raw)
        where = f"{self.url}/{key}"
        last: BaseException | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self._pause(attempt)
            try:
                body = self._fetch(key)
            except _Transient as exc:
                last = exc.__cause__ or exc
                continue
            if body is None:
                return None
            try:
                return body, check(body)
            except FormatError as exc:
                last = exc
        if isinstance(last, FormatError):  # the same damage on every fetch: the stored bytes are bad
            raise FormatError(f"{last} (fetched {self.retries + 1} times)") from None
        raise NetworkError(f"{where}: cannot fetch after {self.retries + 1} attempts: "
                           f"{type(last).__name__}: {last}") from last

    def _pause(self, attempt: int) -> None:
        with self._count_lock:
            self.retried += 1
            delay = self._rng.uniform(0, min(2.0, self.backoff * 2 ** (attempt - 1)))
        time.sleep(delay)

    def _fetch(self, key: str) -> bytes | None:
        """One try; :class:`_Transient` for a failure worth retrying."""
        if self._http is not None:
            return self._fetch_http(key)
        try:
            data: bytes = self._fs.cat_file(f"{self.root}/{key}")  # fsspec is untyped
        except FileNotFoundError:
            return None
        except Exception as exc:  # aiohttp, botocore, socket errors: retried, then one clear error
            raise _Transient() from exc
        return data

    def _fetch_http(self, key: str) -> bytes | None:
        pool, parts = self.pool, self._http
        assert pool is not None and parts is not None  # an http(s) store
        path = urllib.parse.quote(f"{parts.path}/{key}")
        deadline = time.monotonic() + 4 * self.timeout  # a server trickling bytes must not hold a read forever
        with pool.connection() as held:
            try:
                try:
                    response = _ask(held.connection, path)
                except _STALE:
                    if not held.reused:
                        raise
                    # a kept-alive connection the server closed meanwhile (its idle timeout): not a
                    # failure of this fetch; asked again at once on a new connection
                    held.renew()
                    response = _ask(held.connection, path)
                if response.status == 404:
                    return None
                if response.status >= 500:
                    raise _Transient() from NetworkError(f"HTTP {response.status} {response.reason}")
                if response.status != 200:
                    raise _Refused(f"{self.url}/{key}: HTTP {response.status} {response.reason}")
                declared = response.getheader("Content-Length")
                body = bytearray()
                while True:
                    if time.monotonic() > deadline:
                        raise _Transient() from TimeoutError(f"body not received within {4 * self.timeout:g} s")
                    piece = response.read1(1 << 16)
                    if not piece:
                        break
                    body += piece
                if declared is not None and (not declared.strip().isdigit() or int(declared) != len(body)):
                    raise _Transient() from NetworkError(f"body of {len(body)} bytes, Content-Length {declared!r}")
                response.close()  # read1 leaves a response of known length open at its end
                held.keep = True  # the whole body read: the connection can carry the next request
                return bytes(body)
            except _Refused as exc:  # a NetworkError, hence an OSError: not to be retried as one
                raise NetworkError(str(exc)) from None
            except (OSError, http.client.HTTPException) as exc:  # refused, reset, timed out, truncated, malformed
                raise _Transient() from exc

    def tail(self, key: str, length: int) -> tuple[int, bytes] | None:
        """The size of ``key`` and its last ``length`` bytes (all of it if shorter), or None
        if missing: a stat and one positioned read of a file, a size query and a ranged read
        of an object (the encoder's seal reads every chunk's checksum trailer so)."""
        self._refuse_http("seal")
        if self._fs is not None:
            try:
                size = int(self._fs.size(self.path(key)))
                data: bytes = self._fs.cat_file(self.path(key), start=max(0, size - length))
            except FileNotFoundError:
                return None
            return size, data
        try:
            fd = os.open(self.path(key), os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            size = os.fstat(fd).st_size
            return size, os.pread(fd, length, max(0, size - length))
        finally:
            os.close(fd)

    def path(self, key: str = "") -> str:
        return f"{self.root.rstrip('/')}/{key}" if key else self.root

    def exists(self, key: str = "") -> bool:
        self._refuse_http("list")
        return self._fs.exists(self.path(key)) if self._fs is not None else os.path.exists(self.path(key))

    def is_empty(self, key: str = "") -> bool:
        """Whether ``key`` (default the store's location) is a folder with nothing in it (a link to one is not)."""
        self._refuse_http("list")
        if self._fs is not None:
            return bool(self._fs.isdir(self.path(key)) and not self._fs.ls(self.path(key)))
        path = Path(self.path(key))
        return path.is_dir() and not path.is_symlink() and not any(path.iterdir())

    def make_dirs(self, key: str) -> None:
        """Make the folder ``key`` (and those above it) exist; an object store's folders
        exist with their first key, so there it does nothing."""
        self._refuse_http("write")
        if self._fs is None:
            os.makedirs(self.path(key), exist_ok=True)

    @contextmanager
    def replace_tree(self) -> Iterator[str]:
        """A new local folder to build a store in; when the block ends, its files replace
        whatever the location held, so that the new store appears at once. On a
        filesystem the folder is made beside the target and renamed into place (an old
        target is moved aside first, then deleted; temporaries a killed run left beside
        it are deleted first). An object store has no rename: the old keys are deleted,
        then the folder's files uploaded, the root ``zarr.json`` last."""
        self._refuse_http("write")
        if self._fs is not None:
            if self.exists():
                self.remove_tree("")
            with tempfile.TemporaryDirectory(prefix="haarvol-store-") as folder:
                yield folder
                local = sorted(p.relative_to(folder).as_posix() for p in Path(folder).rglob("*") if p.is_file())
                for key in sorted(local, key=lambda k: k == "zarr.json"):  # the root last
                    self._fs.put_file(os.path.join(folder, key), self.path(key))
            return
        target = Path(self.root)
        target.parent.mkdir(parents=True, exist_ok=True)
        for stale in target.parent.glob(f".{target.name}.*.partial"):  # left by a killed creation
            shutil.rmtree(stale, ignore_errors=True)
        temp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
        os.chmod(temp, directory_mode())  # mkdtemp's 0700 is for the temporary only
        yield str(temp)
        old = None
        if os.path.lexists(target):
            old = target.parent / f".{target.name}.{uuid.uuid4().hex}.partial"
            os.rename(target, old)
        os.rename(temp, target)
        if old is not None:
            if old.is_dir() and not old.is_symlink():
                shutil.rmtree(old)
            else:
                old.unlink()

    def put(self, key: str, data: bytes, *, durable: bool = True) -> None:
        """Write ``key`` atomically: a temporary name renamed over it on a filesystem, one
        whole-object PUT on an object store. ``durable=False`` skips the fsync before the
        rename, for a writer that syncs many keys together afterwards (:meth:`sync`)."""
        self._refuse_http("write")
        if self._fs is not None:
            self._fs.pipe_file(self.path(key), data)
            return
        target = Path(self.path(key))
        target.parent.mkdir(parents=True, exist_ok=True)
        if not durable:
            temp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.partial")
            try:
                temp.write_bytes(data)
                os.replace(temp, target)
            except BaseException:
                temp.unlink(missing_ok=True)
                raise
            return
        with atomic_path(target) as temp:  # fsynced before the rename
            temp.write_bytes(data)

    def sync(self, keys: Sequence[str]) -> None:
        """Flush written files to the disk (a filesystem's page cache would lose them
        in a power cut after the journal said they were there); object stores need not."""
        if self._fs is None and keys:
            # in parallel: the filesystem's journal commits concurrent fsyncs together
            # (7 files: 4 ms instead of 30 ms on ext4 here)
            with ThreadPoolExecutor(min(16, len(keys))) as pool:
                list(pool.map(_fsync, [self.path(key) for key in keys]))

    def sync_under(self, prefixes: Sequence[str]) -> None:
        """:meth:`sync` every file under each of ``prefixes``."""
        if self._fs is None:
            folders = [Path(self.path(prefix)) for prefix in prefixes]
            self.sync([str(p.relative_to(self.root)) for folder in folders if folder.is_dir()
                       for p in folder.rglob("*") if p.is_file()])

    def remove(self, keys: Sequence[str]) -> None:
        self._refuse_http("delete from")
        for key in keys:
            try:
                if self._fs is not None:
                    self._fs.rm_file(self.path(key))
                else:
                    os.unlink(self.path(key))
            except FileNotFoundError:
                pass

    def remove_tree(self, key: str) -> None:
        self._refuse_http("delete from")
        if self._fs is not None:
            if self._fs.exists(self.path(key)):
                self._fs.rm(self.path(key), recursive=True)
        else:
            shutil.rmtree(self.path(key), ignore_errors=True)

    def remove_partials(self) -> int:
        """Delete the temporaries a killed write left (zarr's and ours: ``*.partial``)."""
        if self._fs is not None:
            return 0
        stale = [p for p in Path(self.root).rglob("*.partial") if p.is_file()]
        for p in stale:
            p.unlink()
        return len(stale)

    def stored_bytes(self, prefix: str) -> int:
        """Bytes of the chunk files under ``prefix`` (array metadata left out)."""
        if self._fs is not None:
            if not self._fs.exists(self.path(prefix)):
                return 0
            sizes = self._fs.du(self.path(prefix), total=False)
            return sum(int(n) for name, n in sizes.items() if not name.endswith("/zarr.json"))
        root = Path(self.path(prefix))
        return sum(f.stat().st_size for f in root.rglob("*") if f.is_file() and f.name != "zarr.json")


    def _refuse_http(self, action: str) -> None:
        if self._http is not None:
            raise InvalidInputError(f"{self.url}: cannot {action} a store over HTTP (read-only); use a folder or "
                                    "an fsspec URL such as s3://")

    def __repr__(self) -> str:
        return f"ByteStore({self.url!r})"


# what a reused connection raises when the server closed it while it was idle
_STALE = (http.client.RemoteDisconnected, ConnectionResetError, ConnectionAbortedError, BrokenPipeError)


def _ask(connection: http.client.HTTPConnection, path: str) -> http.client.HTTPResponse:
    connection.request("GET", path, headers={"Accept-Encoding": "identity"})
    return connection.getresponse()


class _Held:
    """A connection lent by :class:`HTTPPool`: ``reused`` if it carried an earlier request;
    ``keep`` set once its answer was read whole, so that it goes back to the pool."""

    def __init__(self, pool: HTTPPool, connection: http.client.HTTPConnection, reused: bool) -> None:
        self._pool, self.connection, self.reused, self.keep = pool, connection, reused, False

    def renew(self) -> None:
        """Replace the connection with a new one (the old one is closed)."""
        self.connection.close()
        self.connection, self.reused = self._pool.connect(), False


class HTTPPool:
    """Persistent connections to one HTTP(S) server: at most ``size`` requests in flight,
    each on a connection of its own; a connection whose answer was read whole goes back for
    the next request, any other is closed. Counts what the tests and the benchmark report:
    connections opened, requests made, the most in flight at once."""

    def __init__(self, parts: urllib.parse.SplitResult, timeout: float, size: int) -> None:
        self.size = size
        self._parts, self._timeout = parts, timeout
        self._slots = threading.BoundedSemaphore(size)
        self._lock = threading.Lock()
        self._idle: list[http.client.HTTPConnection] = []
        self.opened = self.requests = self.in_flight = self.peak_in_flight = 0

    def connect(self) -> http.client.HTTPConnection:
        """A new connection (not yet connected: it connects on its first request)."""
        kind = http.client.HTTPSConnection if self._parts.scheme == "https" else http.client.HTTPConnection
        assert self._parts.hostname is not None  # ByteStore checked the host
        with self._lock:
            self.opened += 1
        return kind(self._parts.hostname, self._parts.port, timeout=self._timeout)

    @contextmanager
    def connection(self) -> Iterator[_Held]:
        """A connection for one request, waiting while ``size`` are in flight."""
        with self._slots:
            with self._lock:
                idle = self._idle.pop() if self._idle else None
                self.requests += 1
                self.in_flight += 1
                self.peak_in_flight = max(self.peak_in_flight, self.in_flight)
            held = _Held(self, self.connect() if idle is None else idle, idle is not None)
            try:
                yield held
            finally:
                with self._lock:
                    self.in_flight -= 1
                    if held.keep:
                        self._idle.append(held.connection)
                if not held.keep:
                    held.connection.close()

    def close(self) -> None:
        """Close the idle connections."""
        with self._lock:
            idle, self._idle = self._idle, []
        for connection in idle:
            connection.close()


class _Transient(Exception):
    """One fetch failed in a way worth retrying; the cause is in ``__cause__``."""


class _Refused(Exception):
    """The server answered with an error that retrying will not change (403, 416, ...)."""


def open_byte_store(url: str | Path, *, retries: int = 3, timeout: float = 10.0,
                    connections: int = HTTP_CONNECTIONS) -> ByteStore:
    return ByteStore(str(url), retries=retries, timeout=timeout, connections=connections)


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def is_store(source: str) -> bool:
    """A URL (``http(s)://``, ``s3://``...) or a folder with a ``zarr.json``: a store;
    anything else is a volume file to encode first, and so are a name with one of
    :data:`VOLUME_URL_PREFIXES` and an OME-Zarr 0.5 image (:func:`is_ome_zarr_group`)."""
    text = str(source)
    if text.startswith(VOLUME_URL_PREFIXES):
        return False
    if "://" in text and not text.startswith("file://"):
        return True
    folder = Path(text.removeprefix("file://"))
    return (folder / "zarr.json").is_file() and not is_ome_zarr_group(folder)


def is_ome_zarr_group(folder: Path) -> bool:
    """Whether ``folder``'s ``zarr.json`` is readable JSON with ``attributes.ome`` (OME-Zarr
    0.5); a store's, even a damaged one's, is not."""
    try:
        document = json.loads((folder / "zarr.json").read_bytes())
    except (OSError, ValueError):
        return False
    attributes = document.get("attributes") if isinstance(document, dict) else None
    return isinstance(attributes, dict) and "ome" in attributes

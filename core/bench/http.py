"""Section 11: full resolution over HTTP: ``haarvol.open(url).read(0)`` against zarr-python
reading the same CT-like int16 volume as a plain Zarr v3 array (zarr's default codec,
128³ chunks), both from ``haarvol serve``'s server in a child process, on loopback and
behind one shared 200 Mbit/s token bucket; with the bytes on the wire, the requests and
each link's ceiling."""

from __future__ import annotations

import functools
import gc
import json
import math
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.outofcore import write_ct_int16
from haarvol.bench.report import CEILING, Context, Section, Table, fmt
from haarvol.codecs.base import Codec
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CoefCodec
from haarvol.store.bytes import HTTP_CONNECTIONS, ByteStore
from haarvol.store.serve import StoreRequestHandler, make_server, server_url

__all__ = ["run", "TokenBucket", "LINK_MBIT", "STATS_PATH"]

LINK_MBIT = 200.0        # the real link of the thesis' case: one bucket every response of the server shares
STATS_PATH = "/.bench-stats"   # answered by the bench's server: what it sent since the last ask, then reset
REPEAT = 3
PIECE = 1 << 16          # bytes per paced write
NOISE = 0.05             # a time ratio this close to 1 is no difference on a shared machine
LOOPBACK, LINK = "loopback", f"{LINK_MBIT:g} Mbit/s token bucket"
TARGETS = {LOOPBACK: 1.0, LINK: 0.8}   # issue 16, goal 4: haarvol's time over zarr-python's, at most
HAARVOL = "haarvol, default store"
SERIAL = "haarvol, default store, one request at a time"
ZARR = "zarr-python"
ZSTD5 = "haarvol, Blosc zstd level 5"
COEF = "haarvol, haarvol-coef (`--codec coef`)"


class TokenBucket:
    """Bytes per second shared by every response of a server: a write of ``n`` bytes waits
    until the bucket has them (at most ``burst`` bytes ahead of the rate)."""

    def __init__(self, rate: float, burst: int = PIECE) -> None:
        self.rate, self.burst = rate, burst
        self._lock = threading.Lock()
        self._clock = 0.0   # when the bytes taken so far are paid for

    def take(self, n: int) -> None:
        with self._lock:
            now = time.monotonic()
            self._clock = max(self._clock, now - self.burst / self.rate) + n / self.rate
            wait = self._clock - now
        if wait > 0:
            time.sleep(wait)


class _CountingHandler(StoreRequestHandler):
    """``haarvol serve``'s handler, counting requests and body bytes (and pacing the bodies
    through the server's bucket, if it has one); ``GET /.bench-stats`` answers the counts."""

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        server: Any = self.server
        if self.path == STATS_PATH:
            with server.lock:
                body = json.dumps(server.counts).encode()
                server.counts = {"requests": 0, "bytes": 0, "paths": []}
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        with server.lock:
            server.counts["requests"] += 1
            server.counts["paths"].append(self.path)
        super().do_GET()

    def copyfile(self, source: Any, outputfile: Any) -> None:
        server: Any = self.server
        bucket: TokenBucket | None = server.bucket
        while True:
            piece = source.read(PIECE)
            if not piece:
                return
            if bucket is not None:
                bucket.take(len(piece))
            outputfile.write(piece)
            with server.lock:
                server.counts["bytes"] += len(piece)


def serve(mbit: float, folders: list[str]) -> None:
    """The child process: serve each of ``folders`` on a port of its own (``mbit`` > 0: all
    through one bucket of that many Mbit/s, as one link), print their URLs, one a line,
    and stop when stdin closes."""
    bucket = TokenBucket(mbit * 1e6 / 8) if mbit > 0 else None
    servers: list[Any] = []
    for folder in folders:
        server: Any = make_server(folder)
        server.RequestHandlerClass = functools.partial(_CountingHandler, directory=str(Path(folder).resolve()))
        server.lock = threading.Lock()
        server.counts = {"requests": 0, "bytes": 0, "paths": []}
        server.bucket = bucket
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        print(server_url(server), flush=True)
    sys.stdin.read()   # until the parent closes it (or dies)
    for server in servers:
        server.shutdown()
        server.server_close()


@contextmanager
def served(folders: list[Path], mbit: float) -> Iterator[list[str]]:
    """A child process serving ``folders`` over one link of ``mbit`` (0: loopback as it is); their base URLs."""
    child = subprocess.Popen([sys.executable, "-m", __name__, "--serve", str(mbit), *map(str, folders)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdin is not None
        urls = [child.stdout.readline().strip() for _ in folders]
        if not all(url.startswith("http://") for url in urls):
            raise RuntimeError(f"the bench's servers of {folders} did not start (exit {child.poll()})")
        yield urls
    finally:
        if child.stdin is not None:
            child.stdin.close()
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def wire(url: str) -> tuple[int, int, list[str]]:
    """Requests, body bytes and paths the server sent since the last call (then reset)."""
    client = ByteStore(url)
    raw = client.get(STATS_PATH.lstrip("/"))
    client.close()
    assert raw is not None
    counts = json.loads(raw)
    return int(counts["requests"]), int(counts["bytes"]), list(counts["paths"])


@dataclass
class Timed:
    seconds: float      # the best of REPEAT, from open to the whole volume in hand
    preview: float | None   # haarvol: from open to the coarsest level, in that best run
    requests: int
    wire_bytes: int
    paths: list[str]


def _haarvol_read(serial: bool) -> Reader:
    def read(url: str) -> tuple[NDArray[Any], float | None]:
        import haarvol

        t0 = time.perf_counter()
        store = haarvol.open(url)
        if serial:
            store.reader.fetch_threads = 1
        preview = None
        data: NDArray[Any] | None = None
        for result in store.refine(store.request(0)):
            if preview is None:
                preview = time.perf_counter() - t0
            data = result.data
        assert data is not None
        store.bytes.close()
        return data, preview
    return read


def _zarr_read(url: str) -> tuple[NDArray[Any], float | None]:
    import zarr

    return np.asarray(zarr.open_array(url + "/", mode="r")[:]), None


Reader = Callable[[str], tuple[NDArray[Any], float | None]]


def measure(rows: list[tuple[str, str, Reader]], source: NDArray[Any], repeat: int) -> dict[str, Timed]:
    """For each ``(label, url, read)``: one untimed read, checked against the source, whose
    requests and bytes the server counts; then ``repeat`` rounds of one timed read of each
    row in turn (so that the machine's other load falls on all rows alike), the best kept."""
    found: dict[str, Timed] = {}
    for label, url, read in rows:
        wire(url)
        data, _ = read(url)
        if data.dtype != source.dtype or not np.array_equal(data, source):
            raise AssertionError(f"{label} at {url}: the volume read differs from the source")
        del data
        requests, sent, paths = wire(url)
        found[label] = Timed(math.inf, None, requests, sent, paths)
    for _ in range(repeat):
        for label, url, read in rows:
            gc.collect()
            t0 = time.perf_counter()
            _, first = read(url)
            seconds = time.perf_counter() - t0
            if seconds < found[label].seconds:
                found[label].seconds, found[label].preview = seconds, first
    return found


def replay(url: str, paths: list[str], repeat: int) -> float:
    """The loopback ceiling: the same fetches, ``HTTP_CONNECTIONS`` at once over
    haarvol's keep-alive pool, bodies dropped undecoded; the best of ``repeat``."""
    keys = [path.lstrip("/") for path in paths]
    best = math.inf
    with ThreadPoolExecutor(HTTP_CONNECTIONS) as pool:
        for _ in range(repeat):
            client = ByteStore(url)
            t0 = time.perf_counter()
            list(pool.map(client.get, keys))
            best = min(best, time.perf_counter() - t0)
            client.close()
    return best


def folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file())


def run(ctx: Context) -> Section:
    import zarr

    import haarvol

    section = Section("11. Full resolution over HTTP")
    edge = 192 if ctx.quick else 512
    ctx.log(f"[11] CT-like {edge}³ int16 over HTTP")
    source_path = ctx.work / f"http-ct{edge}.npy"
    write_ct_int16(source_path, edge)
    source = np.load(source_path)
    stores: list[tuple[str, Path, Reader]] = []
    codecs: list[tuple[str, Codec]] = [(HAARVOL, StoreCodec()), (ZSTD5, StoreCodec(clevel=5)), (COEF, CoefCodec())]
    for label, codec in codecs:
        folder = ctx.work / f"http-{len(stores)}.zarr"
        haarvol.encode(str(source_path), folder, codec=codec)
        stores.append((label, folder, _haarvol_read(False)))
        if label == HAARVOL:
            stores.append((SERIAL, folder, _haarvol_read(True)))
    plain = ctx.work / "http-zarr-python.zarr"
    array = zarr.create_array(store=str(plain), shape=source.shape, dtype=source.dtype, chunks=(128, 128, 128))
    array[:] = source
    compressors = ", ".join(type(c).__name__ + (f"(level={c.level})" if hasattr(c, "level") else "")
                            for c in array.compressors)
    zarr_label = ZARR
    stores.insert(0, (zarr_label, plain, _zarr_read))
    links = [(LOOPBACK, 0.0), (LINK, LINK_MBIT)]
    section.text(
        f"A CT-like {edge}³ int16 volume (`haarvol.bench.outofcore.write_ct_int16`: the phantom plus Gaussian "
        f"noise of 10 HU, {source.nbytes / 1e6:.0f} MB) read whole at full resolution over HTTP by a fresh reader "
        "each time: `haarvol.open(url)` refined to level 0, and zarr-python's "
        f"({zarr.__version__}) `zarr.open_array(url)[:]` of the same voxels written as a plain Zarr v3 array with "
        f"zarr's default codec ({compressors}) and 128³ chunks. Every store is served by `haarvol serve`'s server "
        "(`haarvol.store.serve.make_server`: keep-alive, Range, 32 workers) in a child process, its handler "
        "counting requests and body bytes; on the second link its bodies are written 64 KiB at a time through one "
        f"token bucket of {LINK_MBIT:g} Mbit/s that every response shares. For each row one untimed read, checked "
        f"equal to the source and counted on the server; then {REPEAT} rounds of one read of every row in turn, "
        "the best of each row kept. *preview s*: haarvol's coarsest level in hand. *ceiling s*: on loopback, the "
        f"same requests replayed {HTTP_CONNECTIONS} at a time over haarvol's keep-alive pool with the bodies "
        f"dropped undecoded; on the bucket, the bytes on the wire at {LINK_MBIT:g} Mbit/s. *÷ ceiling* is the "
        f"ceiling's time over the row's. haarvol fetches {HTTP_CONNECTIONS} chunks at once over as many persistent "
        "connections (`haarvol.store.bytes.HTTP_CONNECTIONS`), and the finer levels' chunks by rows while the "
        "inverse cycles reconstruct the rows above them; *one request at a time* is the same store with "
        "`reader.fetch_threads = 1`.",
        "")
    figures: dict[str, dict[str, Timed]] = {}
    for link, mbit in links:
        ctx.log(f"[11] {link}")
        table = Table(["reader", "store MB", "seconds", "preview s", "MB on the wire", "requests", "ceiling s",
                       CEILING])
        figures[link] = {}
        with served([folder for _, folder, _ in stores], mbit) as urls:
            timed_rows = measure([(label, url, read) for (label, _, read), url in zip(stores, urls)], source, REPEAT)
            for (label, folder, _), url in zip(stores, urls):
                timed = figures[link][label] = timed_rows[label]
                ceiling = replay(url, timed.paths, REPEAT) if mbit == 0 else timed.wire_bytes * 8 / (mbit * 1e6)
                bound = f"{ceiling / timed.seconds:.3g}× " + ("the fetches alone" if mbit == 0 else "the link")
                table.add(label, folder_bytes(folder) / 1e6, timed.seconds, timed.preview, timed.wire_bytes / 1e6,
                          timed.requests, ceiling, bound)
        table.ratio("seconds", zarr_label)
        table.ratio("MB on the wire", zarr_label)
        section.table(f"CT-like {edge}³ int16, full resolution, {link}", table)
    section.text("**Findings (computed from this run's figures)**", "", *_findings(figures, zarr_label), "")
    del source
    shutil.rmtree(ctx.work / "http-zarr-python.zarr", ignore_errors=True)
    return section


def _findings(figures: dict[str, dict[str, Timed]], zarr_label: str) -> list[str]:
    """What the tables say, in words: haarvol against zarr-python on each link, what the
    concurrency gained, and whether a smaller store (a higher zstd level, haarvol-coef)
    pays for its slower decoding end to end."""
    lines = []
    for link, rows in figures.items():
        base, default = rows[zarr_label].seconds, rows[HAARVOL]
        ratio, wire_ratio = default.seconds / base, default.wire_bytes / rows[zarr_label].wire_bytes
        target = TARGETS[link]
        lines.append(f"- {link}: the default store takes {fmt(ratio)}× zarr-python's time "
                     f"({'faster' if ratio < 1 else 'slower'}) for {fmt(wire_ratio)}× its bytes (the target, at "
                     f"most {fmt(target)}×, is {'met' if ratio <= target else 'not met'}); one request at a time "
                     f"takes {fmt(rows[SERIAL].seconds / default.seconds)}× the concurrent read's time.")
        for label in (ZSTD5, COEF):
            other = rows[label]
            smaller = 1 - other.wire_bytes / default.wire_bytes
            time_ratio = other.seconds / default.seconds
            verdict = ("it pays here" if time_ratio < 1 - NOISE else "it does not pay here" if time_ratio > 1 + NOISE
                       else f"no difference here beyond the run's noise (±{100 * NOISE:g}%)")
            lines.append(f"  - {label}: {fmt(100 * abs(smaller))}% {'fewer' if smaller >= 0 else 'more'} bytes than "
                         f"the default store, {fmt(time_ratio)}× its time: {verdict}.")
    return lines


if __name__ == "__main__":
    if len(sys.argv) > 3 and sys.argv[1] == "--serve":
        serve(float(sys.argv[2]), sys.argv[3:])
    else:
        raise SystemExit("usage: python -m haarvol.bench.http --serve MBIT FOLDER...")

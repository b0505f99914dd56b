"""Section 12: the OME-Zarr view over HTTP (``haarvol serve``'s ``/ngff/``, :mod:`haarvol.ngff`):
the time from a fresh connection to the first chunk of each level (the group's ``zarr.json``, the
level's, then its centre chunk: what a viewer fetches before it draws), with the view's cache cold
(a server just started: the store is opened and the chunk computed) and warm (the same requests
again), against the same level of an ngff-zarr pyramid of the same voxels, written once as static
files (``ngff_zarr.to_ngff_zarr``, 64³ chunks like the view's) and served by the same server."""

from __future__ import annotations

import functools
import http.client
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from haarvol.bench.report import Context, Section, Table
from haarvol.ngff.view import CHUNK
from haarvol.store.serve import serve_in_thread

__all__ = ["run"]

REPEAT = 3
PYRAMID = "ngff-zarr pyramid, static files"
COLD = "haarvol view, cold cache"
WARM = "haarvol view, warm cache"


def _pyramid(store: Path, folder: Path) -> Path:
    """An ngff-zarr pyramid of the store's levels (the view read back, 64³ chunks), written by ngff-zarr."""
    import ngff_zarr

    import haarvol

    multiscales = ngff_zarr.from_ngff_zarr(haarvol.open(str(store)).ngff())
    for image in multiscales.images:
        data: Any = image.data  # a dask array (untyped)
        image.data = data.rechunk(CHUNK)
    ngff_zarr.to_ngff_zarr(str(folder), multiscales, version="0.5")
    return folder


def _get(connection: http.client.HTTPConnection, target: str) -> bytes:
    connection.request("GET", target)
    response = connection.getresponse()
    body = response.read()
    if response.status != 200:
        raise RuntimeError(f"GET {target}: HTTP {response.status}")
    return body


def _first_chunk(base: str, prefix: str, level: int) -> tuple[float, str]:
    """Seconds from a new connection to the centre chunk of ``level`` (three GETs), and its key."""
    host, port = base.removeprefix("http://").rsplit(":", 1)
    t0 = time.perf_counter()
    connection = http.client.HTTPConnection(host, int(port), timeout=600)
    try:
        _get(connection, f"{prefix}/zarr.json")
        array = json.loads(_get(connection, f"{prefix}/{level}/zarr.json"))
        chunk = array["chunk_grid"]["configuration"]["chunk_shape"]
        index = [n // 2 // c for n, c in zip(array["shape"], chunk)]
        key = f"{level}/c/" + "/".join(map(str, index))
        _get(connection, f"{prefix}/{key}")
    finally:
        connection.close()
    return time.perf_counter() - t0, key


def _best(measure: Callable[[], float]) -> float:
    return min(measure() for _ in range(REPEAT))


def _timed(prefix: str, level: int, repeat: int = REPEAT) -> Callable[[str], float]:
    """For a server's base URL: the best of ``repeat`` times to the first chunk of ``level`` under ``prefix``."""
    def measure(base: str) -> float:
        return min(_first_chunk(base, prefix, level)[0] for _ in range(repeat))
    return measure


def _warm(level: int, base: str) -> tuple[float, str]:
    """The best time to the first chunk of ``level`` once the view's cache holds it, and its key."""
    key = _first_chunk(base, "/ngff", level)[1]  # fills the cache
    return _timed("/ngff", level)(base), key


def _served(folder: Path, measure: Callable[[str], Any]) -> Any:
    server, base = serve_in_thread(folder)
    try:
        return measure(base)
    finally:
        server.shutdown()
        server.server_close()


def _same_chunk(store: Path, pyramid: Path, level: int, key: str) -> bool:
    """Whether the view's chunk ``key`` and the pyramid's hold the same voxels (zarr-python decodes both)."""
    import zarr

    import haarvol

    index = [int(i) for i in key.split("/")[2:]]
    view = zarr.open_array(haarvol.open(str(store)).ngff(), path=str(level), mode="r")
    static = zarr.open_array(str(pyramid), path=str(level), mode="r")
    box = tuple(slice(i * c, (i + 1) * c) for i, c in zip(index, view.chunks))
    return bool(static.chunks == view.chunks and np.array_equal(np.asarray(view[box]), np.asarray(static[box])))


def run(ctx: Context) -> Section:
    section = Section("12. The OME-Zarr view over HTTP")
    section.text(
        "Time to the first chunk of each level: from a new connection to the centre chunk of the level in hand "
        "(GET of the group's `zarr.json`, the level's `zarr.json` and the chunk), the best of "
        f"{REPEAT}, on loopback, client and server in one process. *Cold*: a server just started for that "
        "request (the view opens the store, then reads the store chunks that box needs and undoes the cycles "
        "down to the level); *warm*: the same requests again on that server (the encoded chunk from the view's "
        "cache). The pyramid is the same voxels written once by `ngff_zarr.to_ngff_zarr` (OME-Zarr 0.5, "
        f"{CHUNK}³ chunks, its default codec) and served as files by the same server (the OS page cache warm).",
        "")
    for volume in ctx.volumes:
        store = ctx.store(volume)
        import haarvol

        levels = haarvol.open(str(store)).levels
        pyramid = _pyramid(store, ctx.work / f"{volume.slug}-pyramid.ome.zarr")
        columns = [f"level {k} ms" for k in range(levels + 1)]
        table = Table(["reader", *columns])
        static, cold, warm, exact = [], [], [], []
        for level in range(levels + 1):
            static.append(1e3 * _served(pyramid, _timed("", level)))
            # one request per server started: each is the first, its cache cold
            cold.append(1e3 * _best(functools.partial(_served, store, _timed("/ngff", level, 1))))
            seconds, key = _served(store, functools.partial(_warm, level))
            warm.append(1e3 * seconds)
            exact.append(_same_chunk(store, pyramid, level, key))
        table.add(PYRAMID, *static)
        table.add(COLD, *cold)
        table.add(WARM, *warm)
        for column in columns:
            table.ratio(column, PYRAMID)
        note = ("The view's and the pyramid's centre chunks hold the same voxels at every level."
                if all(exact) else f"NOT EXACT: the view's centre chunk differs from the pyramid's at levels "
                                   f"{[k for k, same in enumerate(exact) if not same]}.")
        section.table(f"{volume.name}: time to the first chunk", table, note)
        ctx.log(f"ngff view {volume.name}: cold {[round(v) for v in cold]} ms, warm {[round(v, 1) for v in warm]} ms, "
                f"pyramid {[round(v, 1) for v in static]} ms")
    return section

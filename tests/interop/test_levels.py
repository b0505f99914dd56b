"""A store's levels as lazy arrays: ``store.level(k)`` and ``store.to_dask(k)``.

Every slice of a level array equals the same slice of ``haarvol.inverse`` of the data's
decomposition at that level (of the store's full read for a lossy store), bit for bit, for
many index forms drawn from a seeded generator: integers (negative too), slices with
positive and negative steps, ``...``, fewer indices than axes. The stores have odd shapes,
channels, the predicting coefficient codec, average mode and a lossy store with exceptions.
A small slice reads one chunk per array and level (the reader's counters, and the requests a
real HTTP server on 127.0.0.1 answered), a strided slice skips the chunks between its samples,
and ``to_dask`` computes the same level, on the threaded scheduler and on a
``dask.distributed`` LocalCluster whose worker process unpickles the array.
"""

from __future__ import annotations

import importlib.util
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.coef import CoefCodec
from haarvol.errors import InvalidInputError, LevelError, MissingDependencyError
from haarvol.store.exceptions import EXCEPTION_CHUNK
from haarvol.stream.levels import LevelArray, level_chunks
from haarvol.transform.plan import subband_keys
from haarvol.volume.phantom import shepp_logan


def _load_http_helpers():
    """The recording store server of the HTTP tests (one implementation of it)."""
    path = Path(__file__).resolve().parents[1] / "remote" / "test_http.py"
    spec = importlib.util.spec_from_file_location("_haarvol_test_http", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class Case:
    """A store and, per level, the reference it must equal."""

    def __init__(self, url: str, references: list[np.ndarray]) -> None:
        self.url = url
        self.references = references


def _encode(folder: Path, data: np.ndarray, **options) -> str:
    np.save(folder / "v.npy", data)
    haarvol.encode(folder / "v.npy", folder / "v.zarr", **options)
    return str(folder / "v.zarr")


def _exact_case(folder: Path, data: np.ndarray, mode: str = "lossless", **options) -> Case:
    url = _encode(folder, data, mode=mode, **options)
    levels = haarvol.open(url).levels
    dec = haarvol.forward(data, levels, mode=mode, channel_axis=-1 if data.ndim == 4 else None)
    return Case(url, [haarvol.inverse(dec, k) for k in range(levels + 1)])


def _lossy_case(folder: Path) -> Case:
    """float32 within 0.5, with NaNs and an infinity; NaNs of odd payloads are stored exactly
    (exceptions, put back at level 0)."""
    rng = np.random.default_rng(3)
    data = (shepp_logan((23, 30, 40)).astype(np.float32) / 7 + rng.normal(0, 0.3, (23, 30, 40))).astype(np.float32)
    data[3, 4, 5] = data[20, 1, 26] = np.nan
    data[11, 29, 0] = np.inf
    data[7, 8, 39] = data[0, 0, 33] = data[22, 29, 38] = np.array([0x7FC0_0001, 0xFFC0_1234, 0x7F80_0003], np.uint32
                                                                  ).view(np.float32)[0]
    url = _encode(folder, data, levels=2, chunk=16, max_error=0.5)
    store = haarvol.open(url)
    assert store.exceptions()[0].size >= 3, "the case must have exceptions at level 0"
    references = [store.read(k) for k in range(store.levels + 1)]  # the full read, tested elsewhere
    finite = np.isfinite(data)
    assert np.array_equal(np.isnan(references[0]), np.isnan(data))
    assert np.abs(references[0][finite] - data[finite]).max() <= 0.5
    return Case(url, references)


def _rgba(shape: tuple[int, int, int]) -> np.ndarray:
    z, y, x = np.mgrid[0 : shape[0], 0 : shape[1], 0 : shape[2]]
    return np.stack([x * 9 % 256, y * 7 % 256, z * 11 % 256, (x + 2 * y + 3 * z) % 251], axis=-1).astype(np.uint8)


CASES = {
    # name: how to build it; every shape odd or uneven along some axis
    "int16-odd": lambda f: _exact_case(f, shepp_logan((70, 37, 45)), levels=3, chunk=16),
    "uint16-coef-predict": lambda f: _exact_case(
        f, (np.random.default_rng(1).integers(0, 4000, (35, 41, 50)) + np.arange(50) * 40).astype(np.uint16),
        levels=3, chunk=16, codec=CoefCodec()),
    "rgba-channels": lambda f: _exact_case(f, _rgba((40, 26, 31)), levels=2, chunk=16),
    "float32-average": lambda f: _exact_case(
        f, np.random.default_rng(2).standard_normal((19, 24, 45)).astype(np.float32), "average", levels=2, chunk=16),
    "float32-lossy": _lossy_case,
}


@pytest.fixture(scope="module", params=list(CASES))
def case(request, tmp_path_factory) -> Case:
    return CASES[request.param](tmp_path_factory.mktemp(request.param))


def random_key(rng: np.random.Generator, shape: tuple[int, ...]):
    """One basic index of ``shape``: per axis an integer, a slice or nothing, maybe ``...``."""
    parts: list = []
    for n in shape:
        kind = rng.integers(0, 10)
        if kind == 0:
            parts.append(int(rng.integers(-n, n)))
        elif kind == 1:
            parts.append(slice(None))
        else:
            start = None if rng.random() < 0.2 else int(rng.integers(-n - 2, n + 2))
            stop = None if rng.random() < 0.2 else int(rng.integers(-n - 2, n + 2))
            step = int(rng.choice([1, 1, 2, 3, 5, 17, -1, -2, -7]))
            parts.append(slice(start, stop, step))
    form = rng.integers(0, 4)
    if form == 1:  # a trailing part left to ...
        at = int(rng.integers(0, len(parts)))
        parts = parts[:at] + [Ellipsis]
    elif form == 2:  # fewer indices than axes
        parts = parts[: int(rng.integers(1, len(parts) + 1))]
    return tuple(parts) if rng.random() < 0.8 or len(parts) != 1 else parts[0]


def assert_same(got: np.ndarray, want: np.ndarray, what: str) -> None:
    got, want = np.asarray(got), np.asarray(want)  # NumPy gives a scalar where every axis is an integer
    assert got.shape == want.shape and got.dtype == want.dtype, (what, got.shape, want.shape, got.dtype, want.dtype)
    bits = f"u{want.dtype.itemsize}"  # bit for bit: NaNs included
    assert np.array_equal(got.reshape(-1).view(bits), want.reshape(-1).view(bits)), what


def test_every_level_and_many_slices_equal_the_reference(case) -> None:
    store = haarvol.open(case.url)
    rng = np.random.default_rng(len(case.url))
    for k, reference in enumerate(case.references):
        level = store.level(k)
        assert isinstance(level, LevelArray)
        assert level.shape == reference.shape and level.dtype == reference.dtype and level.ndim == reference.ndim
        assert len(level) == reference.shape[0] and level.size == reference.size
        assert_same(np.asarray(level), reference, f"level {k} whole")
        fixed = [(0,) * level.ndim, (-1,) * level.ndim, (slice(None, None, -1),), (Ellipsis, 0), (Ellipsis,),
                 (slice(1, -1, 2), Ellipsis, slice(None, None, -3)), (slice(5, 2),)]
        keys = fixed + [random_key(rng, level.shape) for _ in range(25)]
        for key in keys:
            got = level[key]
            assert_same(np.asarray(got), reference[key], f"level {k} key {key!r}")


def test_a_small_slice_reads_one_chunk_per_array_and_level(case) -> None:
    several = 0
    for k in range(len(case.references)):
        store = haarvol.open(case.url)
        level = store.level(k)
        edge = level.chunks
        # a box inside the last chunk of the level's grid along every axis (an edge chunk)
        lo = [max(0, (n - 1) // c * c) for n, c in zip(level.shape[:3], edge)]
        key = tuple(slice(a, min(a + 3, n)) for a, n in zip(lo, level.shape[:3]))
        assert_same(level[key], case.references[k][key], f"level {k} {key}")
        reads = store.reader.stats.chunks_read
        # a lossy store's level 0 puts back its exactly stored voxels, an array read whole
        quantizer = store.meta.quantizer
        exact = -(-quantizer.exceptions // EXCEPTION_CHUNK) if k == 0 and quantizer is not None else 0
        channels = store.channels  # one chunk per channel
        assert reads - exact <= channels * (1 + len(subband_keys(3)) * (store.levels - k)), (k, reads)
        everything = haarvol.open(case.url)
        everything.read(k)
        full = everything.reader.stats.chunks_read
        assert reads <= full
        if any(n > c for n, c in zip(level.shape[:3], edge)):  # the level has several chunks: fewer read
            assert reads < full, (k, reads, full)
            several += 1
    assert several, "the case must have a level of several chunks"


def test_a_strided_slice_skips_the_chunks_between_its_samples(tmp_path) -> None:
    data = shepp_logan((70, 37, 45))
    url = _encode(tmp_path, data, levels=3, chunk=16)
    store = haarvol.open(url)
    level = store.level(0)
    edge = level.chunks[0]
    step = 2 * edge  # samples in chunks 0 and 2 along z: chunk 1 lies between them
    assert level.shape[0] > step
    got = level[::step, 5, ::4]
    assert_same(got, data[::step, 5, ::4], "strided")
    # the level-1 details cover the level-0 chunks one for one: none of z chunk 1 was read
    fine = [key for key in store.reader.stats.keys if key.startswith("levels/1/")]
    assert fine and all(key.split("/c/")[1].split("/")[0] != "1" for key in fine), fine
    assert {key.split("/c/")[1].split("/")[0] for key in fine} == {"0", "2"}


def test_chunk_reads_over_real_http_are_the_reader_s(tmp_path) -> None:
    """The requests a real server answered: a small slice fetches few chunks, each once."""
    http = _load_http_helpers()
    data = shepp_logan((70, 37, 45))
    url = _encode(tmp_path, data, levels=3, chunk=16)
    server, base = http.start_recording(Path(url))
    try:
        store = haarvol.open(base)
        mark = len(server.requests)
        level = store.level(0)
        assert_same(level[40:43, 3:9, -5:], data[40:43, 3:9, -5:], "over HTTP")
        fetched = http.chunk_paths(http.requests_since(server, mark))
        assert len(fetched) == store.reader.stats.chunks_read == len(set(fetched))
        assert len(fetched) <= 1 + 7 * store.levels
        again = len(server.requests)
        assert_same(level[41, 4:8, -4:], data[41, 4:8, -4:], "cached")  # the same chunks: from the cache
        assert http.chunk_paths(http.requests_since(server, again)) == []
    finally:
        http.stop(server)


def test_to_dask_is_chunked_as_the_store_and_computes_each_level(case) -> None:
    store = haarvol.open(case.url)
    for k, reference in enumerate(case.references):
        array = store.to_dask(k)
        edge = level_chunks(store.meta, k)
        assert array.shape == reference.shape and array.dtype == reference.dtype
        assert array.chunks == tuple(tuple(min(c, n - i) for i in range(0, n, c)) for n, c in zip(array.shape, edge))
        assert_same(array.compute(scheduler="threads"), reference, f"dask level {k}")
    k = 0
    sliced = store.to_dask(k)[1:-1, ::3, ::-2]
    assert_same(sliced.compute(scheduler="sync"), case.references[k][1:-1, ::3, ::-2], "dask slice")
    # deterministic names: the same level of the same store is the same dask array
    assert store.to_dask(1).name == haarvol.open(case.url).to_dask(1).name != store.to_dask(0).name


def test_to_dask_on_a_local_cluster(tmp_path) -> None:
    distributed = pytest.importorskip("distributed", reason="needs haarvol[dask]")
    data = _rgba((21, 26, 31))
    url = _encode(tmp_path, data, levels=2, chunk=8)
    dec = haarvol.forward(data, 2, channel_axis=-1)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True, host="127.0.0.1",
                                  dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}
                                  ) as cluster, distributed.Client(cluster) as client:
        for k in (0, 2):
            got = client.compute(haarvol.open(url).to_dask(k)).result()
            assert_same(got, haarvol.inverse(dec, k), f"cluster level {k}")
        assert any(prefix.startswith("haarvol-level") for prefix in cluster.scheduler.task_prefixes), \
            sorted(cluster.scheduler.task_prefixes)


def test_a_level_array_pickles_as_its_store_and_level(tmp_path) -> None:
    data = shepp_logan((20, 27, 34))
    url = _encode(tmp_path, data, levels=2)
    level = haarvol.open(url).level(1)
    again = pickle.loads(pickle.dumps(level))
    assert again is not level and again.store.url == url and again.level == 1
    assert_same(again[2:5, ::-1], level[2:5, ::-1], "unpickled")


def test_bad_indices_and_levels_are_clear_errors(tmp_path) -> None:
    url = _encode(tmp_path, shepp_logan((20, 27, 34)), levels=2)
    store = haarvol.open(url)
    level = store.level(1)
    with pytest.raises(IndexError, match="index 10 is out of bounds for axis 0 of size 10"):
        level[10]
    with pytest.raises(IndexError, match="index -11 is out of bounds"):
        level[-11, 0]
    with pytest.raises(InvalidInputError, match="too many indices"):
        level[0, 0, 0, 0]
    with pytest.raises(InvalidInputError, match="single ellipsis"):
        level[..., 0, ...]
    with pytest.raises(InvalidInputError, match="boolean index"):
        level[True]
    with pytest.raises(InvalidInputError, match="index \\[1, 2\\] of type list"):
        level[[1, 2]]
    with pytest.raises(LevelError, match="level 3 is outside 0..2"):
        store.level(3)
    with pytest.raises(LevelError, match="level -1"):
        store.to_dask(-1)
    assert level[0:0].shape == (0, 14, 17) and store.reader.stats.chunks_read == 0  # nothing read for nothing


def test_to_dask_without_dask_names_the_extra(tmp_path) -> None:
    url = _encode(tmp_path, shepp_logan((20, 27, 34)), levels=2)
    script = ("import sys; sys.modules['dask'] = None; sys.modules['dask.array'] = None\n"
              "import haarvol\n"
              f"store = haarvol.open({url!r})\n"
              "assert store.level(1)[0].shape == (14, 17)\n"
              "try:\n    store.to_dask(1)\n"
              "except haarvol.errors.MissingDependencyError as exc:\n    print('refused:', exc)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "refused:" in done.stdout and "pip install haarvol[dask]" in done.stdout and url in done.stdout
    assert issubclass(MissingDependencyError, ImportError)

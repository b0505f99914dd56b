"""The parallel read path: chunks decoded side by side and inverse slabs split across
threads return, byte for byte, what the serial path (``threads=1``) returns, for every
level, region, dtype, codec and store kind; the C loops (unzigzag, the kernel writing
into its parent) equal their numpy references; and a full read holds little beyond the
chunk cache and its result."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.base import unzigzag, unzigzag_in_place, zigzag, zigzag_as
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CoefCodec
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.vol import create_vol
from haarvol.stream import refine as stream
from haarvol.stream.refine import open_store
from haarvol.transform.haar import compiled_kernel, inverse_cycle_block
from haarvol.transform.plan import plan, subband_keys
from haarvol.volume.phantom import shepp_logan

pytest.importorskip("zarr")

ROIS = [None, ((3, 29), (0, 17), (5, 40)), ((1, 2), (30, 33), (0, 41))]


def _volumes() -> dict[str, tuple[np.ndarray, dict]]:
    rng = np.random.default_rng(7)
    ct = shepp_logan((37, 34, 41), noise_hu=15.0, seed=2)
    floats = rng.normal(0, 40, (37, 34, 41)).astype(np.float32)
    floats.reshape(-1)[:6] = [np.nan, -0.0, np.inf, -np.inf, np.finfo(np.float32).max, np.finfo(np.float32).tiny / 4]
    floats.reshape(-1).view(np.uint32)[6] = 0x7FC0_1234  # a NaN payload: a lossy store's exception
    rgba = np.stack([rng.integers(0, 256, (37, 34, 41)) for _ in range(4)], axis=-1).astype(np.uint8)
    return {
        "u8": (rng.integers(0, 256, ct.shape).astype(np.uint8), {}),
        "i16": (ct, {}),
        "u16": ((ct.astype(np.int32) + 1100).astype(np.uint16), {}),
        "i32": (ct.astype(np.int32) * 40_000, {}),
        "f32": (floats, {}),
        "i16 coef predict": (ct, {"codec": CoefCodec(predict=True)}),
        "i16 coef plain": (ct, {"codec": CoefCodec(predict=False)}),
        "u8 coef predict": (rng.integers(0, 256, ct.shape).astype(np.uint8), {"codec": CoefCodec()}),
        "f32 lossy": (floats, {"max_error": 0.5}),
        "i16 lossy coef": (ct, {"max_error": 3, "codec": CoefCodec()}),
        "rgba": (rgba, {}),
        "rgba coef": (rgba, {"codec": CoefCodec()}),
    }


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, tuple[np.ndarray, str]]:
    tmp = tmp_path_factory.mktemp("fast")
    out = {}
    for name, (data, options) in _volumes().items():
        slug = name.replace(" ", "-")
        if data.ndim == 4:
            source = tmp / f"{slug}.volb"
            with create_vol(source, data.shape) as writer:
                writer.write_box((0, 0, 0), data)
        else:
            source = tmp / f"{slug}.npy"
            np.save(source, data)
        url = str(tmp / f"{slug}.zarr")
        haarvol.encode(source, url, levels=3, chunk=8, **options)  # bricks of 64, several chunks per box
        out[name] = (data, url)
    return out


def _bits(a: np.ndarray) -> tuple[str, tuple[int, ...], bytes]:
    return a.dtype.str, a.shape, np.ascontiguousarray(a).tobytes()


def _refined(url: str, threads: int, level: int, roi, channels=None) -> tuple[list, list[str]]:
    store = open_store(url, threads=threads)
    results = list(store.refine(store.request(level, roi=roi, channels=channels)))
    return [(r.level, r.lo, r.bytes_fetched, r.chunks_read, _bits(r.data)) for r in results], store.reader.stats.keys


@pytest.mark.parametrize("name", list(_volumes()))
def test_parallel_equals_serial_at_every_level_and_region(stores, monkeypatch, name: str) -> None:
    data, url = stores[name]
    for slab in (None, 500):  # the default slabs, and many small ones (each split across threads)
        if slab is not None:
            monkeypatch.setattr(stream, "_SLAB_VOXELS", slab)
        for roi in ROIS:
            for level in (0, 1, 3):
                channels = [3, 1] if data.ndim == 4 and roi is not None else None
                serial = _refined(url, 1, level, roi, channels)
                for threads in (2, 5):
                    assert _refined(url, threads, level, roi, channels) == serial, (name, slab, roi, level, threads)
    exact = open_store(url).read(0)
    if "lossy" not in name:
        assert _bits(exact) == _bits(data)


def test_threads_is_checked(stores) -> None:
    _, url = stores["u8"]
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InvalidInputError, match="threads"):
            open_store(url, threads=bad)


def test_a_step_fetches_at_most_one_chunk_while_others_decode_ahead(stores) -> None:
    data, url = stores["i16"]
    store = open_store(url, threads=4)
    refinement = store.refine(store.request(0))
    stats = store.reader.stats
    while True:
        before = stats.chunks_read
        report = refinement.step()
        assert stats.chunks_read - before <= 1
        if report.done:
            break
    assert _bits(refinement.current.data) == _bits(data)
    assert len(stats.keys) == len(set(stats.keys))


def test_cached_chunks_are_read_only_and_results_are_the_callers(stores) -> None:
    _, url = stores["u8"]
    store = open_store(url, threads=2)
    results = list(store.refine(store.request(0)))
    for r in results:  # a result never aliases the cache: writing into it changes no later read
        assert r.data.flags.writeable
        r.data[...] = 0
    again = list(store.refine(store.request(0)))
    assert store.reader.stats.cache_hits > 0
    assert _bits(again[-1].data) == _bits(open_store(url).read(0))
    assert not any(chunk.flags.writeable for chunk in store.reader._cache.values())


def test_an_early_stop_leaves_the_reader_consistent(stores) -> None:
    data, url = stores["i16 coef predict"]
    store = open_store(url, threads=3, cache_bytes=4000)
    for stop_after in (1, 3, 20):
        abandoned = store.refine(store.request(0))
        for _ in range(stop_after):
            abandoned.step()
        del abandoned
        assert _bits(store.read(0)) == _bits(data)


# --- the C loops against their numpy references ----------------------------------------------


@pytest.mark.parametrize("detail", ["i1", "i2", "i4", "i8"])
def test_c_unzigzag_equals_numpy(detail: str) -> None:
    info = np.iinfo(detail)
    rng = np.random.default_rng(1)
    values = np.concatenate([np.array([0, -1, 1, info.min, info.max, info.min + 1, info.max - 1], detail),
                             rng.integers(info.min, info.max, 5000, dtype=detail, endpoint=True)])
    stored = np.ascontiguousarray(zigzag(values))
    reference = unzigzag(stored, np.dtype(detail))
    assert compiled_kernel() is not None, "the compiled kernel is built in the test environment"
    compiled = unzigzag_in_place(stored.copy(), np.dtype(detail))
    assert compiled.dtype == np.dtype(detail) and compiled.tobytes() == reference.tobytes() == values.tobytes()


def test_numpy_unzigzag_in_place_equals_the_kernel(monkeypatch) -> None:
    values = np.random.default_rng(2).integers(-(2**31), 2**31, 999, dtype=np.int32)
    stored = np.ascontiguousarray(zigzag(values))
    compiled = unzigzag_in_place(stored.copy(), np.dtype(np.int32))
    monkeypatch.setenv("HAARVOL_KERNEL", "numpy")
    assert compiled_kernel() is None
    fallback = unzigzag_in_place(stored.copy(), np.dtype(np.int32))
    assert fallback.tobytes() == compiled.tobytes() == values.tobytes()


@pytest.mark.parametrize("stored", ["u1", "u2", "u4", "u8"])
@pytest.mark.parametrize("detail", ["i1", "i2", "i4", "i8"])
def test_c_zigzag_into_any_width_equals_numpy_zigzag_then_cast(detail: str, stored: str, monkeypatch) -> None:
    """The encoder's one-pass map of details into their stored width: narrowing truncates
    as numpy's cast does, widening zero-extends the mapped value."""
    info = np.iinfo(detail)
    values = np.concatenate([np.array([0, -1, 1, info.min, info.max, info.min + 1, info.max - 1], detail),
                             np.random.default_rng(3).integers(info.min, info.max, 4991, dtype=detail, endpoint=True)])
    values = values.reshape(6, 7, 119)
    reference = np.ascontiguousarray(zigzag(values), stored)
    assert compiled_kernel() is not None, "the compiled kernel is built in the test environment"
    compiled = zigzag_as(values, np.dtype(stored))
    assert compiled.dtype == np.dtype(stored) and compiled.flags.c_contiguous
    assert compiled.tobytes() == reference.tobytes()
    assert zigzag_as(values[:, ::-1], np.dtype(stored)).tobytes() == reference[:, ::-1].tobytes()  # strided: numpy
    monkeypatch.setenv("HAARVOL_KERNEL", "numpy")
    assert zigzag_as(values, np.dtype(stored)).tobytes() == reference.tobytes()


def test_the_kernel_refuses_partial_values() -> None:
    kernel = compiled_kernel()
    assert kernel is not None
    with pytest.raises(ValueError, match="whole values"):
        kernel.unzigzag(np.zeros(3, np.uint8), 2)
    with pytest.raises(ValueError, match="whole values"):
        kernel.unzigzag(np.zeros(4, np.uint8), 3)
    with pytest.raises(ValueError, match="do not fill"):
        kernel.zigzag(np.zeros(3, np.int16), 2, np.zeros(4, np.uint16), 2)


@pytest.mark.parametrize("dtype", ["u1", "i2", "u2", "i4", "f4"])
@pytest.mark.parametrize("parent", [(9, 7, 5), (8, 6, 4), (1, 3, 2)])
def test_inverse_into_its_parent_equals_numpy(dtype: str, parent: tuple[int, int, int]) -> None:
    p = plan((16, 16, 16), 2, np.dtype(dtype))
    rng = np.random.default_rng(3)
    half = tuple((n + 1) // 2 for n in parent)
    approx = rng.integers(-50, 50, half).astype(p.approx_dtype)
    details = {k: rng.integers(-50, 50, tuple(h if c == "a" else n // 2 for h, n, c in zip(half, parent, k)))
               .astype(p.detail_dtype) for k in subband_keys(3)}
    reference = inverse_cycle_block(approx, details, p, parent, backend="numpy")
    for backend in ("numpy", "compiled"):
        into = np.full((parent[0] + 3,) + parent[1:], 7, p.approx_dtype)
        got = inverse_cycle_block(approx, details, p, parent, backend=backend, out=into[1 : 1 + parent[0]])
        assert got.base is into or got is into[1 : 1 + parent[0]] or np.shares_memory(got, into)
        assert into[1 : 1 + parent[0]].tobytes() == reference.tobytes(), backend
        assert (into[0] == 7).all() and (into[1 + parent[0] :] == 7).all()  # nothing written outside
        strided = np.zeros(parent[:2] + (parent[2] + 2,), p.approx_dtype)[..., 1:-1]  # not C-contiguous
        inverse_cycle_block(approx, details, p, parent, backend=backend, out=strided)
        assert strided.tobytes() == reference.tobytes(), backend
    with pytest.raises(InvalidInputError, match="out is"):
        inverse_cycle_block(approx, details, p, parent, out=np.empty(parent, np.float64))


def test_blosc_decodes_into_its_array_as_numcodecs_does() -> None:
    import numcodecs

    codec = StoreCodec()
    for dtype in ("u1", "<i2", "<u4", "<i8", "<f4"):
        chunk = np.random.default_rng(4).integers(0, 200, (5, 6, 7)).astype(dtype)
        body = codec.encode_chunk(chunk)
        got = codec.decode_chunk(body, chunk.shape, np.dtype(dtype), "here")
        reference = np.frombuffer(bytes(numcodecs.Blosc().decode(body)), dtype).reshape(chunk.shape)
        assert got.flags.writeable and got.tobytes() == reference.tobytes() == chunk.tobytes()
    with pytest.raises(FormatError, match=r"here: decoded chunk is 840 bytes, expected 420 \(\[5, 6, 7\] x uint16\)"):
        codec.decode_chunk(body, (5, 6, 7), np.dtype("<u2"), "here")
    with pytest.raises(FormatError, match="here: cannot decompress"):
        codec.decode_chunk(body[:10], (5, 6, 7), np.dtype("<f4"), "here")
    with pytest.raises(FormatError, match="here: cannot decompress"):
        codec.decode_chunk(body[:16] + bytes(len(body) - 16), (5, 6, 7), np.dtype("<f4"), "here")


# --- memory ---------------------------------------------------------------------------------------


def test_a_full_read_holds_little_beyond_the_cache_and_its_result(tmp_path: Path, monkeypatch) -> None:
    """Traced peak of ``read(0)`` above the chunk cache's own peak: the result, the level-1
    approximation and slab temporaries, at most 1.5x the result (the old path assembled
    every subband's box beside the cached chunks and copied each slab into the parent:
    over 3x). Slabs are small against this volume, as they are against a large one."""
    monkeypatch.setattr(stream, "_SLAB_VOXELS", 1 << 15)
    data = shepp_logan((96, 96, 96), noise_hu=10.0, seed=3)
    np.save(tmp_path / "v.npy", data)
    haarvol.encode(tmp_path / "v.npy", tmp_path / "v.zarr", levels=3, chunk=16)  # 3x3x3 chunks per subband
    for threads in (1, 3):
        store = open_store(str(tmp_path / "v.zarr"), threads=threads)
        gc.collect()
        tracemalloc.start()
        try:
            result = store.read(0)
            _, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert _bits(result) == _bits(data)
        extra = peak - store.reader.peak_cached
        assert extra <= 1.5 * result.nbytes, (threads, extra / result.nbytes)

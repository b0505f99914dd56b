"""The encoder's fast paths against what they replace: the compiled error figures against
the numpy ones (bit for bit), the chunk bytes and ``zarr.json`` documents written without
zarr against zarr-python's own, and stores that zarr-python opens and reads back exactly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zarr
from zarr.storage import MemoryStore

import haarvol
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CoefCodec
from haarvol.encoder.bricks import _write_chunk
from haarvol.encoder.skeleton import array_document, group_document
from haarvol.metrics import _figures_kernel, _slab_error_sums, levels_error_sums
from haarvol.store.bytes import open_byte_store
from haarvol.store.meta import StoreMeta
from haarvol.transform.haar import decompose, inverse
from haarvol.transform.plan import plan

pytestmark = pytest.mark.skipif(_figures_kernel() is None, reason="the compiled error figures are not built")


def _approximations(data: np.ndarray, levels: int) -> list[np.ndarray]:
    p = plan(data.shape, levels, data.dtype, allow_excess=True, channel_axis=-1 if data.ndim == 4 else None)
    dec = decompose(data, p)
    return [inverse(dec, level) for level in range(levels + 1)]


@pytest.mark.parametrize("dtype", ["u1", "i1", "u2", "i2"])
@pytest.mark.parametrize("shape", [(37, 50, 23), (16, 16, 16), (21, 9, 40, 3), (1, 1, 1), (70, 65, 33)])
def test_compiled_figures_equal_the_numpy_ones_bit_for_bit(dtype: str, shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(abs(hash((dtype, shape))) % 2**32)
    info = np.iinfo(dtype)
    data = rng.integers(info.min, info.max, shape, endpoint=True).astype(dtype)
    approximations = _approximations(data, 3)
    approximations[1] = rng.integers(-128, 127, approximations[1].shape).astype(np.int8)  # another dtype
    approximations[2] = approximations[2][:, ::-1]  # not contiguous
    compiled = levels_error_sums(data, approximations, range(4))
    numpy = [_slab_error_sums(data, approx, level) for level, approx in enumerate(approximations)]
    assert compiled == numpy
    assert compiled[1].max_abs > 0 and compiled[1].count == data.size


@pytest.mark.parametrize("levels", [[3, 1], [5], [0, 2, 2], [6, 0]])
def test_compiled_figures_of_any_levels_in_any_order_equal_the_numpy_ones(levels: list[int]) -> None:
    """Levels skipped, repeated or out of order, approximations larger than they need be,
    and level 0 given as the reference itself (no error) or as another array."""
    rng = np.random.default_rng(sum(levels) + len(levels))
    data = rng.integers(-32768, 32767, (45, 38, 29, 2), endpoint=True).astype(np.int16)
    approximations = []
    for level in levels:
        covers = [-(-n // (1 << level)) + 1 for n in data.shape[:3]]
        approximations.append(data if level == 0 and len(levels) == 3 else
                              rng.integers(-32768, 32767, (*covers, 2), endpoint=True).astype(np.int16))
    compiled = levels_error_sums(data, approximations, levels)
    assert compiled == [_slab_error_sums(data, a, k) for a, k in zip(approximations, levels)]
    assert all(f.max_abs > 0 for f, a in zip(compiled, approximations) if a is not data)


def test_compiled_figures_of_large_errors_add_slab_sums_in_numpy_order() -> None:
    # squares beyond 2**53: the double sum rounds, so the slab order must be numpy's
    data = (65535 - np.arange(64 * 128 * 128) % 7).astype(np.uint16).reshape(64, 128, 128)
    approx = [np.full((64 >> k, 128 >> k, 128 >> k), -32768, np.int16) for k in range(3)]
    compiled = levels_error_sums(data, approx, range(3))
    assert compiled == [_slab_error_sums(data, a, k) for k, a in enumerate(approx)]
    assert compiled[1].squares > 2.0**53


def test_float_and_wide_data_take_the_numpy_path() -> None:
    data = np.random.default_rng(1).normal(0, 1, (20, 18, 17)).astype(np.float32)
    data[3, 4, 5] = np.nan
    approximations = _approximations(data, 2)
    assert levels_error_sums(data, approximations, range(3)) == [
        _slab_error_sums(data, a, k) for k, a in enumerate(approximations)]


def test_an_approximation_that_does_not_cover_the_reference_is_refused() -> None:
    data = np.zeros((16, 16, 16), np.uint8)
    with pytest.raises(ValueError, match=r"level 1: .*\(7, 8, 8\).*expected at least \(8, 8, 8\)"):
        levels_error_sums(data, [data, np.zeros((7, 8, 8), np.uint8)], [0, 1])


@pytest.mark.parametrize("codec", [StoreCodec(), StoreCodec(clevel=5), CoefCodec()], ids=repr)
@pytest.mark.parametrize("dtype", ["u1", "<i2", "<u4", "<f8", "<u8"])
def test_chunks_and_documents_are_zarr_pythons_byte_for_byte(tmp_path: Path, codec: Any, dtype: str) -> None:
    """One chunk and its array's ``zarr.json`` as zarr-python writes them (crc32c
    little-endian after the codec's bytes), and the root document."""
    dt = np.dtype(dtype)
    values = (np.arange(4 * 5 * 6) % 7).reshape(4, 5, 6).astype(dt)
    written: dict[str, Any] = {}
    group = zarr.open_group(MemoryStore(written), mode="w", attributes={"haarvol": {"x": [1, 2.5, "é"]}})
    with zarr.config.set({"array.write_empty_chunks": True}):
        target = group.create_array("a", shape=(4, 5, 6), dtype=dt, chunks=(4, 5, 6),
                                    serializer=codec.zarr_serializer(),
                                    compressors=codec.zarr_compressors(dt.itemsize), fill_value=0,
                                    attributes={"zigzag": True})
        target[...] = values
    document = array_document((4, 5, 6), dt, (4, 5, 6), codec, {"zigzag": True})
    assert document == written["a/zarr.json"].to_bytes()
    files = open_byte_store(tmp_path)
    _write_chunk(files, codec, "a/c/0/0/0", values)
    ours = (tmp_path / "a/c/0/0/0").read_bytes()
    assert ours == written["a/c/0/0/0"].to_bytes()
    assert not list(tmp_path.rglob("*.partial"))


def test_the_root_document_is_zarr_pythons_byte_for_byte(tmp_path: Path) -> None:
    meta = haarvol.encode(_source(tmp_path, np.arange(20 * 21 * 22, dtype=np.int16).reshape(20, 21, 22)),
                          tmp_path / "s.zarr", levels=2, chunk=8)
    written: dict[str, Any] = {}
    zarr.open_group(MemoryStore(written), mode="w", attributes={"haarvol": meta.to_attrs()})
    assert group_document(meta) == written["zarr.json"].to_bytes()
    assert json.loads(group_document(meta))["attributes"]["haarvol"]["complete"] is True


def _source(tmp_path: Path, data: np.ndarray) -> Path:
    path = tmp_path / "source.npy"
    np.save(path, data)
    return path


@pytest.mark.parametrize("shape,kwargs", [
    ((45, 54, 45), {"levels": 2, "chunk": 16}),               # edge chunks padded, coarse levels
    ((20, 24, 18, 3), {"levels": 2, "chunk": 8}),             # channels
    ((34, 34, 34), {"levels": 2, "chunk": 8, "max_error": 3.0}),  # lossy
])
def test_zarr_python_opens_the_store_and_reads_every_array_back(tmp_path: Path, shape: tuple[int, ...],
                                                                kwargs: dict[str, Any]) -> None:
    data = np.random.default_rng(3).integers(0, 4000, shape).astype(np.uint16)
    store = tmp_path / "s.zarr"
    meta = haarvol.encode(_source(tmp_path, data), store, **kwargs)
    group = zarr.open_group(store, mode="r")
    assert StoreMeta.from_attrs(dict(group.attrs), "zarr.json") == meta
    for level, key in [(meta.levels, None)] + [(k, n) for k in range(1, meta.levels + 1)
                                               for n in ("aad", "ada", "add", "daa", "dad", "dda", "ddd")]:
        array = group["approx" if key is None else f"levels/{level}/{key}"]
        assert isinstance(array, zarr.Array)
        assert array[...].dtype == meta.stored_dtype(key)  # every chunk decodes through zarr's own chain
    restored = haarvol.open(str(store)).read(0)
    tolerance = kwargs.get("max_error", 0.0)
    assert np.abs(restored.astype(np.int64) - data).max() <= tolerance


def test_a_store_written_on_threads_is_the_same_store_each_time(tmp_path: Path) -> None:
    data = np.random.default_rng(4).normal(0, 300, (70, 65, 33)).astype(np.int16)
    source = _source(tmp_path, data)
    stores = [tmp_path / f"{i}.zarr" for i in range(2)]
    for store in stores:
        haarvol.encode(source, store, levels=3, chunk=16)
    files = [sorted(p.relative_to(store) for p in store.rglob("*") if p.is_file()) for store in stores]
    assert files[0] == files[1] and len(files[0]) > 50
    assert all((stores[0] / name).read_bytes() == (stores[1] / name).read_bytes() for name in files[0])

"""Details narrowed by the source's value span: a 16-bit source whose values span at most
8191 (a 12-bit CT, 12-bit microscopy) stores int16 details instead of int32, exactly.

The bound: a difference of two values within a span S is within ±S, each further axis'
difference of differences doubles it and its floor average keeps it, so the 3-D details
are within ±4S; int16 holds ±32767, so S <= 8191. The worst case reaches the bound."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.coef import CoefCodec
from haarvol.errors import FormatError
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.transform import haar
from haarvol.transform.plan import coefficient_dtypes, narrows, plan


@pytest.mark.parametrize("dtype, span, detail", [
    ("int16", 4095, "int16"), ("uint16", 8191, "int16"), ("int16", 8192, "int32"), ("uint16", 65535, "int32"),
    ("int32", (1 << 28) - 1, "int32"), ("uint32", (1 << 29) - 1, "int32"), ("uint32", 1 << 29, "int64"),
    ("uint8", 3, "int16"), ("int64", 1, "int64"),
])
def test_the_span_chooses_the_narrowest_detail_that_holds_four_times_it(dtype: str, span: int, detail: str) -> None:
    assert coefficient_dtypes(dtype, "lossless", 3, span)[1] == np.dtype(detail)
    assert coefficient_dtypes(dtype, "lossless", 3)[1] == coefficient_dtypes(dtype, "lossless", 3, None)[1]
    assert narrows(dtype, "lossless", 3, span) == (np.dtype(detail) != coefficient_dtypes(dtype, "lossless", 3)[1])
    assert coefficient_dtypes(dtype, "average", 3, span) == (np.float64, np.float64)  # only lossless narrows


def _worst_case(dtype: str, low: int, span: int, shape: tuple[int, int, int]) -> np.ndarray:
    """A checkerboard of the span's two ends: its finest ddd details are ±4 * span."""
    z, y, x = np.indices(shape)
    return np.where((z + y + x) % 2 == 0, low + span, low).astype(dtype)


@pytest.mark.parametrize("dtype, low", [("int16", -1024), ("uint16", 0), ("int32", -(1 << 27)), ("uint32", 7)])
def test_the_worst_case_fits_and_every_band_equals_the_wide_plans(dtype: str, low: int) -> None:
    span = 8191 if dtype.endswith("16") else (1 << 28) - 1
    data = _worst_case(dtype, low, span, (16, 18, 14))
    data[3:7, 2:9, 5:11] = np.random.default_rng(3).integers(low, low + span, (4, 7, 6), endpoint=True)
    wide, narrow = plan(data.shape, 3, data.dtype), plan(data.shape, 3, data.dtype, span=span)
    assert narrow.detail_dtype.itemsize == data.dtype.itemsize < wide.detail_dtype.itemsize
    a, b = haar.decompose(data, wide), haar.decompose(data, narrow)
    assert np.array_equal(a.approx, b.approx)
    assert max(int(np.abs(band.astype(np.int64)).max()) for band in b.details[0].values()) == 4 * span  # reached
    for level in range(3):
        for key, band in a.details[level].items():
            assert b.details[level][key].dtype == narrow.detail_dtype
            assert np.array_equal(band.astype(np.int64), b.details[level][key].astype(np.int64)), (level, key)
    for level in range(4):
        assert np.array_equal(haar.inverse(a, level), haar.inverse(b, level))


@pytest.mark.parametrize("dtype", ["int16", "uint16", "int32", "uint32"])
def test_values_outside_the_span_still_invert_exactly_and_the_kernel_is_the_reference(
        dtype: str, monkeypatch: pytest.MonkeyPatch) -> None:
    info = np.iinfo(np.dtype(dtype))
    data = np.random.default_rng(4).integers(info.min, info.max, (13, 20, 17), endpoint=True).astype(dtype)
    p = plan(data.shape, 3, data.dtype, span=10)  # a wrong span: the lifting wraps around
    assert haar._kernel_code(p) is not None
    compiled = haar.decompose(data, p)
    monkeypatch.setattr(haar, "_KERNEL_CODES", {})  # the numpy reference
    reference = haar.decompose(data, p)
    assert np.array_equal(compiled.approx, reference.approx)
    assert all(np.array_equal(compiled.details[k][n], reference.details[k][n])
               for k in range(3) for n in compiled.details[k])
    assert np.array_equal(haar.inverse(reference, 0), data)
    monkeypatch.undo()
    assert np.array_equal(haar.inverse(compiled, 0), data)


@pytest.fixture(scope="module")
def ct(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, Path]:
    """A 12-bit CT-like int16 volume in HU and its store."""
    tmp = tmp_path_factory.mktemp("narrow")
    rng = np.random.default_rng(5)
    data = np.clip(rng.normal(40, 300, (37, 45, 29)), -1024, 3071).astype(np.int16)
    data[0, 0, 0], data[-1, -1, -1] = -1024, 3071
    np.save(tmp / "ct.npy", data)
    narrow = tmp / "narrow.zarr"
    haarvol.encode(tmp / "ct.npy", narrow, levels=3, chunk=16)
    return data, narrow


def test_an_int16_ct_is_stored_with_int16_details_in_format_2(ct) -> None:
    data, narrow = ct
    meta = read_group_meta(open_byte_store(str(narrow)))
    assert (meta.detail_dtype, meta.detail_span, meta.format_version) == (np.dtype("int16"), 4095, 2)
    array = json.loads((narrow / "levels/1/ddd/zarr.json").read_text())
    assert array["data_type"] == "uint16"  # zigzagged int16
    store = haarvol.open(str(narrow))
    assert np.array_equal(store.read(0), data)
    for level in range(4):
        assert np.array_equal(store.read(level), haar.inverse(haarvol.forward(data, 3), level))
    assert haarvol.verify(str(narrow)).ok


def test_the_same_bytes_as_a_store_without_the_span_are_half(ct, tmp_path: Path) -> None:
    """Against the int32 details of the same volume (its span made too wide to narrow)."""
    data, narrow = ct
    wide_source = tmp_path / "wide.npy"
    spread = data.copy()
    spread[1, 1, 1] = 32767  # span 33791: int32 details
    np.save(wide_source, spread)
    haarvol.encode(wide_source, tmp_path / "w.zarr", levels=3, chunk=16)
    wide = haarvol.open(str(tmp_path / "w.zarr"))
    assert wide.meta.detail_dtype == np.dtype("int32") and wide.meta.detail_span is None
    assert wide.meta.format_version == 1  # a store every earlier reader reads
    raw = lambda store: sum(  # noqa: E731 - decompressed detail bytes of level 1
        np.prod(json.loads((store / f"levels/1/{k}/zarr.json").read_text())["shape"]) *
        np.dtype(json.loads((store / f"levels/1/{k}/zarr.json").read_text())["data_type"]).itemsize
        for k in ("aad", "ada", "add", "daa", "dad", "dda", "ddd"))
    assert raw(tmp_path / "w.zarr") == 2 * raw(narrow)


def test_a_resume_keeps_the_span(ct, tmp_path: Path) -> None:
    """An encode stopped after its second brick, resumed: the same store, byte for byte."""
    data, _ = ct
    source = tmp_path / "ct.npy"
    np.save(source, data)
    store = tmp_path / "r.zarr"

    def stop(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        haarvol.encode(source, store, levels=3, chunk=16, progress=stop)
    assert read_group_meta(open_byte_store(str(store))).complete is False
    haarvol.encode(source, store, levels=3, chunk=16, resume=True)
    whole = tmp_path / "whole.zarr"
    haarvol.encode(source, whole, levels=3, chunk=16)
    files = {p.relative_to(store): p.read_bytes() for p in store.rglob("*") if p.is_file()}
    assert files == {p.relative_to(whole): p.read_bytes() for p in whole.rglob("*") if p.is_file()}
    assert read_group_meta(open_byte_store(str(store))).detail_span == 4095


def test_a_predicting_codec_keeps_the_wide_details(ct, tmp_path: Path) -> None:
    data, _ = ct
    np.save(tmp_path / "ct.npy", data)
    meta = haarvol.encode(tmp_path / "ct.npy", tmp_path / "coef.zarr", levels=3, chunk=16, codec=CoefCodec())
    assert (meta.detail_dtype, meta.detail_span) == (np.dtype("int32"), None)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.update(format_version=1), "field detail_span: 4095 in a format 1 store"),
    (lambda a: a.update(detail_span=-1), "field detail_span: expected a non-negative integer"),
    (lambda a: a.update(detail_span="4095"), "field detail_span: expected a non-negative integer"),
    (lambda a: a.pop("detail_span"), "fields approx_dtype/detail_dtype: expected int16/int32"),
    (lambda a: a.update(detail_span=9000), "fields approx_dtype/detail_dtype: expected int16/int32"),
])
def test_a_root_whose_span_disagrees_with_its_details_is_refused(ct, tmp_path: Path, change, message: str) -> None:
    from haarvol.store.meta import StoreMeta
    _, narrow = ct
    attrs = json.loads((narrow / "zarr.json").read_text())["attributes"]
    change(attrs["haarvol"])
    with pytest.raises(FormatError, match=message):
        StoreMeta.from_attrs(attrs, "x/zarr.json")

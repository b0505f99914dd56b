"""Stores written with the haarvol-coef codec: the metadata records it, zarr-python and
haarvol's reader both decode it, streaming and ROI requests are bit-exact, damage names
the chunk, and Blosc stores keep reading."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CODEC_NAME, CoefCodec
from haarvol.errors import FormatError
from haarvol.io.sources.vol import create_vol
from haarvol.volume.phantom import shepp_logan

zarr = pytest.importorskip("zarr")


def crc(body: bytes) -> bytes:
    import google_crc32c

    return body + google_crc32c.value(body).to_bytes(4, "little")


@pytest.fixture(scope="module")
def ct(tmp_path_factory) -> tuple[np.ndarray, Path, Path]:
    """A noisy CT phantom (odd shape, 3 levels, several chunks per fine level) in both codecs."""
    tmp = tmp_path_factory.mktemp("coef")
    data = shepp_logan((45, 38, 41), noise_hu=4.0, seed=3)
    np.save(tmp / "ct.npy", data)
    coef = tmp / "ct-coef.zarr"
    blosc = tmp / "ct-blosc.zarr"
    haarvol.encode(tmp / "ct.npy", coef, levels=3, chunk=16, codec=CoefCodec())
    haarvol.encode(tmp / "ct.npy", blosc, levels=3, chunk=16, codec=StoreCodec())
    return data, coef, blosc


def test_the_store_records_the_codec_and_its_parameters(ct) -> None:
    _, coef, _ = ct
    meta = haarvol.open(str(coef)).meta
    assert meta.codec == CoefCodec()
    group = json.loads((coef / "zarr.json").read_text())["attributes"]["haarvol"]
    assert group["codec"] == {"name": CODEC_NAME, "rate_fast": 5, "rate_slow": 8, "predict": True}
    for path in ("approx", "levels/1/aad", "levels/3/ddd"):
        array = json.loads((coef / path / "zarr.json").read_text())
        assert [c["name"] for c in array["codecs"]] == [CODEC_NAME, "crc32c"]
        assert array["codecs"][0]["configuration"] == {"rate_fast": 5, "rate_slow": 8}
        assert array["attributes"]["zigzag"] is False  # details are coded signed
    assert json.loads((coef / "levels/1/aad/zarr.json").read_text())["data_type"] == "int32"


def test_streaming_and_rois_are_bit_exact_and_smaller_than_blosc(ct) -> None:
    data, coef, blosc = ct
    dec = haarvol.forward(data, 3)
    store = haarvol.open(str(coef))
    results = list(store.refine())
    assert [r.level for r in results] == [3, 2, 1, 0]
    for result in results:
        np.testing.assert_array_equal(result.data, haarvol.inverse(dec, result.level))
    rng = np.random.default_rng(8)
    for _ in range(6):
        roi = []
        for n in data.shape:
            a = int(rng.integers(0, n - 1))
            roi.append((a, int(rng.integers(a + 1, n + 1))))
        got = haarvol.open(str(coef)).read(0, roi=tuple(roi))
        np.testing.assert_array_equal(got, data[tuple(slice(a, b) for a, b in roi)])
    coef_bytes = sum(i.stored_bytes for i in store.meta.level_info)
    blosc_bytes = sum(i.stored_bytes for i in haarvol.open(str(blosc)).meta.level_info)
    assert coef_bytes < blosc_bytes  # the sizes on real scans: docs/BENCHMARKS.md section 7


def test_zarr_python_reads_the_arrays_through_the_registered_codec(ct, tmp_path: Path) -> None:
    data, coef, _ = ct
    dec = haarvol.forward(data, 3)
    np.testing.assert_array_equal(zarr.open_array(str(coef), path="approx", mode="r")[...], dec.approx)
    # without the cross-level prediction a detail array holds the details themselves
    # (with it, the residuals: tests/codec/test_prediction.py)
    plain = tmp_path / "plain.zarr"
    haarvol.encode(coef.parent / "ct.npy", plain, levels=3, chunk=16, codec=CoefCodec(predict=False))
    np.testing.assert_array_equal(zarr.open_array(str(plain), path="levels/1/dad", mode="r")[...],
                                  dec.details[0]["dad"])


def test_a_fresh_interpreter_finds_the_codec_through_its_entry_point(ct) -> None:
    _, coef, _ = ct
    # the script never imports haarvol: zarr loads the codec through the entry point
    script = ("import sys, zarr; a = zarr.open_array(sys.argv[1], path='levels/2/ada', mode='r'); "
              "total = int(abs(a[...]).sum()); assert 'haarvol.codecs.coef' in sys.modules; print(total)")
    done = subprocess.run([sys.executable, "-c", script, str(coef)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    expected = int(np.abs(zarr.open_array(str(coef), path="levels/2/ada", mode="r")[...]).sum())
    assert int(done.stdout) == expected > 0


def copy_store(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_damaged_chunks_are_format_errors_naming_the_chunk(ct, tmp_path: Path, edit_root) -> None:
    data, coef, _ = ct
    store = copy_store(coef, tmp_path / "damaged.zarr")
    target = store / "levels/1/aad/c/0/1/0"
    good = target.read_bytes()
    key = "levels/1/aad/c/0/1/0"
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x04
    cases = [(bytes(flipped), "corrupt chunk: stored crc32c"),
             (good[: len(good) // 2], "corrupt chunk"),
             (crc(good[:-4][: len(good) // 2]), f"corrupt {CODEC_NAME} chunk: the coded stream"),
             (crc(good[:-4] + b"\0\0"), "bytes after its last coefficient"),
             (crc(b"\x05" + good[1:-4]), "expected version 1 or 2, found 5")]
    for sealed in (True, False):
        if not sealed:  # the codec's own checks, which the manifest's now precede in a sealed store
            edit_root(store, lambda attrs: None, sealed=False)
        for damaged, message in cases[:2] if sealed else cases:
            target.write_bytes(damaged)
            with pytest.raises(FormatError, match=rf"{key}: .*{message}"):
                haarvol.open(str(store)).read(0)
            # a request that needs no damaged chunk still reads exactly
            np.testing.assert_array_equal(haarvol.open(str(store)).read(0, roi=((0, 16), (0, 16), (0, 16))),
                                          data[:16, :16, :16])
        if sealed:  # intact bytes that are not the encoded chunk: the manifest refuses them first
            for damaged, _ in cases[2:]:
                target.write_bytes(damaged)
                with pytest.raises(FormatError, match=rf"{key}: .*the manifest of generation"):
                    haarvol.open(str(store)).read(0)
    target.write_bytes(good)
    np.testing.assert_array_equal(haarvol.open(str(store)).read(0), data)


def test_bad_codec_configuration_in_an_array_is_a_format_error(ct, tmp_path: Path) -> None:
    _, coef, _ = ct
    store = copy_store(coef, tmp_path / "badconfig.zarr")
    meta_path = store / "levels/2/add"
    document = json.loads((meta_path / "zarr.json").read_text())
    document["codecs"][0]["configuration"] = {"rate_fast": 0}
    (meta_path / "zarr.json").write_text(json.dumps(document))
    with pytest.raises(FormatError, match=rf"{meta_path.name}/zarr.json: field codecs: {CODEC_NAME} configuration"):
        haarvol.open(str(store)).read(0)


def test_blosc_stores_keep_reading(ct) -> None:
    data, _, blosc = ct
    store = haarvol.open(str(blosc))
    assert store.meta.codec == StoreCodec()
    array = json.loads((blosc / "levels/1/aad/zarr.json").read_text())
    assert [c["name"] for c in array["codecs"]] == ["bytes", "blosc", "crc32c"]
    np.testing.assert_array_equal(store.read(0), data)


# float64 sources are left out: the encoder's error figures overflow on their coarse
# levels whatever the codec (a metrics issue, reported); their int64 coefficients are
# covered by test_coefcodec.py
@pytest.mark.parametrize("dtype", ["u1", "i4", "u8", "f4"])  # approximations u1, i4, i8; details i16, i64
def test_every_source_dtype_round_trips_through_a_coef_store(dtype: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(int(np.dtype(dtype).itemsize))
    if np.dtype(dtype).kind == "f":
        data = rng.normal(0, 100, (13, 10, 9)).astype(dtype)
        data.flat[[0, 5, 7]] = [-0.0, 1e-45, 3e38]
    else:
        info = np.iinfo(dtype)
        data = rng.integers(info.min, info.max, (13, 10, 9), dtype=dtype, endpoint=True)
        data[:6] = np.cumsum(rng.integers(0, 3, (6, 10, 9)), axis=2).astype(dtype)  # a compressible half
        data.flat[[0, -1]] = [info.min, info.max]
    np.save(tmp_path / "v.npy", data)
    haarvol.encode(tmp_path / "v.npy", tmp_path / "v.zarr", levels=2, codec=CoefCodec())
    got = haarvol.open(str(tmp_path / "v.zarr")).read(0)
    assert got.dtype == data.dtype and got.tobytes() == data.tobytes()


def test_channels_and_the_average_mode(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    rgba = np.stack([rng.integers(0, 256, (20, 18, 17)) for _ in range(4)], axis=-1).astype(np.uint8)
    with create_vol(tmp_path / "rgba.volb", rgba.shape) as writer:
        writer.write_box((0, 0, 0), rgba)
    haarvol.encode(tmp_path / "rgba.volb", tmp_path / "rgba.zarr", levels=2, codec=CoefCodec())
    np.testing.assert_array_equal(haarvol.open(str(tmp_path / "rgba.zarr")).read(0, channels=[2, 0]),
                                  rgba[..., [2, 0]])
    ct = shepp_logan((24, 20, 22), noise_hu=5.0)
    np.save(tmp_path / "ct.npy", ct)
    for name, codec in (("avg-coef", CoefCodec()), ("avg-blosc", StoreCodec())):
        haarvol.encode(tmp_path / "ct.npy", tmp_path / f"{name}.zarr", levels=2, mode="average", codec=codec)
    np.testing.assert_array_equal(haarvol.open(str(tmp_path / "avg-coef.zarr")).read(1),
                                  haarvol.open(str(tmp_path / "avg-blosc.zarr")).read(1))


def test_cli_encode_codec_option(tmp_path: Path) -> None:
    np.save(tmp_path / "ct.npy", shepp_logan((20, 18, 16), noise_hu=5.0))
    for option, name in (("coef", CODEC_NAME), ("blosc", "blosc+crc32c")):
        store = tmp_path / f"{option}.zarr"
        done = subprocess.run([sys.executable, "-m", "haarvol.cli", "encode", str(tmp_path / "ct.npy"), str(store),
                               "--codec", option], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        assert json.loads((store / "zarr.json").read_text())["attributes"]["haarvol"]["codec"]["name"] == name
    done = subprocess.run([sys.executable, "-m", "haarvol.cli", "encode", str(tmp_path / "ct.npy"),
                           str(tmp_path / "x.zarr"), "--codec", "zstd"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "invalid choice: 'zstd'" in done.stderr


def test_error_bounded_lossy_stores_code_their_indices_with_the_codec(tmp_path: Path) -> None:
    data = shepp_logan((40, 36, 34), noise_hu=10.0)
    np.save(tmp_path / "ct.npy", data)
    stored = {}
    for name, codec in (("coef", CoefCodec()), ("blosc", StoreCodec())):
        meta = haarvol.encode(tmp_path / "ct.npy", tmp_path / f"{name}.zarr", codec=codec, max_error=3.0)
        got = haarvol.open(str(tmp_path / f"{name}.zarr")).read(0)
        assert np.abs(got.astype(np.int64) - data).max() <= 3
        stored[name] = sum(i.stored_bytes for i in meta.level_info)
    assert stored["coef"] < stored["blosc"]


def test_lossy_exceptions_are_coded_and_read_back(tmp_path: Path) -> None:
    data = np.random.default_rng(3).normal(0.0, 50.0, (19, 26, 15)).astype(np.float32)
    flat = data.reshape(-1)
    flat[:2] = [np.finfo(np.float32).max, -np.finfo(np.float32).max]  # beyond the indices: exceptions
    flat.view(np.uint32)[2] = 0x7FC0_1234  # a NaN with a payload: an exception, bit for bit
    np.save(tmp_path / "f.npy", data)
    meta = haarvol.encode(tmp_path / "f.npy", tmp_path / "f.zarr", codec=CoefCodec(), max_error=0.7, chunk=8,
                          levels=2)
    assert meta.quantizer is not None and meta.quantizer.exceptions >= 3
    array = json.loads((tmp_path / "f.zarr/exceptions/zarr.json").read_text())
    assert [c["name"] for c in array["codecs"]] == [CODEC_NAME, "crc32c"]
    got = haarvol.open(str(tmp_path / "f.zarr")).read(0).reshape(-1)
    assert got[:3].tobytes() == flat[:3].tobytes()
    assert np.abs(got[3:].astype(np.float64) - flat[3:]).max() <= 0.7

"""``haarvol encode --max-error E``: every voxel of every read within E, levels coarse to fine.

Each store is read back through the public reader (``haarvol.open``: whole volume, ROI,
channel subsets, over HTTP) and compared voxel by voxel with the source, with the error
measured here (the exact helpers of ``tests/lossy/conftest.py``), not by the encoder; also
the CLI, damaged metadata, the coefficient codec, resumed encodes and the benchmark code.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.vol import create_vol
from haarvol.volume.phantom import shepp_logan

from .conftest import assert_float_within, max_int_error

pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")

ROOT = Path(__file__).resolve().parents[2]
COLIN = ROOT / "samples" / "data" / "colin27_t1.nii.gz"
INIA = Path("/usr/share/mricron/templates/inia19-t1-brain.nii.gz")  # apt mricron-data (tests/run.sh)


def anatomical() -> Path:
    import nibabel

    return Path(nibabel.__file__).parent / "tests" / "data" / "anatomical.nii"


def assert_within(source: np.ndarray, restored: np.ndarray, bound: float) -> None:
    assert restored.dtype == source.dtype and restored.shape == source.shape
    if source.dtype.kind == "f":
        assert_float_within(source, restored, bound)
    else:
        assert max_int_error(source, restored) <= math.floor(bound)


def encode_and_check(tmp_path: Path, source: Path | str, data: np.ndarray, bound: float,
                     **options) -> haarvol.stream.refine.HaarStore:
    """Encode with ``max_error=bound``; check every level of the stream and level 0."""
    store_path = tmp_path / f"lossy-{bound:g}.zarr"
    meta = haarvol.encode(source, store_path, max_error=bound, overwrite=True, **options)
    assert meta.quantizer is not None and meta.dtype == data.dtype
    store = haarvol.open(str(store_path))
    results = list(store.refine())
    assert [r.level for r in results] == list(range(store.levels, -1, -1))  # coarse to fine, every level
    for r in results:
        assert r.data.dtype == data.dtype and r.data.shape == store.level_shape(r.level)
    assert_within(data, results[-1].data, bound)
    info = {i.level: i for i in meta.level_info}
    finite = np.isfinite(data) if data.dtype.kind == "f" else np.ones(data.shape, bool)
    measured = np.abs(results[-1].data[finite].astype(np.float64) - data[finite].astype(np.float64))
    assert info[0].max_abs == pytest.approx(float(measured.max()) if measured.size else 0.0, abs=0)
    assert info[0].max_abs <= bound
    return store


# --- real data -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def colin() -> np.ndarray:
    return np.asarray(haarvol.io.open_volume(COLIN)[...])


@pytest.mark.parametrize("bound", [1, 4, 25])
def test_colin27_every_voxel_within_e(tmp_path: Path, colin: np.ndarray, bound: int) -> None:
    store = encode_and_check(tmp_path, COLIN, colin, bound)
    rmse = [store.level_info(k).rmse for k in range(store.levels, -1, -1)]
    assert all(a > b for a, b in zip(rmse, rmse[1:])), rmse  # errors fall level by level
    assert store.meta.quantizer.index_dtype == np.dtype("i1")


def test_colin27_smaller_than_lossless_and_shrinking_with_e(tmp_path: Path) -> None:
    sizes = []
    for bound in (None, 1, 4):
        meta = haarvol.encode(COLIN, tmp_path / f"s{bound}.zarr", max_error=bound)
        sizes.append(sum(i.stored_bytes for i in meta.level_info))
    assert sizes[0] > sizes[1] > sizes[2], sizes


@pytest.mark.parametrize("bound", [3, 50])
def test_nibabel_anatomical_int16_with_negatives(tmp_path: Path, bound: int) -> None:
    data = np.asarray(haarvol.io.open_volume(anatomical())[...])
    if data.ndim == 4:
        data = data[..., 0]
    assert data.dtype == np.int16 and data.min() < 0
    source = tmp_path / "anatomical.npy"
    np.save(source, data)
    encode_and_check(tmp_path, source, data, bound)


def test_inia19_float32_macaque(tmp_path: Path) -> None:
    data = np.asarray(haarvol.io.open_volume(INIA)[...])
    assert data.dtype == np.float32
    for bound in (0.5, 4.0):
        encode_and_check(tmp_path, INIA, data, bound)


def test_float32_smooth_field_plus_noise(tmp_path: Path) -> None:
    z, y, x = np.meshgrid(*(np.linspace(0, 1, n) for n in (40, 45, 38)), indexing="ij")
    field = 100 * np.sin(6 * x) * np.cos(5 * y) + 30 * z
    data = (field + np.random.default_rng(2).normal(0, 1.0, field.shape)).astype(np.float32)
    source = tmp_path / "field.npy"
    np.save(source, data)
    for bound in (1e-3, 0.05, 0.96, 20.0):
        encode_and_check(tmp_path, source, data, bound, levels=3)


# --- hard cases ------------------------------------------------------------------------------


def _extremes(dtype: str) -> np.ndarray:
    info = np.iinfo(dtype)
    grid = np.indices((19, 22, 17)).sum(axis=0)
    return np.where(grid % 2, np.array(info.max, dtype), np.array(info.min, dtype))  # a checkerboard of min, max


def _noise(dtype: str) -> np.ndarray:
    info = np.iinfo(dtype)
    return np.random.default_rng(5).integers(info.min, info.max, (21, 18, 23), dtype=dtype, endpoint=True)


def _edges() -> np.ndarray:
    data = np.zeros((24, 20, 18), np.int32)
    data[:, :, 9:] = 1_000_000_000
    data[12:] -= 2_000_000_000
    return data


def _float_specials() -> np.ndarray:
    rng = np.random.default_rng(3)
    data = rng.normal(0.0, 50.0, (19, 26, 15)).astype(np.float32)
    flat = data.reshape(-1)
    fi = np.finfo(np.float32)
    flat[:10] = [np.nan, -0.0, np.inf, -np.inf, 0.0, fi.max, -fi.max, fi.tiny / 4, fi.smallest_subnormal, -np.nan]
    flat.view(np.uint32)[10] = 0x7FC0_1234  # a NaN with a payload: stored exactly as an exception
    flat[rng.choice(flat.size, 300, replace=False)] = np.nan  # a NaN mask: reserved indices, no exceptions
    return data


HARD = {
    "constant_i16": (lambda: np.full((17, 19, 21), -1234, np.int16), [1, 1000]),
    "constant_f32": (lambda: np.full((17, 19, 21), 3.25, np.float32), [0.1, 1e9]),
    "noise_u16": (lambda: _noise("u2"), [1, 300, 70000]),  # 70000: E above the data range
    "noise_i8": (lambda: _noise("i1"), [3, 500]),
    "edges_i32": (_edges, [1, 12345]),
    **{f"extremes_{d}": (lambda d=d: _extremes(d), [1, 7, 10**30]) for d in ["i1", "u1", "i2", "u2", "i4", "i8"]},
    "extremes_u8": (lambda: _extremes("u8"), [1, 2**62]),
    "float_specials": (_float_specials, [1e-3, 0.7, 1e30]),
    # (not 1e300: the error figures square the differences, and metrics.ErrorSums overflows there)
    "f64_huge": (lambda: np.random.default_rng(4).normal(0, 1e150, (16, 18, 20)), [1e140, 1e146]),
    "f64_fine": (lambda: np.random.default_rng(4).normal(0, 1e3, (16, 18, 20)), [1e-9, 0.5, 1e5]),
}


@pytest.mark.parametrize("name", list(HARD))
def test_hard_cases(tmp_path: Path, name: str) -> None:
    make, bounds = HARD[name]
    data = make()
    source = tmp_path / f"{name}.npy"
    np.save(source, data)
    for bound in bounds:
        store = encode_and_check(tmp_path, source, data, bound, chunk=8, levels=2)  # many bricks
        if name == "float_specials":  # the payload NaN, +-max beyond the int32 indices; the 300 NaNs are not
            assert 1 <= store.meta.quantizer.exceptions <= 4


def test_e_below_the_resolution_gives_a_lossless_store(tmp_path: Path) -> None:
    data = _noise("u2")
    source = tmp_path / "n.npy"
    np.save(source, data)
    for bound in (0, 0.5):
        meta = haarvol.encode(source, tmp_path / f"z{bound}.zarr", max_error=bound)
        assert meta.quantizer is None and "quantizer" not in meta.to_attrs()
        assert np.array_equal(haarvol.open(str(tmp_path / f"z{bound}.zarr")).read(), data)


@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf])
def test_refuses_bad_e_before_writing(tmp_path: Path, bad: float) -> None:
    source = tmp_path / "n.npy"
    np.save(source, _noise("u1"))
    with pytest.raises(InvalidInputError, match="max_error"):
        haarvol.encode(source, tmp_path / "bad.zarr", max_error=bad)
    assert not (tmp_path / "bad.zarr").exists()
    with pytest.raises(InvalidInputError, match="mode 'lossless'"):
        haarvol.encode(source, tmp_path / "avg.zarr", max_error=2, mode="average")


def test_e_below_float_precision(tmp_path: Path) -> None:
    data = np.random.default_rng(0).uniform(1e6, 2e6, (20, 20, 20)).astype(np.float32)  # spacing 1/16, 1/8
    source = tmp_path / "big.npy"
    np.save(source, data)
    # E below half the spacing: q * s rounds back to the source value itself, no exceptions
    for bound in (1e-3, 1e-6):
        store = encode_and_check(tmp_path, source, data, bound)
        assert store.meta.quantizer.exceptions == 0 and np.array_equal(store.read(), data)
    assert store.meta.quantizer.index_dtype == np.int64  # |v| / 2E beyond int32
    # float64 with |v| / 2E beyond int64: every voxel would be an exception, refused
    np.save(source, data.astype(np.float64))
    with pytest.raises(InvalidInputError, match="too small for"):
        haarvol.encode(source, tmp_path / "p.zarr", max_error=1e-14)


# --- reading: channels, ROI, HTTP, CLI, damaged metadata ---------------------------------------


def test_multichannel_and_channel_subsets(tmp_path: Path) -> None:
    base = shepp_logan((23, 30, 19)).astype(np.int32)
    noise = np.random.default_rng(1).integers(0, 256, base.shape)
    rgba = np.clip(np.stack([(base + 1000) // 9, (base * 7) & 255, noise, np.where(base > -1000, 255, 0)], axis=-1),
                   0, 255).astype(np.uint8)
    path = tmp_path / "rgba.volb"
    with create_vol(path, rgba.shape) as writer:
        writer.write_box((0, 0, 0), rgba)
    store = encode_and_check(tmp_path, path, rgba, 6, levels=2)
    part = store.read(0, channels=[3, 1], roi=((2, 20), (0, 30), (5, 19)))
    assert_within(rgba[2:20, :, 5:19][..., [3, 1]], part, 6)
    # float channels with exceptions in several channels: each lands on its own voxel and channel
    floats = np.random.default_rng(0).normal(0, 10, (12, 14, 10, 3)).astype(np.float32)
    floats.reshape(-1).view(np.uint32)[[5, 100, 3000, floats.size - 1]] = 0x7FC0_1234
    np.save(tmp_path / "channels.npy", floats)
    store = encode_and_check(tmp_path, tmp_path / "channels.npy", floats, 0.1, levels=2)
    assert store.meta.quantizer.exceptions == 4
    part = store.read(0, channels=[2, 0], roi=((1, 12), (0, 14), (2, 10)))
    assert_within(floats[1:, :, 2:][..., [2, 0]], part, 0.1)


def test_roi_equals_the_full_read_and_http_equals_local(tmp_path: Path) -> None:
    from haarvol.store.serve import serve_in_thread

    data = _float_specials()
    source = tmp_path / "f.npy"
    np.save(source, data)
    local = encode_and_check(tmp_path, source, data, 0.25, chunk=8, levels=2)
    assert local.meta.quantizer.exceptions > 0
    full = local.read()
    roi = ((3, 17), (5, 26), (0, 9))
    box = tuple(slice(a, b) for a, b in roi)
    assert np.array_equal(local.read(roi=roi).view(np.uint32), full[box].view(np.uint32))
    server, url = serve_in_thread(local.url)
    try:
        remote = haarvol.open(url, timeout=5.0)
        results = list(remote.refine(remote.request(0, roi=roi)))
        assert [r.level for r in results] == [2, 1, 0]
        assert np.array_equal(results[-1].data.view(np.uint32), full[box].view(np.uint32))
        assert_within(data[box], results[-1].data, 0.25)
        assert results[-1].bytes_fetched > 0
    finally:
        server.shutdown()
        server.server_close()


def test_cli_encode_info_stream_decode(tmp_path: Path) -> None:
    data = shepp_logan((30, 34, 28), noise_hu=20.0, seed=1)
    source = tmp_path / "ct.npy"
    np.save(source, data)
    store = tmp_path / "ct.zarr"

    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "haarvol.cli", *args], capture_output=True, text=True, timeout=120)

    done = cli("encode", str(source), str(store), "--max-error", "10")
    assert done.returncode == 0, done.stderr
    assert "every voxel within max error 10" in done.stdout
    for command in (["info", str(store)], ["stream", str(store)]):
        out = cli(*command)
        assert out.returncode == 0 and "lossy, every voxel within max error 10 (step 21" in out.stdout, out
    out = json.loads(cli("info", str(store), "--json").stdout)
    assert out["quantizer"]["max_error"] == 10 and out["quantizer"]["step"] == 21
    decoded = tmp_path / "out.npy"
    out = cli("decode", str(store), "-o", str(decoded))
    assert out.returncode == 0 and "max error 10" in out.stdout, out
    assert_within(data, np.load(decoded), 10)
    bad = cli("encode", str(source), str(tmp_path / "nan.zarr"), "--max-error", "nan")
    assert bad.returncode != 0 and "max_error" in bad.stderr and not (tmp_path / "nan.zarr").exists()


def test_damaged_quantizer_metadata_is_a_format_error(tmp_path: Path, edit_root) -> None:
    data = _float_specials()
    source = tmp_path / "f.npy"
    np.save(source, data)
    store = tmp_path / "f.zarr"
    haarvol.encode(source, store, max_error=0.25)
    original = (store / "zarr.json").read_text()
    for change, match in [(lambda m: m["quantizer"].update(step=-1.0), "field quantizer"),
                          (lambda m: m["quantizer"].update(source_dtype="<f8"), "field quantizer"),
                          (lambda m: m["quantizer"].update(index_dtype="<i2"), "approx_dtype/detail_dtype")]:
        edit_root(store, change)  # a consistent root: the field's own check refuses it
        with pytest.raises(FormatError, match=match):
            haarvol.open(str(store))
        (store / "zarr.json").write_text(original)
    edit_root(store, lambda m: m["quantizer"].update(exceptions=m["quantizer"]["exceptions"] + 1))
    with pytest.raises(FormatError, match="exceptions"):
        haarvol.open(str(store)).read()


# --- composition: the coefficient codec, resumed encodes, the benchmark ---------------------------


def test_with_the_coefficient_codec(tmp_path: Path) -> None:
    from haarvol.codecs.coef import CoefCodec

    data = _float_specials()
    source = tmp_path / "f.npy"
    np.save(source, data)
    store = encode_and_check(tmp_path, source, data, 0.05, codec=CoefCodec(), chunk=8, levels=2)
    assert store.meta.codec == CoefCodec() and store.meta.quantizer.exceptions > 0


def test_an_interrupted_lossy_encode_resumes_to_the_same_store(tmp_path: Path) -> None:
    data = _float_specials()
    source = tmp_path / "f.npy"
    np.save(source, data)
    whole = tmp_path / "whole.zarr"
    haarvol.encode(source, whole, max_error=0.05, chunk=8, levels=2)

    class Stop(Exception):
        pass

    def stop_after_three(done: int, total: int) -> None:
        if done == 3:
            raise Stop

    resumed = tmp_path / "resumed.zarr"
    with pytest.raises(Stop):
        haarvol.encode(source, resumed, max_error=0.05, chunk=8, levels=2, progress=stop_after_three)
    with pytest.raises(InvalidInputError, match="field quantizer"):  # another E: not this encode
        haarvol.encode(source, resumed, max_error=0.5, chunk=8, levels=2, resume=True)
    haarvol.encode(source, resumed, max_error=0.05, chunk=8, levels=2, resume=True)
    files = sorted(p.relative_to(whole) for p in whole.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(resumed) for p in resumed.rglob("*") if p.is_file())
    assert any(str(p).startswith("exceptions/c/") for p in files)
    for name in files:
        assert (whole / name).read_bytes() == (resumed / name).read_bytes(), name


def test_lossy_figures_measure_every_codec(tmp_path: Path) -> None:
    from haarvol.bench.lossy import measure, synthetic_field  # section 8 of `haarvol bench`
    from haarvol.codecs.blosc import StoreCodec

    rows = measure([("field", synthetic_field(24), (0.5,))], tmp_path, codecs=[("Blosc", StoreCodec())])
    assert [(r.volume, r.codec) for r in rows] == [("field", "haarvol, Blosc"), ("field", "SZ3 abs"),
                                                   ("field", "ZFP fixed accuracy")]
    for r in rows:
        assert not r.error and r.ratio > 1 and r.encode_mb_s > 0 and r.decode_mb_s > 0
    assert rows[0].measured_max_error <= 0.5 and rows[1].measured_max_error <= 0.5

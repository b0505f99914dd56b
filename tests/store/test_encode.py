"""The brick encoder against the in-memory reference transform.

Every check compares the store with :func:`haarvol.forward` / :func:`haarvol.inverse` run
on the whole array in memory (the reference), or with numbers derived here from the
files on disk; nothing is compared with the encoder's own helpers:

* the arrays read back with zarr-python (details un-zigzagged) equal the reference
  coefficients bit for bit, for several dtypes, levels 0..3 and RGBA;
* refinement to level 0 gives the source bit for bit (floats compared as bits), and to
  level k gives ``inverse(forward(data), k)``;
* several brick sizes (``chunk=``), from bricks of 8 voxels (every level coarse, hundreds
  of bricks with partial edge bricks) to a single brick, give identical arrays;
* the level figures in the metadata equal :func:`haarvol.metrics.error_stats` of the
  expanded level, and the stored bytes equal the sizes of the chunk files on disk;
* the lossless store of the Colin27 MRI is smaller than Blosc-zstd on the raw volume;
* refusals: an existing store, a bad chunk, a budget too small for the levels.
"""

from __future__ import annotations

import itertools
import json
import math
import zlib
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.base import unzigzag
from haarvol.errors import HaarvolError, InvalidInputError, LevelError
from haarvol.io.sources.vol import create_vol
from haarvol.metrics import error_stats, expand
from haarvol.transform.haar import decompose
from haarvol.volume.phantom import shepp_logan

zarr = pytest.importorskip("zarr")

# casting a signalling NaN (float32 -> float64) in the error figures raises numpy's
# "invalid value" flag; the figures are still right (non-finite voxels are left out)
pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"
KEYS = tuple("".join(k) for k in itertools.product("ad", repeat=3))[1:]  # the 7 detail subbands


# --- sources ----------------------------------------------------------------------------


def _uint8(rng):
    return rng.integers(0, 256, (37, 29, 23), dtype=np.uint8)


def _int16_ct(rng):
    return shepp_logan((33, 41, 27), noise_hu=25.0, seed=3)


def _uint16(rng):
    data = rng.integers(0, 1 << 16, (21, 34, 19), dtype=np.uint16)
    data[0, 0, :4] = (0, 65535, 0, 65535)  # the largest possible differences
    return data


def _float32_specials(rng):
    data = rng.normal(0.0, 1e3, (19, 26, 15)).astype(np.float32)
    flat = data.reshape(-1)
    bits = flat.view(np.uint32)
    flat[:8] = [np.nan, -0.0, np.inf, -np.inf, 0.0, np.finfo(np.float32).max, -np.finfo(np.float32).max,
                np.finfo(np.float32).tiny / 4]  # the last one is subnormal
    bits[8] = 0x7FC0_1234  # a NaN with a payload
    bits[9] = 0xFFA0_0001  # a negative signalling NaN
    bits[10] = 0x8000_0001  # the smallest negative subnormal
    idx = rng.choice(flat.size, 200, replace=False)
    flat[idx[:50]] = np.nan
    flat[idx[50:100]] = -0.0
    flat[idx[100:150]] = np.inf
    flat[idx[150:]] = -np.inf
    return data


def _int64_extremes(rng):
    info = np.iinfo(np.int64)
    data = rng.integers(info.min, info.max, (17, 22, 13), dtype=np.int64, endpoint=True)
    flat = data.reshape(-1)
    flat[: 12] = [info.min, info.max, info.min, info.max, 0, -1, info.max, info.min, 1, info.min, info.max, -1]
    idx = rng.choice(flat.size, 300, replace=False)
    flat[idx[:150]] = info.min
    flat[idx[150:]] = info.max
    return data


def _rgba(rng):
    base = shepp_logan((23, 30, 19)).astype(np.int32)
    rgba = np.stack([(base + 1000) // 9, (base * 7) & 255, rng.integers(0, 256, base.shape),
                     np.where(base > -1000, 255, 0)], axis=-1)
    return np.clip(rgba, 0, 255).astype(np.uint8)


SOURCES = {
    "uint8": _uint8,
    "int16_ct": _int16_ct,
    "uint16": _uint16,
    "float32_specials": _float32_specials,
    "int64_extremes": _int64_extremes,
    "rgba_volb": _rgba,
}


def make_source(tmp_path: Path, name: str) -> tuple[np.ndarray, Path]:
    data = SOURCES[name](np.random.default_rng(zlib.crc32(name.encode())))
    assert len(set(data.shape[:3])) == 3 and any(n % 2 for n in data.shape[:3])  # distinct, some odd
    if data.ndim == 4:
        path = tmp_path / f"{name}.volb"
        with create_vol(path, data.shape) as writer:
            writer.write_box((0, 0, 0), data)
    else:
        path = tmp_path / f"{name}.npy"
        np.save(path, data)
    return data, path


# --- helpers --------------------------------------------------------------------------


def bits(a: np.ndarray) -> np.ndarray:
    """The array's bytes as unsigned integers of the same width (floats compared by bits)."""
    a = np.ascontiguousarray(a)
    return a.view(f"u{a.dtype.itemsize}") if a.dtype.itemsize > 1 else a.view(np.uint8)


def assert_bit_equal(got: np.ndarray, want: np.ndarray, what: str) -> None:
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    assert got.dtype == want.dtype, f"{what}: dtype {got.dtype} != {want.dtype}"
    bad = np.count_nonzero(bits(got) != bits(want))
    assert bad == 0, f"{what}: {bad} of {got.size} values differ"


def channel_axis(data: np.ndarray) -> int | None:
    return -1 if data.ndim == 4 else None


def store_arrays(store: Path, meta) -> dict[str, np.ndarray]:
    """Every array of the store read with zarr-python, details un-zigzagged by hand."""
    group = zarr.open_group(str(store), mode="r")
    zigzagged = meta.mode == "lossless" and meta.codec.zigzag
    out = {"approx": group["approx"][...]}
    assert out["approx"].dtype == meta.approx_dtype
    for level in range(1, meta.levels + 1):
        for key in KEYS:
            stored = group[f"levels/{level}/{key}"][...]
            if zigzagged:
                assert stored.dtype == np.dtype(f"u{meta.detail_dtype.itemsize}")
                stored = unzigzag(stored, meta.detail_dtype)
            assert stored.dtype == meta.detail_dtype
            out[f"levels/{level}/{key}"] = stored
    if meta.levels:
        assert set(group["levels"].keys()) == {str(k) for k in range(1, meta.levels + 1)}
    assert set(group.keys()) == ({"approx", "levels"} if meta.levels else {"approx"})
    return out


def reference_arrays(dec) -> dict[str, np.ndarray]:
    out = {"approx": dec.approx}
    for level, bands in enumerate(dec.details, start=1):
        out.update({f"levels/{level}/{key}": band for key, band in bands.items()})
    return out


def chunk_files(store: Path, path: str, shape: tuple[int, ...], chunks: tuple[int, ...]) -> list[Path]:
    """The chunk files the regular grid of an array calls for (all must exist)."""
    grid = [range(-(-n // c)) for n, c in zip(shape, chunks)]
    files = [store / path / "c" / "/".join(map(str, index)) for index in itertools.product(*grid)]
    missing = [f for f in files if not f.is_file()]
    assert not missing, f"{path}: chunk files missing: {missing[:3]}"
    return files


def check_store(store: Path, data: np.ndarray, levels: int, meta, *, mode: str = "lossless") -> dict:
    """The whole comparison of one store with the reference; returns its arrays."""
    # the reference planned as the store was: a source of a narrow value span stores narrower details
    plan = haarvol.plan(data.shape, levels, data.dtype, mode=mode, channel_axis=channel_axis(data),
                        span=meta.detail_span)
    dec = decompose(data, plan)
    assert meta.levels == levels and meta.shape == data.shape and meta.dtype == data.dtype
    assert meta.channels == (data.shape[3] if data.ndim == 4 else 1) and meta.complete

    # 1. the coefficients, read with zarr-python
    got = store_arrays(store, meta)
    want = reference_arrays(dec)
    assert got.keys() == want.keys()
    for path in want:
        assert_bit_equal(got[path], want[path], path)

    # 2. refinement: level k equals the reference inverse; level 0 is the source
    opened = haarvol.open(str(store))
    for level in range(levels, -1, -1):
        expected = haarvol.inverse(dec, level)
        assert_bit_equal(opened.read(level), expected, f"refined level {level}")
    if mode == "lossless":
        assert_bit_equal(opened.read(0), data, "full resolution")

    # 3. level figures: error against the data, and the bytes of the level's chunk files
    assert [i.level for i in meta.level_info] == list(range(levels, -1, -1))
    on_disk = haarvol.open(str(store)).meta
    for info in meta.level_info:
        assert on_disk.level_info[levels - info.level] == info  # what was written is what was returned
        k = info.level
        factors = (1 << k,) * 3 + ((1,) if data.ndim == 4 else ())
        estimate = expand(haarvol.inverse(dec, k), data.shape, factors)
        stats = error_stats(data, estimate)
        assert info.shape == dec.plan.approx_shape(k)
        assert info.max_abs == stats.max_abs, k  # a max is the same in any order
        assert info.rmse == pytest.approx(stats.rmse, rel=1e-12, abs=0.0), k
        if math.isinf(stats.psnr) or math.isinf(info.psnr):
            assert info.psnr == stats.psnr, (k, info, stats)
        else:
            assert info.psnr == pytest.approx(stats.psnr, rel=1e-12), k
        if mode == "lossless" and k == 0:
            assert (info.max_abs, info.rmse, info.psnr) == (0.0, 0.0, math.inf)
        if k == levels:
            arrays = [("approx", dec.approx.shape, meta.chunks[-1])]
        else:
            arrays = [(f"levels/{k + 1}/{key}", dec.details[k][key].shape, meta.chunks[k]) for key in KEYS]
        size = sum(f.stat().st_size for path, shape, chunks in arrays for f in chunk_files(store, path, shape, chunks))
        assert info.stored_bytes == size, (k, info.stored_bytes, size)
    return got


# --- dtypes, levels, channels --------------------------------------------------------


@pytest.mark.parametrize("levels", [0, 1, 2, 3])
@pytest.mark.parametrize("name", list(SOURCES))
def test_store_equals_the_in_memory_transform(tmp_path: Path, name: str, levels: int) -> None:
    data, source = make_source(tmp_path, name)
    store = tmp_path / "store.zarr"
    meta = haarvol.encode(source, store, levels=levels)
    check_store(store, data, levels, meta)
    if data.ndim == 4:  # one chunk per channel: the channel axis of every chunk shape is 1
        assert all(c[-1] == 1 for c in meta.chunks)
        assert zarr.open_group(str(store), mode="r")["approx"].chunks[-1] == 1


@pytest.mark.parametrize("name", ["uint8", "float32_specials", "rgba_volb"])
def test_average_mode_store_equals_the_in_memory_transform(tmp_path: Path, name: str) -> None:
    data, source = make_source(tmp_path, name)
    if name == "float32_specials":  # average mode is float64 arithmetic: keep the data finite
        data = np.nan_to_num(data, nan=1.0, posinf=2.0, neginf=-2.0)
        np.save(source, data)
    store = tmp_path / "avg.zarr"
    meta = haarvol.encode(source, store, levels=2, mode="average")
    assert meta.approx_dtype == meta.detail_dtype == np.float64
    check_store(store, data, 2, meta, mode="average")


# --- brick sizes -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "shape, levels, chunks, many_bricks",
    [
        # bricks of 8 (every level coarse; 11*9*6 = 594 bricks, partial ones on every edge),
        # 32 (level 1 fine), 64 (levels 1 and 2 fine), the default (one brick, all fine)
        ((83, 71, 45), 3, [4, 16, 32, None], 4),
        # bricks of 128: every level fine, the approximation too, 2 bricks along z; then 32 and 16
        ((150, 40, 33), 3, [64, 16, 8], 8),
        # 2 levels: bricks of 4 (12*10*7 = 840 bricks), 24, 40
        ((45, 38, 27), 2, [2, 12, 20], 2),
    ],
)
def test_brick_sizes_give_identical_stores(tmp_path: Path, shape, levels, chunks, many_bricks) -> None:
    data = shepp_logan(shape, noise_hu=30.0, seed=sum(shape))
    source = tmp_path / "ct.npy"
    np.save(source, data)
    plan = haarvol.plan(shape, levels, data.dtype)
    first = None
    kinds = set()
    for chunk in chunks:
        store = tmp_path / f"s{chunk}.zarr"
        meta = haarvol.encode(source, store, levels=levels, chunk=chunk)
        if chunk is not None:
            assert meta.brick == 2 * chunk
        if chunk == many_bricks:
            bricks = math.prod(-(-n // meta.brick) for n in shape)
            assert bricks >= 64 and all(n % meta.brick for n in shape), (bricks, meta.brick)
        arrays = check_store(store, data, levels, meta)
        # chunk shapes: a fine level's chunk is the brick's share (S / 2**k), a coarse one up
        # to 64 per axis; zarr-python sees the same chunk shapes
        group = zarr.open_group(str(store), mode="r")
        for k in range(1, levels + 2):
            level = min(k, levels)
            edge = meta.brick >> level
            fine = edge >= 16
            kinds.add(fine)
            want = (edge,) * 3 if fine else tuple(min(64, n) for n in plan.approx_shape(level))
            assert meta.chunks[k - 1] == want, (chunk, k, meta.chunks)
            name = "approx" if k == levels + 1 else f"levels/{k}/ddd"
            assert group[name].chunks == want
        if first is None:
            first = arrays
        else:
            for path in first:
                assert_bit_equal(arrays[path], first[path], f"chunk={chunk} {path}")
    assert kinds == {True, False}  # both fine and coarse levels were exercised


# --- the real sample --------------------------------------------------------------------


def test_lossless_store_of_the_sample_beats_blosc_on_the_raw_volume(tmp_path: Path) -> None:
    numcodecs = pytest.importorskip("numcodecs")
    data = np.asarray(haarvol.io.open_volume(SAMPLE)[...])
    assert data.shape == (181, 217, 181) and data.dtype == np.uint8
    store = tmp_path / "colin.zarr"
    meta = haarvol.encode(SAMPLE, store)
    assert meta.levels >= 3
    check_store(store, data, meta.levels, meta)
    total = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())  # metadata included
    chunks = sum(i.stored_bytes for i in meta.level_info)
    raw = len(numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE).encode(data.tobytes()))
    ratio = total / raw
    print(f"\ncolin27: store {total} B ({chunks} B of chunks, {meta.levels} levels) vs Blosc(zstd,5,shuffle) "
          f"on the raw volume {raw} B: ratio {ratio:.3f} (raw volume {data.nbytes} B)")
    assert chunks < total < raw


# --- refusals --------------------------------------------------------------------------


def test_encode_refuses_an_existing_store_without_overwrite(tmp_path: Path) -> None:
    data = shepp_logan((19, 22, 17))
    source = tmp_path / "a.npy"
    np.save(source, data)
    store = tmp_path / "s.zarr"
    haarvol.encode(source, store, levels=2)
    before = {p: p.read_bytes() for p in store.rglob("*") if p.is_file()}
    np.save(source, data[::-1].copy())
    with pytest.raises(InvalidInputError, match=r"already exists.*overwrite"):
        haarvol.encode(source, store, levels=1)
    assert {p: p.read_bytes() for p in store.rglob("*") if p.is_file()} == before  # untouched
    assert_bit_equal(haarvol.open(str(store)).read(0), data, "the old store")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InvalidInputError, match="already exists"):
        haarvol.encode(source, tmp_path / "empty", levels=1)
    meta = haarvol.encode(source, store, levels=1, overwrite=True)
    assert meta.levels == 1
    check_store(store, data[::-1].copy(), 1, meta)
    assert not (store / "levels" / "2").exists()  # nothing left of the old store


@pytest.mark.parametrize("levels, chunk", [(3, 6), (3, 2), (3, 0), (3, -4), (2, 3), (1, 0)])
def test_encode_refuses_a_bad_chunk(tmp_path: Path, levels: int, chunk: int) -> None:
    source = tmp_path / "a.npy"
    np.save(source, shepp_logan((19, 22, 17)))
    store = tmp_path / "s.zarr"
    unit = max(1, 1 << (levels - 1))
    with pytest.raises(InvalidInputError, match=rf"--chunk {chunk}\b.*multiple of .*\b{unit} for {levels} levels"):
        haarvol.encode(source, store, levels=levels, chunk=chunk)
    assert not store.exists()


@pytest.mark.parametrize("levels, chunk, budget", [(3, None, 1 << 20), (7, None, 15 << 20), (3, 64, 15 << 20),
                                                   (2, 32, 1 << 20)])
def test_encode_refuses_a_budget_too_small_for_the_levels(tmp_path: Path, levels, chunk, budget) -> None:
    source = tmp_path / "a.npy"
    np.save(source, np.zeros((130, 20, 20), np.uint8))
    store = tmp_path / "s.zarr"
    brick = 2 * chunk if chunk else max(64, 1 << levels)
    with pytest.raises(InvalidInputError, match=rf"{levels} levels need bricks of {brick}\^3.*memory budget.*"
                                                r"--memory-budget"):
        haarvol.encode(source, store, levels=levels, chunk=chunk, budget=budget)
    assert not store.exists()
    # just enough: the bricks' working set (8 bytes per voxel here) plus the quarter of the
    # budget the source's page cache takes
    haarvol.encode(source, store, levels=levels, chunk=chunk, budget=brick**3 * 8 * 4 // 3 + 4)


def test_encode_refuses_bad_levels_and_mode(tmp_path: Path) -> None:
    source = tmp_path / "a.npy"
    np.save(source, np.zeros((9, 5, 3), np.uint8))  # max_levels = 4
    with pytest.raises(LevelError, match="levels=5"):
        haarvol.encode(source, tmp_path / "s.zarr", levels=5)
    with pytest.raises(InvalidInputError, match="mode"):
        haarvol.encode(source, tmp_path / "t.zarr", mode="lossy")
    with pytest.raises(HaarvolError, match="no such file"):
        haarvol.encode(tmp_path / "missing.npy", tmp_path / "u.zarr")
    assert not any((tmp_path / n).exists() for n in ("s.zarr", "t.zarr", "u.zarr"))
    meta = haarvol.encode(source, tmp_path / "v.zarr", levels=4)
    assert meta.level_info[0].shape == (1, 1, 1)
    json.loads((tmp_path / "v.zarr" / "zarr.json").read_text())


def test_psnr_of_minus_infinity_survives_the_store(tmp_path: Path) -> None:
    """Float data whose finite values are all equal (peak 0) next to an infinity: level 1
    differs from the data (rmse > 0), so error_stats gives -inf dB; the store must not
    report +inf, which means "exact"."""
    data = np.full((4, 4, 4), 5.0, np.float32)
    data[0, 0, 0] = np.inf
    np.save(tmp_path / "f.npy", data)
    haarvol.encode(tmp_path / "f.npy", tmp_path / "f.zarr", levels=1)
    estimate = expand(haarvol.inverse(haarvol.forward(data, 1), 1), data.shape, (2, 2, 2))
    stats = error_stats(data, estimate)
    assert stats.rmse > 0 and stats.psnr == -math.inf
    stored = haarvol.open(str(tmp_path / "f.zarr")).level_info(1)
    assert stored.rmse == pytest.approx(stats.rmse)
    assert stored.psnr == stats.psnr


@pytest.mark.parametrize("kind", ["nifti file", "folder of notes", "other zarr group"])
def test_overwrite_replaces_only_a_haarvol_store(tmp_path: Path, kind: str) -> None:
    """``overwrite=True`` deletes only what haarvol made: a NIfTI file, a folder holding
    the user's notes or someone else's zarr group at the target survive, byte for byte."""
    data = shepp_logan((19, 22, 17))
    source = tmp_path / "a.npy"
    np.save(source, data)
    target = tmp_path / "target"
    if kind == "nifti file":
        target.write_bytes(b"\x5c\x01" + bytes(346))
    else:
        target.mkdir()
        (target / "notes.txt").write_text("my notes")
        if kind == "other zarr group":
            (target / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group", "attributes": {}}')
    before = {p: p.read_bytes() for p in [target, *target.rglob("*")] if p.is_file()}
    for overwrite in (False, True):
        what = "a file of 348 bytes" if kind == "nifti file" else "a folder of"
        with pytest.raises(InvalidInputError, match=rf"not a haarvol store: {what}.*choose another path") as caught:
            haarvol.encode(source, target, levels=1, overwrite=overwrite)
        assert "--overwrite" not in str(caught.value)
    assert {p: p.read_bytes() for p in [target, *target.rglob("*")] if p.is_file()} == before
    assert not list(tmp_path.glob(".target.*"))  # no skeleton left beside it


def test_overwrite_encodes_into_an_empty_folder(tmp_path: Path) -> None:
    data = shepp_logan((19, 22, 17))
    source = tmp_path / "a.npy"
    np.save(source, data)
    (tmp_path / "empty").mkdir()
    meta = haarvol.encode(source, tmp_path / "empty", levels=1, overwrite=True)
    check_store(tmp_path / "empty", data, 1, meta)

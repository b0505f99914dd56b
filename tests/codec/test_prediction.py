"""Cross-level prediction in haarvol-coef stores (issue #10 part 2): detail arrays hold
``detail - P`` (P from the level's approximation, local to each brick share, modulo the
detail dtype's width) and every read — full, region of interest at any level, lossy,
multichannel, over HTTP — returns exactly what the store without prediction returns."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CODEC_NAME, CoefCodec
from haarvol.codecs.registry import codec_from_dict
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.vol import create_vol
from haarvol.store.serve import serve_in_thread
from haarvol.stream import refine as stream
from haarvol.stream.refine import HaarStore
from haarvol.transform.haar import to_work_domain
from haarvol.transform.plan import subband_keys
from haarvol.transform.prediction import predicts
from haarvol.volume.phantom import shepp_logan

pytest.importorskip("zarr")

PREDICT, PLAIN = CoefCodec(predict=True), CoefCodec(predict=False)
# (70, 45, 51) with 3 levels and 32-voxel bricks: 3 x 2 x 2 bricks, odd far edges,
# level 1 chunked per brick share (16), levels 2 and 3 in coordinator-written chunks
SHAPE, LEVELS, CHUNK = (70, 45, 51), 3, 16
ROIS = [
    ((5, 37), (3, 30), (31, 33)),      # unaligned, across the brick faces z = 32, x = 32
    ((69, 70), (44, 45), (50, 51)),    # the last voxel: the volume's odd far corner
    ((31, 34), (0, 45), (17, 18)),    # a thin slab across a brick face
    ((0, 1), (31, 33), (0, 51)),       # the near face
]


def textured(shape: tuple[int, ...], dtype: np.dtype, seed: int) -> np.ndarray:
    """Smooth ramps and blobs plus noise: data the prediction changes a lot."""
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64) for n in shape[:3]), indexing="ij")
    base = 60 + 40 * np.sin(z / 7) * np.cos(y / 5) + x * 1.5 + 30 * ((z - 30) ** 2 + (y - 20) ** 2 < 150)
    return np.clip(base + rng.normal(0, 3, base.shape), 0, 255).astype(dtype)


def encode_pair(tmp: Path, data: np.ndarray, name: str, **options) -> tuple[HaarStore, HaarStore]:
    source = tmp / f"{name}.npy"
    np.save(source, data)
    stores = []
    for codec in (PREDICT, PLAIN):
        path = tmp / f"{name}-{codec.predict}.zarr"
        haarvol.encode(source, path, codec=codec, **options)
        stores.append(haarvol.open(str(path)))
    assert stores[0].meta.codec.predict and not stores[1].meta.codec.predict
    return stores[0], stores[1]


def assert_same_refinement(a: HaarStore, b: HaarStore, level: int, **request) -> None:
    """Every LevelResult of the two stores: same level, position, shape and values."""
    got, want = list(a.refine(a.request(level, **request))), list(b.refine(b.request(level, **request)))
    assert [r.level for r in got] == [r.level for r in want] == list(range(a.levels, level - 1, -1))
    for g, w in zip(got, want):
        assert g.lo == w.lo and g.data.shape == w.data.shape and g.data.dtype == w.data.dtype, (request, g.level)
        assert g.data.tobytes() == w.data.tobytes(), (request, g.level)


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> tuple[np.ndarray, HaarStore, HaarStore]:
    tmp = tmp_path_factory.mktemp("predict")
    data = textured(SHAPE, np.uint8, 1)
    predicted, plain = encode_pair(tmp, data, "tex", levels=LEVELS, chunk=CHUNK)
    return data, predicted, plain


def test_full_and_roi_reads_at_every_level_equal_the_unpredicted_store(pair) -> None:
    data, predicted, plain = pair
    assert predicted.meta.brick == 2 * CHUNK
    np.testing.assert_array_equal(predicted.read(0), data)
    for level in range(LEVELS + 1):
        assert_same_refinement(predicted, plain, level)
        for roi in ROIS:
            assert_same_refinement(predicted, plain, level, roi=roi)
    # the held margin stays inside the region's bricks: level 1's chunks (one per brick)
    # are of those bricks only, and a region of whole bricks reads what it reads unpredicted
    brick = predicted.meta.brick
    for roi in ROIS + [((32, 64), (0, 32), (32, 51))]:
        fetched = []
        for store in (predicted, plain):
            fresh = haarvol.open(store.url)
            fresh.read(0, roi=roi)
            fetched.append(set(fresh.reader.stats.keys))
        assert fetched[0] >= fetched[1], roi
        allowed = set(itertools.product(*(range(a // brick, -(-b // brick)) for a, b in roi)))
        level1 = {tuple(int(i) for i in key.split("/")[-3:]) for key in fetched[0] if key.startswith("levels/1/")}
        assert level1 and level1 <= allowed, roi
    assert fetched[0] == fetched[1]  # the last region is one whole brick
    # the prediction is really in the store, and pays on this data
    residual = predicted.reader.read_box(1, "aad", (0, 0, 0), (35, 23, 25))
    detail = plain.reader.read_box(1, "aad", (0, 0, 0), (35, 23, 25))
    assert not np.array_equal(residual, detail)
    assert np.abs(residual.astype(np.int64)).sum() < 0.9 * np.abs(detail.astype(np.int64)).sum()


def test_many_slabs_per_inverse_cycle(pair, monkeypatch) -> None:
    """A slab's prediction reads the approximation rows on both sides of it."""
    _, predicted, plain = pair
    monkeypatch.setattr(stream, "_SLAB_VOXELS", 300)
    refinement = predicted.refine(predicted.request(0, roi=ROIS[0]))
    assert len(refinement._slabs(1)) > 4
    assert_same_refinement(predicted, plain, 0, roi=ROIS[0])
    assert_same_refinement(predicted, plain, 0)


def reference_prediction(approx: np.ndarray, key: str) -> np.ndarray:
    """P of one brick share, written from docs/FORMAT.md ("Cross-level prediction"):
    edge-replicated neighbours, the limiter per 'd' axis in axis order, then the shift."""
    x = approx.astype(np.int64)
    for axis, letter in enumerate(key):
        if letter != "d":
            continue
        padded = np.pad(x, [(1, 1) if a == axis else (0, 0) for a in range(x.ndim)], mode="edge")
        n = x.shape[axis]
        before, centre, after = (np.take(padded, np.arange(s, s + n), axis=axis) for s in (0, 1, 2))
        left, right = before - centre, centre - after
        same = (np.sign(left) == np.sign(right)) & (left != 0)
        x = np.where(same, np.sign(left) * np.minimum(np.abs(before - after),
                                                      4 * np.minimum(np.abs(left), np.abs(right))), 0)
    shift = 2 * key.count("d")
    return (x + (1 << (shift - 1))) >> shift


def expected_residuals(data: np.ndarray, levels: int, brick: int) -> dict[tuple[int, str], np.ndarray]:
    """Every level's stored arrays: whole-volume details minus P per brick share."""
    dec = haarvol.forward(data, levels)
    out = {}
    for level, bands in enumerate(dec.details, start=1):
        approx = to_work_domain(haarvol.inverse(dec, level), dec.plan)
        share = brick >> level
        for key, band in bands.items():
            residual = band.copy()
            for corner in np.ndindex(*(-(-n // share) for n in approx.shape[:3])):
                box = tuple(slice(c * share, (c + 1) * share) for c in corner)
                target = residual[box]
                if target.size:
                    p = reference_prediction(approx[box], key)[tuple(slice(0, n) for n in target.shape)]
                    target -= p.astype(band.dtype)  # wraps, as the format says
            out[(level, key)] = residual
    return out


@pytest.mark.parametrize("dtype", ["u1", "i8"])
def test_an_independent_implementation_of_p_gives_the_stored_residuals(tmp_path: Path, dtype: str) -> None:
    if dtype == "u1":
        data = textured(SHAPE, np.uint8, 2)
    else:  # full-range values: every 64-bit difference of the prediction wraps somewhere
        rng = np.random.default_rng(5)
        info = np.iinfo(np.int64)
        data = rng.integers(info.min, info.max, SHAPE, dtype=np.int64, endpoint=True)
        data[:20, :20, :20] = np.where(np.indices((20, 20, 20)).sum(0) % 2, info.max, info.min)
        data[40:, 20:, :30] = (np.arange(30) * (1 << 58)).astype(np.int64)  # a wrapping ramp
    np.save(tmp_path / "v.npy", data)
    meta = haarvol.encode(tmp_path / "v.npy", tmp_path / "v.zarr", levels=LEVELS, chunk=CHUNK, codec=PREDICT)
    store = haarvol.open(str(tmp_path / "v.zarr"))
    for (level, key), want in expected_residuals(data, LEVELS, meta.brick).items():
        got = store.reader.read_box(level, key, (0, 0, 0), want.shape)
        assert got.dtype == want.dtype and np.array_equal(got, want), (level, key)
    assert store.read(0).tobytes() == data.tobytes()


def extremes(dtype: np.dtype, shape: tuple[int, ...], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dtype.kind == "f":
        data = (rng.standard_normal(shape) * 1e3).astype(dtype)
        flat = data.reshape(-1)
        info = np.finfo(dtype)
        flat[:8] = [np.nan, np.inf, -np.inf, -0.0, info.tiny / 4, info.max, -info.max, info.tiny]
        flat[8:200:2] = info.max
        flat[9:200:2] = -info.max
        return data
    info = np.iinfo(dtype)
    data = rng.integers(info.min, info.max, shape, dtype=dtype, endpoint=True)
    half = data[: shape[0] // 2]
    half[...] = np.array([info.min, info.max], dtype)[np.indices(half.shape).sum(0) % 2]  # a checkerboard
    return data


@pytest.mark.parametrize("dtype", ["u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8"])
def test_every_detail_dtype_is_bit_exact(tmp_path: Path, dtype: str) -> None:
    """int16 / int32 / int64 details (float sources through their bit map), extremes and
    wrap-around included: full reads, one region at level 0, every level against the
    store without prediction."""
    data = extremes(np.dtype(dtype), (21, 18, 19), int(np.dtype(dtype).itemsize))
    predicted, plain = encode_pair(tmp_path, data, "x", levels=2, chunk=4)
    assert predicted.read(0).tobytes() == data.tobytes()
    roi = ((3, 20), (7, 18), (0, 9))
    assert predicted.read(0, roi=roi).tobytes() == data[3:20, 7:18, 0:9].tobytes()
    assert_same_refinement(predicted, plain, 0, roi=roi)


def test_multichannel_stores(tmp_path: Path) -> None:
    rgba = np.stack([textured((37, 34, 33), np.uint8, c) for c in range(4)], axis=-1)
    with create_vol(tmp_path / "rgba.volb", rgba.shape) as writer:
        writer.write_box((0, 0, 0), rgba)
    stores = []
    for codec in (PREDICT, PLAIN):
        haarvol.encode(tmp_path / "rgba.volb", tmp_path / f"{codec.predict}.zarr", levels=2, chunk=8, codec=codec)
        stores.append(haarvol.open(str(tmp_path / f"{codec.predict}.zarr")))
    np.testing.assert_array_equal(stores[0].read(0, channels=[2, 0]), rgba[..., [2, 0]])
    for level in (0, 1):
        assert_same_refinement(*stores, level, roi=((13, 30), (2, 17), (15, 33)), channels=[3, 1])
    assert_same_refinement(*stores, 0)


def test_lossy_stores_predict_their_indices(tmp_path: Path) -> None:
    data = shepp_logan((40, 36, 34), noise_hu=10.0)
    predicted, plain = encode_pair(tmp_path, data, "ct", max_error=3.0, levels=2, chunk=8)
    assert predicted.meta.quantizer is not None
    assert np.abs(predicted.read(0).astype(np.int64) - data).max() <= 3
    for level in (0, 1, 2):
        assert_same_refinement(predicted, plain, level, roi=((9, 31), (17, 36), (0, 5)))
    assert_same_refinement(predicted, plain, 0)


def test_http_reads(pair) -> None:
    data, predicted, _ = pair
    server, url = serve_in_thread(predicted.url)
    try:
        remote = haarvol.open(url, timeout=10.0)
        assert remote.meta.codec == PREDICT
        roi = ROIS[0]
        got = remote.read(0, roi=roi)
        np.testing.assert_array_equal(got, data[tuple(slice(a, b) for a, b in roi)])
        np.testing.assert_array_equal(remote.read(1), predicted.read(1))
    finally:
        server.shutdown()
        server.server_close()


def test_a_corrupted_detail_chunk_is_a_format_error(tmp_path: Path, pair) -> None:
    import shutil

    _, predicted, _ = pair
    copy = tmp_path / "damaged.zarr"
    shutil.copytree(predicted.url, copy)
    chunk = copy / "levels/1/dad/c/1/0/1"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    chunk.write_bytes(bytes(raw))
    store = haarvol.open(str(copy))
    with pytest.raises(FormatError, match="levels/1/dad/c/1/0/1"):
        store.read(0, roi=((40, 41), (3, 4), (40, 41)))
    store.read(0, roi=((0, 5), (0, 5), (0, 5)))  # the other bricks still read


def test_codec_field_and_stores_without_it(tmp_path: Path, edit_root) -> None:
    assert CoefCodec.from_dict(PREDICT.to_dict()) == PREDICT and PREDICT.to_dict()["predict"] is True
    assert CoefCodec.from_dict({"name": CODEC_NAME, "rate_fast": 5, "rate_slow": 8}).predict is False
    with pytest.raises(InvalidInputError, match="predict"):
        CoefCodec(predict=1)
    with pytest.raises(FormatError, match="predict"):
        codec_from_dict({"name": CODEC_NAME, "predict": "yes"})
    # a store written before the field existed: no "predict" key, details stored as they are
    data = textured((20, 19, 18), np.uint8, 4)
    np.save(tmp_path / "v.npy", data)
    haarvol.encode(tmp_path / "v.npy", tmp_path / "old.zarr", levels=2, codec=PLAIN)
    edit_root(tmp_path / "old.zarr", lambda attrs: attrs["codec"].pop("predict"), sealed=False)
    old = haarvol.open(str(tmp_path / "old.zarr"))
    assert old.meta.codec.predict is False
    np.testing.assert_array_equal(old.read(0), data)


def test_average_mode_and_blosc_stores_never_predict(tmp_path: Path) -> None:
    """Float64 details would not undo exactly: an average-mode store keeps its details
    whatever predict says (its chunks are those of predict=False); Blosc has no predict."""
    assert not predicts(PREDICT.predict, "average") and not predicts(StoreCodec().predict, "lossless")
    assert predicts(PREDICT.predict, "lossless") and not predicts(PLAIN.predict, "lossless")
    data = shepp_logan((24, 20, 22), noise_hu=5.0)
    predicted, plain = encode_pair(tmp_path, data, "avg", levels=2, mode="average")
    for key in subband_keys(3):
        chunks = sorted(p.relative_to(predicted.url) for p in Path(predicted.url, f"levels/1/{key}/c").rglob("*")
                        if p.is_file())
        assert chunks and all((Path(predicted.url) / c).read_bytes() == (Path(plain.url) / c).read_bytes()
                              for c in chunks)
    assert_same_refinement(predicted, plain, 0, roi=((3, 17), (0, 9), (11, 22)))

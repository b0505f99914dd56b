"""The progressive reader: which chunks a request reads, what it returns, how it steps.

The chunks a request must read are computed here from the chunk shapes in the store's
metadata and the region propagated per level, independently of the reader:

    box at level j        = [lo >> j, ceil(hi / 2**j)), clipped to level j's shape
    approximation (L)     = the chunks of the box at level L
    subband of level j    = the chunks of the box at level j, its 'd' axes clipped to
                            floor(parent_len / 2) (parent = level j - 1), for j = L .. k + 1

and compared with the keys the reader fetched (a fresh store object each time, so the
cache is cold). Every result is compared with a crop of :func:`haarvol.inverse`.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

import haarvol
import haarvol.stream.refine
from haarvol.errors import HaarvolError
from haarvol.io.sources.vol import create_vol
from haarvol.volume.phantom import shepp_logan

pytest.importorskip("zarr")

KEYS = tuple("".join(k) for k in itertools.product("ad", repeat=3))[1:]


def ceil_div(a: int, b: int) -> int:
    return -(-a // b)


class Fixture:
    """A source array, its store, and its reference decomposition."""

    def __init__(self, tmp: Path, name: str, data: np.ndarray, levels: int, chunk: int,
                 spacing: tuple[float, float, float] | None = None) -> None:
        self.data = data
        if data.ndim == 4 or spacing is not None:
            source = tmp / f"{name}.{'volb' if data.ndim == 4 else 'vols'}"
            with create_vol(source, data.shape, spacing=spacing) as writer:
                writer.write_box((0, 0, 0), data)
        else:
            source = tmp / f"{name}.npy"
            np.save(source, data)
        self.url = str(tmp / f"{name}.zarr")
        self.meta = haarvol.encode(source, self.url, levels=levels, chunk=chunk)
        self.levels = levels
        self.dec = haarvol.forward(data, levels, channel_axis=-1 if data.ndim == 4 else None)
        self.inverse = {k: haarvol.inverse(self.dec, k) for k in range(levels + 1)}
        self.root = Path(self.url)

    def open(self, **kwargs) -> haarvol.stream.refine.HaarStore:
        return haarvol.open(self.url, **kwargs)


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> dict[str, Fixture]:
    tmp = tmp_path_factory.mktemp("stream")
    rng = np.random.default_rng(11)
    ct = shepp_logan((150, 131, 97), noise_hu=20.0, seed=5)
    rgba = np.stack([rng.integers(0, 256, (40, 52, 37)) for _ in range(4)], axis=-1).astype(np.uint8)
    return {
        # bricks of 64: levels 1 and 2 fine (3x3x2 chunks each), level 3 and approx coarse
        "ct3": Fixture(tmp, "ct3", ct, 3, 32),
        # bricks of 64 with 2 levels: the approximation itself is chunked 3x3x2
        "ct2": Fixture(tmp, "ct2", ct, 2, 32),
        # bricks of 32: level 1 fine in 2x2x2 chunks per channel, one chunk per channel
        "rgba": Fixture(tmp, "rgba", rgba, 2, 16),
        # anisotropic spacing (from the .hdr sidecar), 4 levels
        "aniso": Fixture(tmp, "aniso", rng.integers(0, 256, (45, 70, 90), dtype=np.uint8), 4, 16,
                         spacing=(2.0, 1.5, 0.5)),
    }


# --- the independent expectation ----------------------------------------------------------


def level_box(fx: Fixture, lo, hi, j: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    shape = [ceil_div(n, 1 << j) for n in fx.data.shape[:3]]
    return (tuple(a >> j for a in lo), tuple(min(ceil_div(b, 1 << j), n) for b, n in zip(hi, shape)))


def expected_keys(fx: Fixture, lo, hi, target: int, channels=None) -> list[str]:
    meta = fx.meta
    L = meta.levels
    if fx.data.ndim == 4:
        channels = list(range(fx.data.shape[3])) if channels is None else list(channels)
    keys: list[str] = []

    def add(path: str, blo, bhi, chunk) -> None:
        if any(b <= a for a, b in zip(blo, bhi)):
            return
        grid = [range(a // c, ceil_div(b, c)) for a, b, c in zip(blo, bhi, chunk[:3])]
        for index in itertools.product(*grid):
            if channels is None:
                keys.append(f"{path}/c/" + "/".join(map(str, index)))
            else:
                assert chunk[3] == 1  # one channel per chunk
                keys.extend(f"{path}/c/" + "/".join(map(str, index + (c,))) for c in channels)

    add("approx", *level_box(fx, lo, hi, L), meta.chunks[-1])
    for j in range(L, target, -1):
        blo, bhi = level_box(fx, lo, hi, j)
        parent = [ceil_div(n, 1 << (j - 1)) for n in fx.data.shape[:3]]
        for key in KEYS:
            dhi = tuple(h if letter == "a" else min(h, n // 2) for h, n, letter in zip(bhi, parent, key))
            add(f"levels/{j}/{key}", blo, dhi, meta.chunks[j - 1])
    return keys


def crop(fx: Fixture, lo, hi, level: int, channels=None) -> np.ndarray:
    blo, bhi = level_box(fx, lo, hi, level)
    out = fx.inverse[level][tuple(slice(a, b) for a, b in zip(blo, bhi))]
    return out if channels is None else out[..., list(channels)]


def assert_same(got: np.ndarray, want: np.ndarray, what: str) -> None:
    assert got.shape == want.shape and got.dtype == want.dtype, (what, got.shape, want.shape, got.dtype, want.dtype)
    bad = np.count_nonzero(got != want)
    assert bad == 0, f"{what}: {bad} of {got.size} voxels differ"


def rois(shape, rng, count: int) -> list[tuple[tuple[int, int], ...]]:
    out = [tuple((0, n) for n in shape),                     # everything
           tuple((n - 1, n) for n in shape),                 # the last voxel (odd edges)
           tuple((0, 1) for _ in shape),                     # the first voxel
           tuple((n // 2 - 1, n // 2 + 2) for n in shape),   # straddling the middle
           ((0, shape[0]), (shape[1] - 5, shape[1]), (3, 4))]  # a slab along an edge
    for _ in range(count):
        box = []
        for n in shape:
            a = int(rng.integers(0, n))
            box.append((a, int(rng.integers(a + 1, min(n, a + n // 2) + 1))))
        out.append(tuple(box))
    return out


# --- which chunks, and what comes back ------------------------------------------------------


@pytest.mark.parametrize("name", ["ct3", "ct2", "rgba", "aniso"])
def test_roi_reads_exactly_the_chunks_it_intersects(stores, name: str) -> None:
    fx = stores[name]
    rng = np.random.default_rng(len(name))
    shape = fx.data.shape[:3]
    all_chunks = {str(p.relative_to(fx.root)) for p in fx.root.rglob("*") if p.is_file() and p.name != "zarr.json"}
    fewer = 0
    for roi in rois(shape, rng, 6):
        lo, hi = tuple(a for a, _ in roi), tuple(b for _, b in roi)
        for target in range(fx.levels, -1, -1):
            store = fx.open()  # a cold cache
            request = store.request(target, roi=roi)
            assert (request.level, request.lo, request.hi) == (target, lo, hi)
            results = list(store.refine(request))
            want = expected_keys(fx, lo, hi, target)
            got = store.reader.stats.keys
            assert len(got) == len(set(got)), f"{roi} level {target}: a chunk was fetched twice"
            assert sorted(got) == sorted(want), (roi, target, sorted(set(got) ^ set(want))[:5])
            assert set(got) <= all_chunks
            fetched = sum((fx.root / key).stat().st_size for key in want)
            assert store.reader.stats.bytes_fetched == fetched
            assert (results[-1].bytes_fetched, results[-1].chunks_read) == (fetched, len(want))
            fewer += len(want) < len(expected_keys(fx, (0, 0, 0), shape, target))
            # every level on the way, coarse to fine, equals the crop of the reference
            assert [r.level for r in results] == list(range(fx.levels, target - 1, -1))
            for r in results:
                assert_same(r.data, crop(fx, lo, hi, r.level), f"{name} {roi} level {r.level}")
                assert r.lo == level_box(fx, lo, hi, r.level)[0]
                assert r.stored == store.level_info(r.level)
            assert_same(fx.open().read(target, roi=roi), crop(fx, lo, hi, target), f"read {roi} {target}")
    assert fewer >= 8  # many requests read only part of the store


def test_roi_at_full_resolution_equals_the_source(stores) -> None:
    fx = stores["ct3"]
    rng = np.random.default_rng(3)
    for roi in rois(fx.data.shape, rng, 10):
        got = fx.open().read(0, roi=roi)
        assert_same(got, fx.data[tuple(slice(a, b) for a, b in roi)], f"{roi}")
    # a roi reaching past the volume is clipped to it
    assert_same(fx.open().read(0, roi=((-5, 3), (120, 500), (90, 97))), fx.data[0:3, 120:, 90:], "clipped")


@pytest.mark.parametrize("channels", [(2,), (0, 3), (3, 1), (0, 1, 2, 3)])
def test_a_channel_subset_reads_only_its_chunks(stores, channels) -> None:
    fx = stores["rgba"]
    assert all(c[-1] == 1 for c in fx.meta.chunks)
    roi = ((5, 31), (0, 52), (17, 37))
    lo, hi = (5, 0, 17), (31, 52, 37)
    for target in range(fx.levels, -1, -1):
        store = fx.open()
        results = list(store.refine(store.request(target, roi=roi, channels=channels)))
        got = store.reader.stats.keys
        assert sorted(got) == sorted(expected_keys(fx, lo, hi, target, channels))
        assert {int(k.rsplit("/", 1)[1]) for k in got} == set(channels)
        everything = len(expected_keys(fx, lo, hi, target))
        assert len(got) * 4 == everything * len(channels)
        for r in results:
            assert_same(r.data, crop(fx, lo, hi, r.level, channels), f"channels {channels} level {r.level}")
        if target == 0:
            assert_same(results[-1].data, fx.data[5:31, :, 17:][..., list(channels)], "source channels")
    store = fx.open()
    for bad in [(4,), (-1,), ()]:
        with pytest.raises(HaarvolError, match="channels"):
            store.request(0, channels=bad)


def test_world_roi_maps_through_the_spacing(stores) -> None:
    fx = stores["aniso"]
    store = fx.open()
    assert store.spacing == (2.0, 1.5, 0.5)
    cases = [((10.0, 31.0), (3.0, 60.0), (0.25, 20.75)),
             ((0.0, 88.0), (0.0, 103.5), (0.0, 44.5)),   # the whole volume, last voxel centres
             ((-4.0, 1.0), (99.0, 500.0), (44.4, 44.6))]  # past the edges: clipped
    for world in cases:
        request = store.request(0, world_roi=world)
        # voxel i sits at i * spacing: a world box [a, b] needs voxels floor(a/s) .. ceil(b/s)
        lo = tuple(max(0, math.floor(a / s)) for (a, _), s in zip(world, store.spacing))
        hi = tuple(min(n, math.ceil(b / s) + 1) for (_, b), s, n in zip(world, store.spacing, fx.data.shape))
        assert (request.lo, request.hi) == (lo, hi), world
        # every voxel whose centre lies in the world box is inside the request
        for (a, b), s, l, h, n in zip(world, store.spacing, request.lo, request.hi, fx.data.shape):
            inside = [i for i in range(n) if a <= i * s <= b]
            assert not inside or (l <= inside[0] and inside[-1] < h)
        opened = fx.open()
        got = opened.read(request=opened.request(0, world_roi=world))
        assert_same(got, fx.data[tuple(slice(a, b) for a, b in zip(lo, hi))], f"world {world}")
    assert (store.request(0, world_roi=cases[1]).lo, store.request(0, world_roi=cases[1]).hi) == \
        ((0, 0, 0), fx.data.shape)
    with pytest.raises(HaarvolError, match="not both"):
        store.request(0, roi=((0, 1),) * 3, world_roi=((0, 1),) * 3)
    with pytest.raises(HaarvolError, match="does not intersect"):
        store.request(0, world_roi=((1000.0, 2000.0), (0, 1), (0, 1)))


def test_camera_chooses_the_coarsest_level_no_finer_than_a_pixel(stores) -> None:
    fx = stores["aniso"]
    store = fx.open()
    voxel = max(store.spacing)
    rng = np.random.default_rng(8)
    seen = set()
    for _ in range(300):
        distance = float(np.exp(rng.uniform(np.log(5.0), np.log(5e4))))
        fov = float(rng.uniform(10.0, 120.0))
        viewport = int(rng.integers(64, 4097))
        pixel = 2.0 * distance * math.tan(math.radians(fov) / 2.0) / viewport
        ratio = pixel / voxel
        if ratio > 0.5 and abs(math.log2(ratio) - round(math.log2(ratio))) < 1e-6:
            continue  # too close to a boundary to tell by float arithmetic
        want = max([k for k in range(fx.levels + 1) if voxel * 2**k <= pixel], default=0)
        camera = {"distance": distance, "fov_y_degrees": fov, "viewport_pixels": viewport}
        request = store.request(camera=camera)
        assert request.level == want, (camera, pixel, want, request.level)
        seen.add(want)
    assert seen == set(range(fx.levels + 1))  # every level chosen by some camera
    # the level is the camera's, and the result equals the reference at that level
    camera = {"distance": 400.0, "fov_y_degrees": 40.0, "viewport_pixels": 64}
    request = store.request(camera=camera, roi=((3, 30), (10, 50), (0, 90)))
    pixel = 2 * 400.0 * math.tan(math.radians(20.0)) / 64
    assert voxel * 2**request.level <= pixel < voxel * 2 ** (request.level + 1)
    result = list(fx.open().refine(request))[-1]
    assert_same(result.data, crop(fx, request.lo, request.hi, request.level), "camera level")
    for bad in [{"distance": 0.0, "fov_y_degrees": 40.0, "viewport_pixels": 64},
                {"distance": 1.0, "fov_y_degrees": 180.0, "viewport_pixels": 64},
                {"distance": 1.0, "fov_y_degrees": 40.0, "viewport_pixels": 0}]:
        with pytest.raises(HaarvolError, match="camera"):
            store.request(camera=bad)


@pytest.mark.parametrize("name", ["ct3", "rgba", "aniso"])
def test_voxel_and_memory_budgets_choose_the_finest_level_that_fits(stores, name: str) -> None:
    fx = stores[name]
    store = fx.open()
    shape = fx.data.shape[:3]
    rng = np.random.default_rng(21)
    for roi in rois(shape, rng, 5):
        lo, hi = tuple(a for a, _ in roi), tuple(b for _, b in roi)
        counts = []
        for k in range(fx.levels + 1):
            blo, bhi = level_box(fx, lo, hi, k)
            counts.append(math.prod(b - a for a, b in zip(blo, bhi)))
        for count in counts:
            finest = min(j for j in range(fx.levels + 1) if counts[j] <= count)
            assert store.request(roi=roi, voxel_budget=count).level == finest
            if count > 1:
                below = [j for j in range(fx.levels + 1) if counts[j] <= count - 1]
                assert store.request(roi=roi, voxel_budget=count - 1).level == (min(below) if below else fx.levels)
            for channels in ([None] if fx.data.ndim == 3 else [None, (1,), (0, 2)]):
                per_voxel = fx.data.dtype.itemsize * (len(channels) if channels else fx.meta.channels)
                memory = count * per_voxel
                assert store.request(roi=roi, memory_budget=memory, channels=channels).level == finest
                if count > 1:
                    got = store.request(roi=roi, memory_budget=memory - 1, channels=channels).level
                    assert got == (min(below) if below else fx.levels)
        assert store.request(roi=roi, voxel_budget=10**12).level == 0
    with pytest.raises(HaarvolError, match="budget"):
        store.request(voxel_budget=0)


# --- stepping ------------------------------------------------------------------------------


def _step_all(refinement, reader, *, limit: int = 100000):
    reports, results = [], []
    previous_units = 0
    for _ in range(limit):
        chunks_before = reader.stats.chunks_read
        report = refinement.step()
        assert report.units_done - previous_units in (0, 1), "a step did more than one unit"
        assert reader.stats.chunks_read - chunks_before <= 1, "a step fetched more than one chunk"
        previous_units = report.units_done
        reports.append(report)
        if refinement.current is not None and (not results or results[-1] is not refinement.current):
            results.append(refinement.current)
        if report.done:
            return reports, results
    raise AssertionError("the refinement never finished")


@pytest.mark.parametrize("slab_voxels", [None, 600])
@pytest.mark.parametrize("name, roi, target", [
    ("ct3", None, 0), ("ct3", ((7, 99), (0, 131), (31, 60)), 1), ("ct2", ((149, 150), (0, 1), (96, 97)), 0),
    ("rgba", ((0, 40), (13, 52), (0, 37)), 0), ("ct3", None, 3)])
def test_step_does_one_bounded_unit_at_a_time(stores, monkeypatch, name, roi, target, slab_voxels) -> None:
    if slab_voxels is not None:  # many slabs per inverse cycle: each slab is one unit
        monkeypatch.setattr(haarvol.stream.refine, "_SLAB_VOXELS", slab_voxels)
    fx = stores[name]
    store = fx.open()
    request = store.request(target, roi=roi)
    refinement = store.refine(request)
    reports, results = _step_all(refinement, store.reader)
    total = reports[0].units_total
    assert all(r.units_total == total for r in reports)
    chunks = expected_keys(fx, request.lo, request.hi, target)
    inverse_units = total - len(chunks)
    assert inverse_units >= fx.levels - target  # at least one slab per level undone
    if slab_voxels is not None and target < fx.levels and roi is None:
        assert inverse_units > 3 * (fx.levels - target)
    assert reports[-1].done and reports[-1].units_done == total and reports[-1].level == target
    assert [r.done for r in reports].index(True) == len(reports) - 1
    done = [0] + [r.units_done for r in reports]
    assert sum(b > a for a, b in zip(done, done[1:])) == total  # one step per unit
    assert [r.level for r in results] == list(range(fx.levels, target - 1, -1))
    fetched = [r.bytes_fetched for r in results]
    assert fetched == sorted(fetched) and fetched[-1] == reports[-1].bytes_fetched == store.reader.stats.bytes_fetched
    assert [r.chunks_read for r in results] == sorted(r.chunks_read for r in results)
    for r in results:
        assert_same(r.data, crop(fx, request.lo, request.hi, r.level), f"step level {r.level}")
    # reports' level is the last level completed, non-increasing, from None to the target
    levels = [r.level for r in reports]
    assert levels[0] is None or levels[0] == fx.levels
    assert [lv for lv in levels if lv is not None] == sorted((lv for lv in levels if lv is not None), reverse=True)
    # after the end, step() is a no-op and iteration yields what is still pending, once
    after = refinement.step()
    assert after.done and after.units_done == total and store.reader.stats.chunks_read == len(chunks)
    assert refinement.done


def test_step_then_iterate_yields_every_level_once(stores) -> None:
    fx = stores["ct3"]
    store = fx.open()
    refinement = store.refine(store.request(0, roi=((20, 140), (10, 120), (0, 97))))
    while refinement.current is None:
        refinement.step()
    for _ in range(5):
        refinement.step()
    levels = [r.level for r in refinement]
    assert levels == list(range(fx.levels, -1, -1))
    assert list(refinement) == []


# --- cancelling and the cache -------------------------------------------------------------------


def test_cancelled_refinement_leaves_the_store_consistent(stores) -> None:
    fx = stores["ct3"]
    for cache_bytes in (256 << 20, 20000):
        store = fx.open(cache_bytes=cache_bytes)
        roi = ((11, 130), (5, 127), (2, 95))
        lo, hi = (11, 5, 2), (130, 127, 95)
        for stop_after in (1, 7, 40, 150):
            abandoned = store.refine(store.request(0, roi=roi))
            for _ in range(stop_after):
                abandoned.step()
            del abandoned  # dropped midway (its generator is closed)
            result = list(store.refine(store.request(0, roi=roi)))[-1]
            assert_same(result.data, fx.data[11:130, 5:127, 2:95], f"after cancelling at {stop_after}")
            other = list(store.refine(store.request(1, roi=((0, 150), (60, 70), (0, 97)))))[-1]
            assert_same(other.data, crop(fx, (0, 60, 0), (150, 70, 97), 1), "another request")
        assert_same(store.read(0, roi=roi), crop(fx, lo, hi, 0), "read")


def test_second_refinement_is_served_from_the_cache(stores) -> None:
    fx = stores["ct2"]
    store = fx.open()
    request = store.request(0, roi=((30, 120), (0, 100), (10, 80)))
    first = list(store.refine(request))
    stats = store.reader.stats
    chunks, fetched, hits = stats.chunks_read, stats.bytes_fetched, stats.cache_hits
    assert chunks == len(expected_keys(fx, request.lo, request.hi, 0)) and fetched > 0
    second = list(store.refine(request))
    assert stats.chunks_read == chunks and stats.bytes_fetched == fetched  # nothing new fetched
    assert stats.cache_hits - hits >= chunks  # every chunk came from the cache
    assert [(r.bytes_fetched, r.chunks_read) for r in second] == [(0, 0)] * len(second)
    for a, b in zip(first, second):
        assert a.level == b.level
        assert_same(b.data, a.data, f"level {a.level}")
    assert_same(second[-1].data, crop(fx, request.lo, request.hi, 0), "from the cache")


@pytest.mark.parametrize("cache_bytes", [0, 5000, 60000, 300000])
def test_a_small_cache_stays_within_its_budget(stores, cache_bytes: int) -> None:
    fx = stores["ct3"]
    store = fx.open(cache_bytes=cache_bytes)
    reader = store.reader
    biggest = 0
    for roi, target in [(None, 0), (((40, 100), (0, 131), (50, 97)), 1), (None, 0)]:
        refinement = store.refine(store.request(target, roi=roi))
        while not refinement.step().done:
            cached = [a.nbytes for a in reader._cache.values()]
            assert reader._cached == sum(cached)
            biggest = max([biggest] + cached)
            # within the budget, or a single chunk larger than the whole budget
            assert reader._cached <= cache_bytes or len(cached) == 1, (reader._cached, cache_bytes, cached)
        result = refinement.current
        request = refinement.request
        assert_same(result.data, crop(fx, request.lo, request.hi, target), f"cache {cache_bytes}")
    assert biggest > 0
    unique = len(set(reader.stats.keys))
    if cache_bytes < biggest:
        assert reader.stats.chunks_read > unique  # chunks were evicted and fetched again

"""Unit tests of haarvol.volume.paged.PagedFile and of VolumeProxy slicing over a VOL file.

PagedFile: reads across page boundaries, exactly which pages a read touches (misses,
bytes_read, the offsets handed to the file), LRU eviction order, the byte budget,
write / flush / re-read, dirty write-back on eviction, errors, and concurrent reads.
VolumeProxy: numpy basic-indexing semantics (hypothesis against numpy on the same
array), refusal of fancy indexing, IndexError for out-of-range integers, and the page
set a subvolume read touches, computed independently from the VOL layout.
"""

from __future__ import annotations

import os
import random
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from haarvol.errors import FormatError, HaarvolError, InvalidInputError
from haarvol.io.sources.vol import create_vol, open_vol
from haarvol.volume.paged import LocalFile, PagedFile
from haarvol.volume.source import VolumeProxy

PS = 512  # the smallest page size PagedFile accepts: many pages from small files

HYPO = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


# --- helpers -------------------------------------------------------------------------


class RecordingFile:
    """A LocalFile that records every ``read_at`` / ``write_at`` and can run a hook."""

    def __init__(self, path: Path, mode: str = "r") -> None:
        self._inner = LocalFile(path, mode)
        self.name = self._inner.name
        self.writable = self._inner.writable
        self.reads: list[tuple[int, int]] = []
        self.writes: list[tuple[int, int]] = []
        self.hook = None  # called before every read_at / write_at

    def size(self) -> int:
        return self._inner.size()

    def read_at(self, offset: int, length: int) -> bytes:
        if self.hook is not None:
            self.hook()
        self.reads.append((offset, length))
        return self._inner.read_at(offset, length)

    def write_at(self, offset: int, data) -> None:
        if self.hook is not None:
            self.hook()
        self.writes.append((offset, len(memoryview(data).cast("B"))))
        self._inner.write_at(offset, data)

    def close(self) -> None:
        self._inner.close()


def random_bytes(n: int, seed: int = 0) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


@pytest.fixture
def data_file(tmp_path: Path) -> tuple[Path, bytes]:
    """A file of 10 pages and a partial 11th (37 bytes), random content."""
    data = random_bytes(10 * PS + 37, seed=1)
    path = tmp_path / "data.bin"
    path.write_bytes(data)
    return path, data


def page_len(index: int, size: int, page_size: int = PS) -> int:
    return max(0, min(page_size, size - index * page_size))


# --- reads ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "offset, length",
    [(0, 0), (0, 1), (0, PS), (PS - 1, 2), (PS, PS), (PS - 1, PS + 2), (3 * PS + 5, 4 * PS),
     (10 * PS, 37), (10 * PS - 1, 38), (10 * PS + 36, 1), (0, 10 * PS + 37), (7, 10 * PS + 30)],
)
def test_read_equals_file_bytes_across_page_boundaries(data_file, offset, length) -> None:
    path, data = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=2 * PS) as paged:
        assert paged.size == len(data)
        got = paged.read(offset, length)
        assert isinstance(got, bytes)
        assert got == data[offset : offset + length]


@HYPO
@given(
    ranges=st.lists(st.tuples(st.integers(0, 10 * PS + 37), st.integers(0, 4 * PS)), min_size=1, max_size=30),
    pages=st.integers(1, 12),
)
def test_any_sequence_of_reads_equals_the_file(data_file, ranges, pages) -> None:
    path, data = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=pages * PS) as paged:
        for offset, length in ranges:
            length = min(length, len(data) - offset)
            assert paged.read(offset, length) == data[offset : offset + length]
            assert paged.cached_bytes <= paged.budget


@HYPO
@given(offset=st.integers(0, 10 * PS + 36), length=st.integers(1, 5 * PS))
def test_a_read_touches_exactly_the_pages_covering_it(data_file, offset, length) -> None:
    path, data = data_file
    length = min(length, len(data) - offset)
    file = RecordingFile(path)
    with PagedFile(file, page_size=PS, budget=16 * PS) as paged:  # holds every page: no eviction
        assert paged.read(offset, length) == data[offset : offset + length]
        pages = list(range(offset // PS, (offset + length - 1) // PS + 1))
        assert paged.stats.misses == len(pages)
        assert paged.stats.hits == 0
        assert paged.stats.evictions == 0
        assert paged.stats.bytes_read == sum(page_len(p, len(data)) for p in pages)
        assert file.reads == [(p * PS, page_len(p, len(data))) for p in pages]
        assert paged.cached_bytes == len(pages) * PS
        # the same range again: all hits, no file access
        assert paged.read(offset, length) == data[offset : offset + length]
        assert paged.stats.hits == len(pages) and paged.stats.misses == len(pages)
        assert len(file.reads) == len(pages)


def test_a_zero_length_read_touches_nothing(data_file) -> None:
    path, _ = data_file
    file = RecordingFile(path)
    with PagedFile(file, page_size=PS, budget=PS) as paged:
        assert paged.read(3 * PS, 0) == b""
        assert paged.read(paged.size, 0) == b""
        assert paged.stats.misses == paged.stats.hits == 0 and file.reads == []


def test_hit_and_miss_statistics(data_file) -> None:
    path, data = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=4 * PS) as paged:
        paged.read(0, 10)                      # page 0: miss
        paged.read(10, 10)                     # page 0: hit
        paged.read(PS - 5, 10)                 # page 0 hit, page 1 miss
        assert (paged.stats.hits, paged.stats.misses) == (2, 2)
        paged.read(0, 4 * PS)                  # pages 0, 1 hits; 2, 3 misses
        assert (paged.stats.hits, paged.stats.misses, paged.stats.evictions) == (4, 4, 0)
        paged.read(4 * PS, 1)                  # page 4 miss, evicts page 0
        assert (paged.stats.hits, paged.stats.misses, paged.stats.evictions) == (4, 5, 1)
        assert paged.stats.bytes_read == 5 * PS
        assert paged.stats.bytes_written == 0
        paged.read(10 * PS, 37)                # the partial last page: 37 bytes read
        assert paged.stats.bytes_read == 5 * PS + 37


def test_lru_eviction_order(data_file) -> None:
    path, data = data_file
    file = RecordingFile(path)
    with PagedFile(file, page_size=PS, budget=3 * PS) as paged:

        def touch(index: int) -> None:
            assert paged.read(index * PS, 1) == data[index * PS : index * PS + 1]

        def loaded() -> list[int]:
            return [offset // PS for offset, _ in file.reads]

        for index in (0, 1, 2):
            touch(index)
        touch(0)            # 0 becomes the most recently used: LRU order 1, 2, 0
        touch(3)            # evicts 1                               -> 2, 0, 3
        assert paged.stats.evictions == 1
        touch(0)            # hit                                    -> 2, 3, 0
        touch(2)            # hit                                    -> 3, 0, 2
        assert loaded() == [0, 1, 2, 3]
        touch(1)            # miss: evicts 3                         -> 0, 2, 1
        touch(0)
        touch(2)            # hits                                   -> 1, 0, 2
        assert loaded() == [0, 1, 2, 3, 1]
        touch(3)            # miss: evicts 1                         -> 0, 2, 3
        touch(1)            # miss: evicts 0                         -> 2, 3, 1
        touch(2)            # hit
        touch(0)            # miss: evicts 3
        assert loaded() == [0, 1, 2, 3, 1, 3, 1, 0]
        assert paged.stats.evictions == 5
        assert paged.stats.hits == 6 and paged.stats.misses == 8


@HYPO
@given(
    budget=st.integers(PS, 6 * PS),
    reads=st.lists(st.tuples(st.integers(0, 10 * PS + 36), st.integers(1, 3 * PS)), min_size=1, max_size=40),
)
def test_the_budget_is_never_exceeded(data_file, budget, reads) -> None:
    path, data = data_file
    file = RecordingFile(path)
    paged = PagedFile(file, page_size=PS, budget=budget)  # budget need not be a multiple of a page
    file.hook = lambda: _check_budget(paged)  # also observed at every file access
    try:
        for offset, length in reads:
            length = min(length, len(data) - offset)
            assert paged.read(offset, length) == data[offset : offset + length]
            _check_budget(paged)
        assert paged.cached_bytes <= (budget // PS) * PS
    finally:
        paged.close()


def _check_budget(paged: PagedFile) -> None:
    assert paged.cached_bytes <= paged.budget, (paged.cached_bytes, paged.budget)


def test_a_budget_of_one_page_keeps_one_page(data_file) -> None:
    path, data = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=PS) as paged:
        assert paged.read(PS - 3, 2 * PS + 6) == data[PS - 3 : 3 * PS + 3]
        assert paged.cached_bytes == PS and paged.stats.evictions == 3


# --- writes --------------------------------------------------------------------------


def test_write_flush_and_reread(data_file) -> None:
    path, data = data_file
    mirror = bytearray(data)
    rng = random.Random(5)
    file = RecordingFile(path, "r+")
    paged = PagedFile(file, page_size=PS, budget=16 * PS)  # every page fits: nothing written back early
    dirty = set()
    for _ in range(25):
        offset = rng.randrange(0, len(data) - 1)
        length = rng.randrange(1, min(3 * PS, len(data) - offset) + 1)
        chunk = random_bytes(length, seed=rng.randrange(1 << 30))
        paged.write(offset, chunk)
        mirror[offset : offset + length] = chunk
        dirty.update(range(offset // PS, (offset + length - 1) // PS + 1))
        # read your writes before anything reaches the file
        lo = max(0, offset - 100)
        assert paged.read(lo, min(len(data) - lo, length + 200)) == bytes(mirror[lo : lo + length + 200])
    assert file.writes == [] and paged.stats.bytes_written == 0
    assert path.read_bytes() == data  # nothing on disk yet
    paged.flush()
    assert sorted(offset // PS for offset, _ in file.writes) == sorted(dirty)
    assert paged.stats.bytes_written == sum(page_len(p, len(data)) for p in dirty)
    assert path.read_bytes() == bytes(mirror)
    paged.flush()  # nothing dirty any more: no second write
    assert len(file.writes) == len(dirty)
    paged.close()
    assert path.read_bytes() == bytes(mirror)
    with PagedFile(LocalFile(path), page_size=PS, budget=2 * PS) as fresh:
        assert fresh.read(0, fresh.size) == bytes(mirror)


def test_writes_extend_the_file(tmp_path: Path) -> None:
    path = tmp_path / "grow.bin"
    with PagedFile(LocalFile(path, "w"), page_size=PS, budget=2 * PS) as paged:
        assert paged.size == 0
        paged.write(0, b"head")
        paged.write(4, b"x" * (3 * PS))
        assert paged.size == 4 + 3 * PS
        assert paged.read(0, 8) == b"headxxxx"
        with pytest.raises(FormatError):
            paged.read(paged.size - 1, 2)
    assert path.read_bytes() == b"head" + b"x" * (3 * PS)


def test_dirty_pages_are_written_back_on_eviction(tmp_path: Path) -> None:
    """Write 12 times the budget, sequentially and then at random, against a 4-page
    budget; the file on disk must equal the mirror byte for byte."""
    path = tmp_path / "big.bin"
    size = 48 * PS + 123
    mirror = bytearray(size)
    file = RecordingFile(path, "w")
    paged = PagedFile(file, page_size=PS, budget=4 * PS)
    # checked after every call (and inside write-back: see the test below)
    position = 0
    rng = random.Random(11)
    while position < size:  # streaming, in chunks that do not align with pages
        length = min(rng.randrange(1, 2 * PS), size - position)
        chunk = random_bytes(length, seed=position)
        paged.write(position, chunk)
        mirror[position : position + length] = chunk
        position += length
        _check_budget(paged)
    assert paged.stats.evictions > 0
    assert paged.stats.bytes_written > 0  # dirty pages went to disk before any flush
    assert path.stat().st_size > 0
    for _ in range(60):  # overwrite at random: pages come back from disk, get dirty again
        offset = rng.randrange(0, size)
        length = rng.randrange(1, min(2 * PS, size - offset) + 1)
        chunk = random_bytes(length, seed=rng.randrange(1 << 30))
        paged.write(offset, chunk)
        mirror[offset : offset + length] = chunk
        _check_budget(paged)
        probe = rng.randrange(0, size)
        assert paged.read(probe, min(64, size - probe)) == bytes(mirror[probe : probe + 64])
    paged.close()
    assert path.read_bytes() == bytes(mirror)
    # every written-back page went to its own aligned offset, never past the logical end
    assert all(offset % PS == 0 and offset + length <= size for offset, length in file.writes)


def test_the_budget_holds_even_while_a_dirty_page_is_written_back(tmp_path: Path) -> None:
    file = RecordingFile(tmp_path / "wb.bin", "w")
    paged = PagedFile(file, page_size=PS, budget=2 * PS)
    seen: list[int] = []
    file.hook = lambda: seen.append(paged.cached_bytes)
    paged.write(0, bytes(3 * PS))  # the third page evicts the dirty first one
    paged.close()
    assert max(seen) <= paged.budget, seen


# --- errors --------------------------------------------------------------------------


@pytest.mark.parametrize("offset, length", [(10 * PS + 37, 1), (10 * PS + 30, 8), (0, 10 * PS + 38), (1 << 40, 1)])
def test_a_read_past_the_end_names_file_and_offset(data_file, offset, length) -> None:
    path, _ = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=PS) as paged:
        with pytest.raises(FormatError) as info:
            paged.read(offset, length)
        message = str(info.value)
        assert str(path) in message and str(offset) in message
        assert isinstance(info.value, HaarvolError) and isinstance(info.value, OSError)
        assert paged.stats.misses == 0  # refused before any page is read


def test_a_file_truncated_under_the_cache_names_file_and_page_offset(data_file) -> None:
    path, _ = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=PS) as paged:
        os.truncate(path, 3 * PS + 10)
        assert len(paged.read(0, PS)) == PS
        with pytest.raises(FormatError) as info:
            paged.read(3 * PS, 20)
        assert str(path) in str(info.value) and str(3 * PS) in str(info.value)


@pytest.mark.parametrize("offset, length", [(-1, 1), (0, -1)])
def test_negative_offset_or_length_is_invalid_input(data_file, offset, length) -> None:
    path, _ = data_file
    with PagedFile(LocalFile(path), page_size=PS, budget=PS) as paged:
        with pytest.raises(InvalidInputError):
            paged.read(offset, length)
    with PagedFile(LocalFile(path, "r+"), page_size=PS, budget=PS) as paged:
        with pytest.raises(InvalidInputError):
            paged.write(-1, b"x")


@pytest.mark.parametrize("page_size", [0, 1, 256, 511, 513, 1000, 3 * 512, -512])
def test_bad_page_size_is_invalid_input(data_file, page_size) -> None:
    path, _ = data_file
    file = LocalFile(path)
    try:
        with pytest.raises(InvalidInputError, match="page_size"):
            PagedFile(file, page_size=page_size, budget=1 << 20)
    finally:
        file.close()


@pytest.mark.parametrize("page_size, budget", [(512, 511), (512, 0), (512, -1), (4096, 4095), (1 << 20, 1 << 19)])
def test_budget_smaller_than_a_page_is_invalid_input(data_file, page_size, budget) -> None:
    path, _ = data_file
    file = LocalFile(path)
    try:
        with pytest.raises(InvalidInputError, match="budget"):
            PagedFile(file, page_size=page_size, budget=budget)
        assert isinstance(InvalidInputError("x"), ValueError)
    finally:
        file.close()


# --- threads -------------------------------------------------------------------------


def test_concurrent_random_reads_against_a_small_budget(tmp_path: Path) -> None:
    page_size = 4096
    data = random_bytes(64 * page_size + 999, seed=3)
    path = tmp_path / "threads.bin"
    path.write_bytes(data)
    paged = PagedFile(LocalFile(path), page_size=page_size, budget=4 * page_size)
    threads, reads_each = 8, 400
    barrier = threading.Barrier(threads)
    failures: list[str] = []
    touched = [0] * threads
    over_budget = []

    def worker(number: int) -> None:
        rng = random.Random(number)
        barrier.wait()
        for _ in range(reads_each):
            offset = rng.randrange(0, len(data))
            length = rng.randrange(0, min(3 * page_size, len(data) - offset) + 1)
            got = paged.read(offset, length)
            if got != data[offset : offset + length]:
                failures.append(f"thread {number}: read({offset}, {length}) differs")
            if length:
                touched[number] += (offset + length - 1) // page_size - offset // page_size + 1
            if paged.cached_bytes > paged.budget:
                over_budget.append(paged.cached_bytes)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    try:
        pool = [threading.Thread(target=worker, args=(n,)) for n in range(threads)]
        for thread in pool:
            thread.start()
        for thread in pool:
            thread.join(timeout=60)
        assert not any(thread.is_alive() for thread in pool)
    finally:
        sys.setswitchinterval(old)
        paged.close()
    assert failures == []
    assert over_budget == []
    # the counters are kept under the lock: every page access is exactly one hit or one miss
    assert paged.stats.hits + paged.stats.misses == sum(touched)
    assert paged.stats.evictions == paged.stats.misses - len(paged._pages)
    assert paged.stats.misses > 4  # the budget really was exceeded by the working set


# --- VolumeProxy over a VOL file -----------------------------------------------------

# (z, y, x) shapes: rows along z (the file's fastest axis) shorter than a page, so a
# box is read in whole-row spans; and rows longer than a page (run per (x, y)).
SHAPES = {"short_rows": (9, 11, 13), "long_rows": (1100, 3, 4)}


def _coordinates_function(shape: tuple[int, int, int]) -> np.ndarray:
    z, y, x = np.indices(shape, dtype=np.int64)
    return ((x * 7 + y * 13 + z * 31 + x * y * 3) & 255).astype(np.uint8)


@pytest.fixture(scope="module", params=sorted(SHAPES))
def vol_file(request, tmp_path_factory) -> tuple[Path, np.ndarray]:
    shape = SHAPES[request.param]
    array = _coordinates_function(shape)
    path = tmp_path_factory.mktemp(request.param) / "small.vols"
    with create_vol(path, shape) as writer:
        writer.write_box((0, 0, 0), array)
    return path, array


def test_the_small_vol_file_round_trips(vol_file) -> None:
    path, array = vol_file
    z, y, x = array.shape
    raw = path.read_bytes()
    assert raw[:5] == b"VOLS\n" and len(raw) == 17 + array.size
    assert np.array_equal(np.frombuffer(raw, np.uint8, offset=17).reshape(x, y, z).transpose(2, 1, 0), array)
    source = open_vol(path, budget=4 * PS, page_size=PS)
    try:
        proxy = VolumeProxy(source)
        assert proxy.shape == array.shape and proxy.dtype == np.uint8 and len(proxy) == array.shape[0]
        assert np.array_equal(np.asarray(proxy), array)
    finally:
        source.close()


def _axis_item(n: int):
    bound = st.one_of(st.none(), st.integers(-n - 3, n + 3))
    step = st.one_of(st.none(), st.integers(-5, 5).filter(bool))
    return st.one_of(
        st.integers(-n, n - 1),
        st.builds(slice, bound, bound, step),
        st.builds(slice, bound),
        st.builds(slice, bound, bound),
    )


@st.composite
def basic_index(draw, shape: tuple[int, ...]):
    items = [draw(_axis_item(n)) for n in shape]
    keep = draw(st.integers(0, len(shape)))          # how many leading axes are indexed
    form = draw(st.sampled_from(["plain", "ellipsis_front", "ellipsis_middle", "ellipsis_end", "bare"]))
    if form == "plain":
        key = tuple(items[:keep])
    elif form == "ellipsis_front":
        key = (Ellipsis,) + tuple(items[len(shape) - keep :])
    elif form == "ellipsis_end":
        key = tuple(items[:keep]) + (Ellipsis,)
    elif form == "ellipsis_middle":
        cut = draw(st.integers(0, keep))
        key = tuple(items[:cut]) + (Ellipsis,) + tuple(items[len(shape) - (keep - cut) :])
    else:  # a single non-tuple key
        key = items[0]
    if draw(st.booleans()):  # numpy integer types are integers too
        key = tuple(np.int64(k) if isinstance(k, int) else k for k in (key if isinstance(key, tuple) else (key,)))
    return key


def _all_spatial_ints(key, ndim: int) -> bool:
    items = key if isinstance(key, tuple) else (key,)
    return sum(not isinstance(i, slice) and i is not Ellipsis for i in items) == ndim


@HYPO
@given(data=st.data())
def test_proxy_basic_indexing_equals_numpy(vol_file, data) -> None:
    path, array = vol_file
    key = data.draw(basic_index(array.shape), label="key")
    # an index of three integers is tested on its own (numpy gives a scalar there)
    assume(not _all_spatial_ints(key, array.ndim))
    expected = array[key]
    source = open_vol(path, budget=3 * PS, page_size=PS)  # smaller than the file: evictions too
    try:
        got = VolumeProxy(source)[key]
    finally:
        source.close()
    assert isinstance(got, np.ndarray)
    assert got.dtype == expected.dtype
    assert got.shape == expected.shape, (key, got.shape, expected.shape)
    assert np.array_equal(got, expected)
    assert got.flags.c_contiguous


@pytest.mark.parametrize("key", [(0, 0, 0), (-1, -1, -1), (2, 1, 0), (np.int64(1), 0, -2)])
def test_proxy_integer_index_values(vol_file, key) -> None:
    path, array = vol_file
    source = open_vol(path, budget=2 * PS, page_size=PS)
    try:
        got = VolumeProxy(source)[key]
    finally:
        source.close()
    assert np.asarray(got).ravel().tolist() == [array[key]]


def test_proxy_all_integer_index_gives_a_scalar_like_numpy(vol_file) -> None:
    path, array = vol_file
    source = open_vol(path, budget=2 * PS, page_size=PS)
    try:
        got = VolumeProxy(source)[1, 2, 3]
    finally:
        source.close()
    assert np.ndim(got) == 0 and got == array[1, 2, 3]


@pytest.mark.parametrize(
    "key",
    [[0, 1], np.array([0, 1]), (slice(None), [1, 2]), (Ellipsis, np.array([0])), (0, 0, np.arange(2)),
     np.ones((9, 11, 13), bool), True, np.bool_(False), (0, None), None, 1.5, (slice(None), "a"),
     (Ellipsis, 0, Ellipsis)],
    ids=lambda k: type(k).__name__,
)
def test_proxy_refuses_fancy_indexing(vol_file, key) -> None:
    path, _ = vol_file
    source = open_vol(path, budget=2 * PS, page_size=PS)
    try:
        with pytest.raises(InvalidInputError):
            VolumeProxy(source)[key]
        assert source.paged.stats.misses == 0  # refused before reading
    finally:
        source.close()


def test_proxy_refuses_too_many_indices(vol_file) -> None:
    path, _ = vol_file
    source = open_vol(path, budget=2 * PS, page_size=PS)
    try:
        with pytest.raises(InvalidInputError):
            VolumeProxy(source)[0, 0, 0, 0]
    finally:
        source.close()


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("which", ["n", "-n-1", "huge"])
def test_proxy_out_of_range_integer_is_index_error(vol_file, axis, which) -> None:
    path, array = vol_file
    n = array.shape[axis]
    position = {"n": n, "-n-1": -n - 1, "huge": 1 << 40}[which]
    key = [slice(None)] * 3
    key[axis] = position
    with pytest.raises(IndexError):
        array[tuple(key)]  # numpy agrees
    source = open_vol(path, budget=2 * PS, page_size=PS)
    try:
        with pytest.raises(IndexError, match=str(position)):
            VolumeProxy(source)[tuple(key)]
    finally:
        source.close()


# --- which pages a subvolume read touches --------------------------------------------

HEADER = 17  # b"VOLS\n" + three big-endian int32


def needed_pages(shape_zyx: tuple[int, int, int], lo: tuple[int, int, int], hi: tuple[int, int, int],
                 page_size: int = PS) -> set[int]:
    """Pages holding at least one voxel of the box [lo, hi) (z, y, x), from the VOL
    layout alone: byte of voxel (z, y, x) = HEADER + (x * Y + y) * Z + z."""
    Z, Y, _ = shape_zyx
    pages: set[int] = set()
    for x in range(lo[2], hi[2]):
        for y in range(lo[1], hi[1]):
            first = HEADER + (x * Y + y) * Z + lo[0]
            last = first + (hi[0] - lo[0]) - 1
            pages.update(range(first // page_size, last // page_size + 1))
    return pages


def _box(draw, shape):
    lo, hi = [], []
    for n in shape:
        a = draw(st.integers(0, n - 1))
        b = draw(st.integers(a + 1, n))
        lo.append(a)
        hi.append(b)
    return tuple(lo), tuple(hi)


@st.composite
def full_z_boxes(draw, shape):
    lo, hi = _box(draw, shape)
    return (0,) + lo[1:], (shape[0],) + hi[1:]


@st.composite
def any_boxes(draw, shape):
    return _box(draw, shape)


def _cold_read_pages(path: Path, lo, hi) -> tuple[set[int], int, np.ndarray]:
    file_size = path.stat().st_size
    source = open_vol(path, budget=file_size + 4 * PS, page_size=PS)  # holds every page: misses = pages
    try:
        box = VolumeProxy(source)[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        stats = source.paged.stats
        assert stats.evictions == 0
        pages = set(source.paged._pages)
        assert stats.misses == len(pages)
        assert stats.bytes_read == sum(page_len(p, file_size) for p in pages)
        return pages, stats.misses, box
    finally:
        source.close()


@HYPO
@given(data=st.data())
def test_a_subvolume_read_touches_only_the_pages_it_needs(vol_file, data) -> None:
    """Boxes spanning all of z (the file's fastest axis) on the short-row file, and any
    box on the long-row file: the pages read are exactly the pages holding the box."""
    path, array = vol_file
    shape = array.shape
    strategy = full_z_boxes(shape) if shape[0] * 1 < PS else any_boxes(shape)
    lo, hi = data.draw(strategy, label="box")
    pages, misses, box = _cold_read_pages(path, lo, hi)
    assert np.array_equal(box, array[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]])
    expected = needed_pages(shape, lo, hi)
    assert misses == len(expected)
    assert pages == expected


def test_a_thin_x_slab_of_the_long_row_file_reads_few_pages(tmp_path: Path) -> None:
    shape = (1100, 3, 4)
    array = _coordinates_function(shape)
    path = tmp_path / "long.vols"
    with create_vol(path, shape) as writer:
        writer.write_box((0, 0, 0), array)
    pages, misses, box = _cold_read_pages(path, (0, 0, 2), (1100, 3, 3))  # one x plane: 3300 bytes
    assert np.array_equal(box, array[:, :, 2:3])
    assert misses == len(needed_pages(shape, (0, 0, 2), (1100, 3, 3))) <= 3300 // PS + 2
    assert misses < path.stat().st_size // PS


def test_a_box_narrow_in_z_touches_only_the_pages_it_needs(tmp_path: Path) -> None:
    shape = (300, 4, 2)  # (z, y, x): rows of 300 bytes, shorter than a 512-byte page
    array = _coordinates_function(shape)
    path = tmp_path / "narrow.vols"
    with create_vol(path, shape) as writer:
        writer.write_box((0, 0, 0), array)
    # row (x=0, y=1) lies at bytes 317..616 and crosses the page boundary at 512; its
    # first ten voxels (bytes 317..326) are all in page 0
    lo, hi = (0, 1, 0), (10, 2, 1)
    pages, misses, box = _cold_read_pages(path, lo, hi)
    assert np.array_equal(box, array[:10, 1:2, :1])
    assert needed_pages(shape, lo, hi) == {0}
    assert pages == {0}


# --- a multi-channel VOL file (VOLB: four uint8 channels) ----------------------------


@pytest.fixture(scope="module")
def volb_file(tmp_path_factory) -> tuple[Path, np.ndarray]:
    shape = (7, 5, 6)
    base = _coordinates_function(shape)
    array = np.stack([base, base ^ 0x55, base // 2, 255 - base], axis=-1)
    path = tmp_path_factory.mktemp("volb") / "small.volb"
    with create_vol(path, shape + (4,)) as writer:
        writer.write_box((0, 0, 0), array)
    return path, array


@HYPO
@given(data=st.data())
def test_proxy_spatial_indexing_of_a_multichannel_file_equals_numpy(volb_file, data) -> None:
    path, array = volb_file
    items = [data.draw(_axis_item(n), label=f"axis {a}") for a, n in enumerate(array.shape[:3])]
    key = tuple(items[: data.draw(st.integers(1, 3), label="indexed axes")])
    expected = array[key]
    source = open_vol(path, budget=PS, page_size=PS)
    try:
        got = VolumeProxy(source)[key]
    finally:
        source.close()
    assert got.shape == expected.shape and np.array_equal(got, expected)


@pytest.mark.parametrize("channel", [2, slice(1, 3), slice(3, 0, -2), -1], ids=str)
def test_proxy_channel_index_of_a_multichannel_file_equals_numpy(volb_file, channel) -> None:
    path, array = volb_file
    key = (slice(None), 1, slice(None), channel)
    source = open_vol(path, budget=PS, page_size=PS)
    try:
        got = VolumeProxy(source)[key]
    finally:
        source.close()
    assert got.shape == array[key].shape and np.array_equal(got, array[key])

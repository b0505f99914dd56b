"""The paged reader's fast paths against what they replace, bit for bit.

- ``gather_page`` (C) and its numpy version against a plain loop over the runs;
- ``gather_file`` (C: a box's runs read from a file descriptor) against the file's bytes, at
  the edges of its gap and scratch sizes; the path a streaming read of a local file takes,
  a writer's unflushed bytes in it, and a file truncated after it was opened (a FormatError);
- ``c_order`` (the C cache-blocked transpose) against ``ndarray.copy()``, every dtype a
  volume can have, transposed, reversed, stepped and multi-channel views;
- every read path (``read_box``, ``VolumeProxy`` indexing) of VOL (VOLS, VOLB, VOLC) and
  ``.hdr`` raw files (every FieldType, both byte orders, both Orders, channels) against
  ``np.memmap`` of the file, with 512-byte pages so that boxes cross page boundaries, both
  with a cache that holds the file and one that streams, with the C copies and without;
- ``value_range`` and ``convert`` against numpy over the whole array.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import haarvol.volume.paged as paged_module
from haarvol.errors import FormatError
from haarvol.io.sources.formats import open_volume
from haarvol.io.sources.hdr import MeshHeader, open_hdr, write_hdr
from haarvol.io.sources.vol import decode_volc, open_vol
from haarvol.volume.ops import convert, value_range
from haarvol.volume.paged import LocalFile, MemoryFile, PagedFile, c_order, gather_page_numpy
from haarvol.volume.source import VolumeProxy

PS = 512


@pytest.fixture(params=["native", "numpy"])
def copies(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Runs a test with the C copies and again with the numpy versions."""
    if request.param == "native" and not paged_module.native_copies_available():
        pytest.skip("haarvol.volume._paged not built")
    if request.param == "numpy":
        monkeypatch.setattr(paged_module, "_native", None)
    return str(request.param)


# --- gather_page ------------------------------------------------------------------------


def _reference_gather(data: bytes, page_start: int, page_len: int, base: int, planes: int, rows: int, run: int,
                      plane_stride: int, row_stride: int, out: bytearray) -> None:
    lo, hi = page_start, page_start + page_len
    for i in range(planes):
        for j in range(rows):
            start = base + i * plane_stride + j * row_stride
            for t in range(max(start, lo), min(start + run, hi)):
                out[(i * rows + j) * run + t - start] = data[t]


@pytest.mark.parametrize("seed", range(40))
def test_gather_page_copies_exactly_the_runs_in_the_page(seed: int) -> None:
    rng = np.random.default_rng(seed)
    run = int(rng.integers(1, 40))
    row_stride = run + int(rng.integers(0, 30))
    rows = int(rng.integers(1, 9))
    plane_stride = (rows - 1) * row_stride + run + int(rng.integers(0, 50))
    planes = int(rng.integers(1, 7))
    base = int(rng.integers(0, 40))
    end = base + (planes - 1) * plane_stride + (rows - 1) * row_stride + run
    data = rng.integers(0, 256, end + 64, dtype=np.uint8).tobytes()
    page_size = int(rng.choice([7, 16, 64, 100]))
    implementations = [gather_page_numpy] + ([paged_module._native.gather_page] if paged_module._native else [])
    for gather in implementations:
        want, got = bytearray(b"\xee" * (planes * rows * run)), bytearray(b"\xee" * (planes * rows * run))
        for page_start in range(0, end, page_size):
            page = data[page_start : page_start + page_size]
            _reference_gather(data, page_start, len(page), base, planes, rows, run, plane_stride, row_stride, want)
            gather(page, page_start, base, planes, rows, run, plane_stride, row_stride, memoryview(got))
        assert got == want, gather


def test_gather_reads_dirty_pages_and_streams_the_rest(tmp_path: Path) -> None:
    """A budget smaller than the file: whole pages of a long run go straight into the box,
    except those the cache holds (here one written but not flushed)."""
    data = bytearray(np.random.default_rng(3).integers(0, 256, 40 * PS + 100, dtype=np.uint8).tobytes())
    path = tmp_path / "d.bin"
    path.write_bytes(data)
    with PagedFile(LocalFile(path, "r+"), page_size=PS, budget=4 * PS) as paged:
        paged.write(5 * PS + 3, b"new bytes")
        data[5 * PS + 3 : 5 * PS + 12] = b"new bytes"
        out = np.empty(30 * PS + 50, np.uint8)
        paged.gather(7, (1, 1, out.size), (out.size, out.size), out)
        assert out.tobytes() == bytes(data[7 : 7 + out.size])
        assert paged.cached_bytes <= 4 * PS  # the run streamed past the cache
        assert paged.stats.bytes_read >= 29 * PS
        # a box of short runs, from the same file through a memory copy of it: the same bytes
        mirror = PagedFile(MemoryFile(bytes(data), "mirror"), page_size=PS, budget=4 * PS)
        for source in (paged, mirror):
            box = np.empty((3, 4, 10), np.uint8)
            source.gather(11, (3, 4, 10), (3000, 700), box)
            want = np.lib.stride_tricks.as_strided(np.frombuffer(bytes(data), np.uint8)[11:], (3, 4, 10),
                                                   (3000, 700, 1))
            assert np.array_equal(box, want)


def test_gather_refuses_a_box_past_the_end(tmp_path: Path) -> None:
    path = tmp_path / "d.bin"
    path.write_bytes(bytes(3 * PS))
    with PagedFile(LocalFile(path), page_size=PS, budget=2 * PS) as paged, pytest.raises(ValueError, match="passes"):
        paged.gather(PS, (2, 1, PS), (PS + 1, PS), np.empty(2 * PS, np.uint8))


# --- gather_file ------------------------------------------------------------------------

MAX_GAP, SCRATCH = 16384, 1 << 18  # _paged.c: gaps read with the runs; the buffer runs are read into

needs_gather_file = pytest.mark.skipif(getattr(paged_module._native, "gather_file", None) is None,
                                       reason="haarvol.volume._paged (with gather_file) not built")


def _geometries() -> list[tuple[int, int, int, int, int, int]]:
    """(base, planes, rows, run, plane_stride, row_stride): gaps on both sides of MAX_GAP, ranges on
    both sides of SCRATCH, runs longer than SCRATCH, then random ones."""
    span = 8 * 1000 + 100  # rows=9, run=100, row_stride=1000
    cases = [(0, 1, 1, 1, 1, 1), (3, 2, 3, 5, 40, 7), (7, 3, 2, 10, 10 + MAX_GAP + 10, 10 + MAX_GAP),
             (7, 3, 2, 10, 10 + MAX_GAP + 11, 11 + MAX_GAP), (0, 2, 2, 1, 2 + 2 * MAX_GAP, 1 + MAX_GAP),
             (5, 30, 9, 100, span + 1, 1000), (5, 40, 9, 100, span + MAX_GAP, 1000),
             (1, 2, 1, SCRATCH, SCRATCH, SCRATCH), (1, 2, 1, SCRATCH + 1, SCRATCH + 2, SCRATCH + 1),
             (0, 3, 2, SCRATCH // 2, SCRATCH + 9, SCRATCH // 2 + 1), (9, 1, 300, 1000, 300 * 1002, 1000 + 2)]
    rng = np.random.default_rng(17)
    for _ in range(30):
        run = int(rng.integers(1, 3000))
        row_stride = run + int(rng.choice([0, rng.integers(1, 200), rng.integers(MAX_GAP - 50, MAX_GAP + 50)]))
        rows = int(rng.integers(1, 12))
        plane_stride = (rows - 1) * row_stride + run + int(rng.choice([0, rng.integers(1, 3000),
                                                                       rng.integers(MAX_GAP - 5, MAX_GAP + 5)]))
        cases.append((int(rng.integers(0, 5000)), int(rng.integers(1, 8)), rows, run, plane_stride, row_stride))
    return cases


@needs_gather_file
@pytest.mark.parametrize("geometry", _geometries(), ids=lambda g: "-".join(map(str, g)))
def test_gather_file_reads_exactly_the_runs(tmp_path: Path, geometry: tuple[int, ...]) -> None:
    base, planes, rows, run, plane_stride, row_stride = geometry
    end = base + (planes - 1) * plane_stride + (rows - 1) * row_stride + run
    data = np.random.default_rng(end).integers(0, 256, end + 33, dtype=np.uint8)
    path = tmp_path / "d.bin"
    path.write_bytes(data.tobytes())
    want = np.lib.stride_tricks.as_strided(data[base:], (planes, rows, run), (plane_stride, row_stride, 1))
    got = np.full((planes, rows, run), 0xEE, np.uint8)
    fd = os.open(path, os.O_RDONLY)
    try:
        count, pages, short = paged_module._native.gather_file(fd, base, planes, rows, run, plane_stride,
                                                                row_stride, got, PS)
    finally:
        os.close(fd)
    assert short is None and np.array_equal(got, want)
    # what it read: every byte of the box and no byte outside the box's span
    assert got.size <= count <= end - base
    holding = {(base + i * plane_stride + j * row_stride + t) // PS for i in range(planes) for j in range(rows)
               for t in (0, run - 1)}
    assert len(holding) <= pages <= (end - 1) // PS - base // PS + 1


@needs_gather_file
def test_gather_file_reports_where_the_file_ends_and_refuses_bad_geometry(tmp_path: Path) -> None:
    path = tmp_path / "d.bin"
    path.write_bytes(bytes(range(256)) * 40)  # 10240 bytes
    gather = paged_module._native.gather_file
    fd = os.open(path, os.O_RDONLY)
    try:
        out = np.zeros((3, 2, 100), np.uint8)
        # ranges (planes 30000 bytes apart) at 9000, 39000, ...: the second lies past the end
        count, _, short = gather(fd, 9000, 3, 2, 100, 30000, 1000, out, PS)
        assert short == (39000, 1100, 0) and count == 1100
        assert out[0].tobytes() == (bytes(range(256)) * 40)[9000:9100] + (bytes(range(256)) * 40)[10000:10100]
        count, _, short = gather(fd, 10000, 1, 1, 300, 300, 300, np.zeros(300, np.uint8), PS)
        assert short == (10000, 300, 240) and count == 240
        for geometry in [(2, 3, 10, 40, 5), (2, 3, 10, 20, 10), (1, 1, 0, 1, 1)]:  # overlapping runs, empty run
            with pytest.raises(ValueError, match="gather_file"):
                gather(fd, 0, *geometry, np.zeros(100, np.uint8), PS)
        with pytest.raises(ValueError, match="too small"):
            gather(fd, 0, 2, 2, 10, 100, 20, np.zeros(39, np.uint8), PS)
    finally:
        os.close(fd)
    with pytest.raises(OSError):
        gather(fd, 0, 1, 1, 10, 10, 10, np.zeros(10, np.uint8), PS)  # a closed descriptor


class _CountingNative:
    """The C module, counting gather_file calls (the path a read took)."""

    def __init__(self, native: Any) -> None:
        self._native = native
        self.file_gathers = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._native, name)

    def gather_file(self, *args: Any) -> Any:
        self.file_gathers += 1
        return self._native.gather_file(*args)


@needs_gather_file
def test_streaming_boxes_of_a_local_file_are_read_in_c_and_others_through_pages(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = bytearray(np.random.default_rng(4).integers(0, 256, 40 * PS + 100, dtype=np.uint8).tobytes())
    path = tmp_path / "d.bin"
    path.write_bytes(data)
    counting = _CountingNative(paged_module._native)
    monkeypatch.setattr(paged_module, "_native", counting)
    box_at, shape, strides = 11, (3, 4, 10), (3000, 700)

    def expected() -> np.ndarray:
        return np.lib.stride_tricks.as_strided(np.frombuffer(bytes(data), np.uint8)[box_at:], shape, (*strides, 1))

    def gather(paged: PagedFile) -> tuple[np.ndarray, int]:
        before = counting.file_gathers
        box = np.empty(shape, np.uint8)
        paged.gather(box_at, shape, strides, box)
        return box, counting.file_gathers - before

    with PagedFile(LocalFile(path), page_size=PS, budget=4 * PS) as paged:  # streaming, read-only
        box, calls = gather(paged)
        assert calls == 1 and np.array_equal(box, expected()) and paged.cached_bytes == 0
        # one range (its gaps are under MAX_GAP) over pages 0..15, read once
        assert paged.stats.bytes_read == 2 * 3000 + 3 * 700 + 10 and paged.stats.misses == 16
    with PagedFile(LocalFile(path), page_size=PS, budget=64 * PS) as paged:  # the cache holds the file
        box, calls = gather(paged)
        assert calls == 0 and np.array_equal(box, expected()) and paged.cached_bytes > 0
    with PagedFile(MemoryFile(bytes(data), "mirror"), page_size=PS, budget=4 * PS) as paged:  # no descriptor
        box, calls = gather(paged)
        assert calls == 0 and np.array_equal(box, expected())
    with PagedFile(LocalFile(path, "r+"), page_size=PS, budget=4 * PS) as paged:  # a writer
        box, calls = gather(paged)
        assert calls == 1 and np.array_equal(box, expected())
        # unflushed bytes in the box (run (1, 2) at 11 + 3000 + 1400): the box is read through the pages
        paged.write(4413, b"dirty")
        data[4413:4418] = b"dirty"
        box, calls = gather(paged)
        assert calls == 0 and np.array_equal(box, expected())
        # dirty pages elsewhere do not stop the C read
        paged.write(30 * PS, b"far away")
        data[30 * PS : 30 * PS + 8] = b"far away"
        box, calls = gather(paged)
        assert calls == 0 and np.array_equal(box, expected())  # still dirty in the box
        paged.flush()
        box, calls = gather(paged)
        assert calls == 1 and np.array_equal(box, expected())
        # bytes past what is on disk (written, not flushed): the pages again, zeros between
        paged.write(len(data) + 7, b"tail")
        data.extend(bytes(7) + b"tail")
        tail_at = len(data) - 3 * 50 - 1
        box = np.empty((3, 1, 40), np.uint8)
        before = counting.file_gathers
        paged.gather(tail_at, (3, 1, 40), (50, 40), box)
        assert counting.file_gathers == before
        want = np.lib.stride_tricks.as_strided(np.frombuffer(bytes(data), np.uint8)[tail_at:], (3, 40), (50, 1))
        assert np.array_equal(box[:, 0], want)


@pytest.mark.parametrize("budget", [4 * PS, 1 << 22], ids=["streaming", "cached"])
def test_a_file_truncated_after_opening_is_a_format_error(tmp_path: Path, copies: str, budget: int) -> None:
    rng = np.random.default_rng(21)
    file_array = rng.integers(0, 256, (13, 11, 57), dtype=np.uint8)  # x, y, z: x planes of 627 bytes
    path = tmp_path / "v.vols"
    _write_vol(path, "VOLS", file_array)
    want = file_array.transpose(2, 1, 0)
    source = open_vol(path, budget=budget, page_size=PS)
    try:
        proxy = VolumeProxy(source)
        os.truncate(path, 17 + 6 * 627 + 100)  # x planes 0..5 whole, 6 in part
        # short runs (5 z voxels of each row) and long ones (whole x planes), across the cut
        for box in [(slice(0, 5), slice(None), slice(4, 9)), (slice(None), slice(None), slice(5, 8)),
                    (slice(None), slice(None), slice(12, 13))]:
            with pytest.raises(FormatError, match="truncated") as info:
                proxy[box]
            assert str(path) in str(info.value)
        # what is still in the file (in pages wholly before the cut, for the cache) reads as before
        for box in [(slice(0, 5), slice(None), slice(0, 5)), (slice(None), slice(2, 4), slice(1, 5))]:
            assert np.array_equal(proxy[box], want[box])
    finally:
        source.close()


# --- c_order ------------------------------------------------------------------------------

DTYPES = ["u1", "i1", "?", "u2", ">u2", "<i2", ">i2", "u4", ">u4", "i4", ">f4", "f4", "f8", ">f8", "f2", "c8", "u8"]


@pytest.mark.parametrize("dtype", DTYPES)
def test_c_order_is_a_bit_exact_c_contiguous_copy(dtype: str) -> None:
    rng = np.random.default_rng(len(dtype))
    raw = rng.integers(0, 256, 37 * 29 * 23 * 5 * np.dtype(dtype).itemsize, dtype=np.uint8)
    base = raw.view(dtype).reshape(37, 29, 23, 5)
    views = [base.transpose(2, 1, 0, 3), base[..., 0].transpose(2, 1, 0), base[::-1, 3:, ::2].transpose(1, 0, 2, 3),
             base[:, 4, :, 1:4].transpose(1, 0, 2), base[..., 2].transpose(1, 2, 0)[5:17, ::-3],
             base.transpose(3, 0, 2, 1), base[:1, :, :1, 0], base[2:2], base[..., 1]]
    for view in views:
        got = c_order(view)
        assert got.flags.c_contiguous and got.dtype == view.dtype and got.shape == view.shape
        assert got.tobytes() == view.copy().tobytes()
        assert not np.shares_memory(got, view)


# --- every read path against np.memmap ----------------------------------------------------


def _write_vol(path: Path, flavour: str, file_array: np.ndarray) -> None:
    """A VOL v1 file by hand: magic, big-endian x y z, the file-order payload."""
    x, y, z = file_array.shape[:3]
    path.write_bytes(f"{flavour}\n".encode() + struct.pack(">3i", x, y, z) + file_array.tobytes())


def _expected(mapped: np.ndarray, axes: tuple[int, int, int], decode: Any = None) -> np.ndarray:
    """The whole volume in haarvol order from a memmap of the file (samples last)."""
    data = np.asarray(mapped)
    if decode is not None:
        data = decode(data)
    order = list(axes) + list(range(3, data.ndim))
    return data.transpose(order)


def _boxes(shape: tuple[int, ...], rng: np.random.Generator) -> list[tuple[slice, ...]]:
    nz, ny, nx = shape[:3]
    boxes: list[tuple[slice, ...]] = [
        (slice(None),) * 3, (slice(0, 1),) * 3, (slice(nz - 1, nz), slice(ny - 1, ny), slice(nx - 1, nx)),
        (slice(None), slice(None), slice(2, 5)), (slice(None), slice(1, 3), slice(None)),
        (slice(3, 6), slice(None), slice(None)), (slice(None, None, -2), slice(1, None, 3), slice(None)),
    ]
    for _ in range(25):
        lo = [int(rng.integers(0, n)) for n in (nz, ny, nx)]
        boxes.append(tuple(slice(a, int(rng.integers(a + 1, n + 1))) for a, n in zip(lo, (nz, ny, nx))))
    return boxes


def _check_reads(source: Any, want: np.ndarray, rng: np.random.Generator) -> None:
    proxy = VolumeProxy(source)
    for box in _boxes(want.shape, rng):
        got = proxy[box]
        expected = want[box]
        assert got.dtype == expected.dtype and got.shape == expected.shape and got.flags.c_contiguous, box
        assert got.tobytes() == np.ascontiguousarray(expected).tobytes(), box
        if all(s.step in (None, 1) for s in box):
            start = [s.indices(n)[0] for s, n in zip(box, want.shape)]
            stop = [s.indices(n)[1] for s, n in zip(box, want.shape)]
            raw = source.read_box(start, stop)
            assert raw.dtype == expected.dtype and np.array_equal(raw, expected), box
    assert proxy[2, 1, 3].tobytes() == want[2, 1, 3].tobytes()
    assert proxy[:, :, 4].tobytes() == np.ascontiguousarray(want[:, :, 4]).tobytes()


@pytest.mark.parametrize("budget", [4 * PS, 1 << 22], ids=["streaming", "cached"])
@pytest.mark.parametrize("flavour, sample, samples", [("VOLS", "u1", 1), ("VOLB", "u1", 4), ("VOLC", ">u4", 2)])
def test_vol_reads_match_memmap(tmp_path: Path, copies: str, budget: int, flavour: str, sample: str,
                                samples: int) -> None:
    rng = np.random.default_rng(7)
    file_shape = (13, 11, 57)  # x, y, z: rows of 57 voxels, planes across several pages
    info = np.iinfo(np.dtype(sample))
    file_array = rng.integers(0, info.max, file_shape + ((samples,) if samples > 1 else ()), dtype=np.uint64,
                              endpoint=True).astype(sample)
    path = tmp_path / f"v.{flavour.lower()}"
    _write_vol(path, flavour, file_array)
    source = open_vol(path, budget=budget, page_size=PS)
    try:
        offset = len(flavour) + 1 + 12
        mapped = np.memmap(path, dtype=sample, mode="r", offset=offset, shape=file_array.shape)
        want = _expected(mapped if samples > 1 else mapped[..., None], (2, 1, 0),
                         decode_volc if flavour == "VOLC" else None)
        if source.channels == 1:
            want = want[..., 0]
        _check_reads(source, want, rng)
    finally:
        source.close()


@pytest.mark.parametrize("order", ["Z_FASTEST", "X_FASTEST"])
@pytest.mark.parametrize("field, byte_order, voxel", [
    ("BYTE", "MSB", "SCALAR"), ("SHORT", "MSB", "SCALAR"), ("SHORT", "LSB", "SCALAR"), ("INT", "MSB", "SCALAR"),
    ("INT", "LSB", "SCALAR"), ("FLOAT", "MSB", "SCALAR"), ("FLOAT", "LSB", "SCALAR"), ("BYTE", "MSB", "RGB"),
    ("SHORT", "LSB", "RGBA"),
])
def test_hdr_reads_match_memmap(tmp_path: Path, copies: str, order: str, field: str, byte_order: str,
                                voxel: str) -> None:
    rng = np.random.default_rng(11)
    channels = {"SCALAR": 1, "RGB": 3, "RGBA": 4}[voxel]
    header = MeshHeader("v.raw", (9, 7, 43), channels=channels, voxel_type=voxel, field_type=field,
                        byte_order=byte_order, skip_bytes=5, order=order)
    layout = header.layout
    raw = rng.integers(0, 256, 5 + layout.payload_bytes, dtype=np.uint8)
    if field == "FLOAT":  # finite values only, so that the comparison is of numbers
        floats = rng.normal(0, 1e3, layout.payload_bytes // 4).astype(header.dtype)
        raw[5:] = floats.view(np.uint8)
    (tmp_path / "v.raw").write_bytes(raw.tobytes())
    write_hdr(tmp_path / "v.hdr", header)
    for budget in (4 * PS, 1 << 22):
        source = open_hdr(tmp_path / "v.hdr", budget=budget, page_size=PS)
        try:
            mapped = np.memmap(tmp_path / "v.raw", dtype=header.dtype, mode="r", offset=5,
                               shape=layout.file_shape + (channels,))
            want = _expected(mapped, layout.axes).astype(header.dtype.newbyteorder("="))
            _check_reads(source, want if channels > 1 else want[..., 0], rng)
        finally:
            source.close()


# --- value_range and convert ---------------------------------------------------------------


def test_value_range_matches_numpy(tmp_path: Path, copies: str) -> None:
    rng = np.random.default_rng(5)
    volb = rng.integers(0, 256, (21, 6, 17, 4), dtype=np.uint8)
    _write_vol(tmp_path / "v.volb", "VOLB", volb)
    found = value_range(open_vol(tmp_path / "v.volb", page_size=PS, budget=4 * PS), budget=8 * PS)
    assert found.minimum == tuple(int(v) for v in volb.min(axis=(0, 1, 2)))
    assert found.maximum == tuple(int(v) for v in volb.max(axis=(0, 1, 2)))
    floats = rng.normal(0, 100, (15, 8, 33)).astype(">f4")
    floats[3, 2, 1], floats[7, 7, 7], floats[0, 0, 0] = np.nan, np.inf, -np.inf
    (tmp_path / "f.raw").write_bytes(floats.tobytes())
    write_hdr(tmp_path / "f.hdr", MeshHeader("f.raw", (15, 8, 33), field_type="FLOAT"))
    found = value_range(open_hdr(tmp_path / "f.hdr", page_size=PS, budget=4 * PS), budget=8 * PS)
    finite = floats[np.isfinite(floats)]
    assert found == type(found)((float(finite.min()),), (float(finite.max()),), 3)


@pytest.mark.parametrize("destination", ["out.vols", "out.hdr", "out.nii", "out.npy"])
def test_convert_writes_the_same_voxels(tmp_path: Path, copies: str, destination: str) -> None:
    rng = np.random.default_rng(9)
    file_array = rng.integers(0, 256, (23, 19, 37), dtype=np.uint8)
    _write_vol(tmp_path / "v.vols", "VOLS", file_array)
    source = open_vol(tmp_path / "v.vols", page_size=PS, budget=4 * PS)
    convert(source, tmp_path / destination, budget=1 << 20)
    assert np.array_equal(np.asarray(open_volume(tmp_path / destination)), file_array.transpose(2, 1, 0))

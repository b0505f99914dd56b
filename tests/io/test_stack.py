"""Multi-page TIFF stacks: round trips through OpenImageIO, and files laid out by hand.

The hand-built files and the IFD walker below are a second, independent TIFF
implementation (struct + numpy), so a mistake shared by writer and reader (an axis swap,
a page order) cannot cancel out.
"""

from __future__ import annotations

import struct
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError, UnsupportedDtypeError
from haarvol.io import open_volume
from haarvol.io.sources.tiff import TiffStack, TiffStackWriter, check_directory_chain, open_tiff_stack, write_tiff_stack
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.source import VolumeProxy

_SAMPLE_FORMAT = {"u": 1, "i": 2, "f": 3}
_FIELD = {1: "B", 2: "s", 3: "H", 4: "I", 5: "II"}


def random_volume(shape: tuple[int, ...], dtype: type, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return (rng.normal(size=shape) * 1e3).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dtype)


def tiff_bytes(pages: Sequence[np.ndarray], *, byteorder: str = "<", description: str | None = None,
               resolution: tuple[float, float, int] | None = None, extra_samples: int | None = None) -> bytes:
    """An uncompressed, one-strip-per-page TIFF; each page is (h, w) or (h, w, c)."""
    head = (b"II" if byteorder == "<" else b"MM") + struct.pack(byteorder + "HI", 42, 8)
    body = bytearray(head)
    ifd_offsets = []
    for page in pages:
        page = page if page.ndim == 3 else page[..., None]
        height, width, channels = page.shape
        pixels = page.astype(page.dtype.newbyteorder(byteorder)).tobytes()
        pixel_offset = len(body)
        body += pixels
        extras: list[tuple[int, int, list]] = []
        if description is not None:
            text = description.encode() + b"\0"
            extras.append((270, 2, [text]))
        if resolution is not None:
            xres, yres, unit = resolution
            extras += [(282, 5, [(round(xres * 1000), 1000)]), (283, 5, [(round(yres * 1000), 1000)]), (296, 3, [unit])]
        if extra_samples is not None:
            extras.append((338, 3, [extra_samples]))
        tags = sorted([
            (256, 4, [width]), (257, 4, [height]), (258, 3, [page.dtype.itemsize * 8] * channels), (259, 3, [1]),
            (262, 3, [2 if channels >= 3 else 1]), (273, 4, [pixel_offset]), (277, 3, [channels]),
            (278, 4, [height]), (279, 4, [len(pixels)]), (284, 3, [1]),
            (339, 3, [_SAMPLE_FORMAT[page.dtype.kind]] * channels),
        ] + extras)
        if len(body) % 2:
            body += b"\0"
        ifd = len(body)
        ifd_offsets.append(ifd)
        data_area = ifd + 2 + 12 * len(tags) + 4
        entries, blobs = b"", b""
        for tag, kind, values in tags:
            if kind == 2:
                raw, count = values[0], len(values[0])
            elif kind == 5:
                raw, count = b"".join(struct.pack(byteorder + "II", *v) for v in values), len(values)
            else:
                raw, count = struct.pack(byteorder + _FIELD[kind] * len(values), *values), len(values)
            if len(raw) <= 4:
                entries += struct.pack(byteorder + "HHI", tag, kind, count) + raw.ljust(4, b"\0")
            else:
                entries += struct.pack(byteorder + "HHII", tag, kind, count, data_area + len(blobs))
                blobs += raw + (b"\0" if len(raw) % 2 else b"")
        body += struct.pack(byteorder + "H", len(tags)) + entries + b"\0\0\0\0" + blobs
    for previous, following in zip(ifd_offsets, ifd_offsets[1:] + [0]):
        count = struct.unpack(byteorder + "H", body[previous : previous + 2])[0]
        struct.pack_into(byteorder + "I", body, previous + 2 + 12 * count, following)
    struct.pack_into(byteorder + "I", body, 4, ifd_offsets[0])
    return bytes(body)


def walk_ifds(path: Path) -> list[dict[int, tuple]]:
    """Every page's tags as {tag: values}, read with struct alone."""
    data = path.read_bytes()
    order = {b"II": "<", b"MM": ">"}[data[:2]]
    assert struct.unpack(order + "H", data[2:4])[0] == 42
    sizes = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 16: 8}
    codes = {1: "B", 2: "c", 3: "H", 4: "I", 5: "II", 16: "Q"}
    pages = []
    offset = struct.unpack(order + "I", data[4:8])[0]
    while offset:
        (count,) = struct.unpack(order + "H", data[offset : offset + 2])
        tags = {}
        for i in range(count):
            entry = data[offset + 2 + 12 * i : offset + 14 + 12 * i]
            tag, kind, n = struct.unpack(order + "HHI", entry[:8])
            size = sizes[kind] * n
            start = struct.unpack(order + "I", entry[8:])[0] if size > 4 else offset + 2 + 12 * i + 8
            tags[tag] = struct.unpack(order + codes[kind] * n, data[start : start + size])
        pages.append(tags)
        offset = struct.unpack(order + "I", data[offset + 2 + 12 * count : offset + 6 + 12 * count])[0]
    return pages


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.int16, np.int8, np.uint32, np.int32, np.float64])
@pytest.mark.parametrize("channels", [1, 4])
def test_round_trip_keeps_values_dtype_and_axes(tmp_path: Path, dtype: type, channels: int) -> None:
    shape = (5, 7, 9) + ((channels,) if channels > 1 else ())
    data = random_volume(shape, dtype)
    path = write_tiff_stack(tmp_path / "stack.tif", data)
    source = open_tiff_stack(path)
    assert isinstance(source, TiffStack)
    assert source.shape == shape and source.dtype == dtype and source.channels == channels
    assert source.spacing == (1.0, 1.0, 1.0) and source.format == "tiff"
    volume = VolumeProxy(source)
    read = volume[...]
    assert read.dtype == dtype
    np.testing.assert_array_equal(read, data)
    np.testing.assert_array_equal(volume[4, 1:6, ::-3], data[4, 1:6, ::-3])
    pages = walk_ifds(path)
    assert len(pages) == 5
    assert {(p[256][0], p[257][0], p[277][0]) for p in pages} == {(9, 7, channels)}  # width x, length y
    assert pages[0][258] == (np.dtype(dtype).itemsize * 8,) * channels
    source.close()


def test_rgba_keeps_colour_under_zero_alpha(tmp_path: Path) -> None:
    data = random_volume((3, 5, 6, 4), np.uint8, seed=4)
    data[..., 3] = 0  # premultiplying by alpha would zero every colour
    source = open_tiff_stack(write_tiff_stack(tmp_path / "rgba.tif", data, compression="lzw"))
    np.testing.assert_array_equal(VolumeProxy(source)[...], data)


def test_phantom_round_trip_and_registry(tmp_path: Path) -> None:
    hu = shepp_logan((6, 10, 14))
    path = write_tiff_stack(tmp_path / "phantom.tiff", hu)
    volume = open_volume(path)
    assert volume.shape == (6, 10, 14) and volume.dtype == np.int16
    np.testing.assert_array_equal(volume[...], hu)


@pytest.mark.parametrize(("compression", "tag"), [("zip", 8), ("lzw", 5), ("none", 1)])
def test_compression_is_lossless_and_recorded(tmp_path: Path, compression: str, tag: int) -> None:
    data = random_volume((3, 4, 5), np.uint16, seed=2)
    path = write_tiff_stack(tmp_path / "c.tif", data, compression=compression)
    assert {p[259] for p in walk_ifds(path)} == {(tag,)}
    np.testing.assert_array_equal(VolumeProxy(open_tiff_stack(path))[...], data)


def test_uncompressed_pages_hold_the_array_bytes_in_row_order(tmp_path: Path) -> None:
    data = random_volume((4, 5, 7, 3), np.uint16, seed=6)
    path = write_tiff_stack(tmp_path / "raw.tif", data, compression="none")
    raw = path.read_bytes()
    for z, tags in enumerate(walk_ifds(path)):
        assert tags[284] == (1,)  # samples interleaved per pixel
        strips = b"".join(raw[o : o + n] for o, n in zip(tags[273], tags[279]))
        order = "<" if raw[:2] == b"II" else ">"
        page = np.frombuffer(strips, np.dtype(order + "u2")).reshape(5, 7, 3)
        np.testing.assert_array_equal(page, data[z])


@pytest.mark.parametrize("byteorder", ["<", ">"])
def test_reads_a_hand_built_tiff(tmp_path: Path, byteorder: str) -> None:
    data = random_volume((4, 5, 7), np.float32, seed=7)
    path = tmp_path / "hand.tif"
    path.write_bytes(tiff_bytes(list(data), byteorder=byteorder))
    source = open_tiff_stack(path)
    assert source.shape == (4, 5, 7) and source.dtype == np.float32
    assert source.dtype.isnative
    np.testing.assert_array_equal(VolumeProxy(source)[...], data)


def test_reads_hand_built_unassociated_alpha_as_stored(tmp_path: Path) -> None:
    data = random_volume((2, 3, 4, 4), np.uint8, seed=8)
    data[..., 3] = 7
    path = tmp_path / "alpha.tif"
    path.write_bytes(tiff_bytes(list(data), extra_samples=2))  # 2: unassociated alpha
    np.testing.assert_array_equal(VolumeProxy(open_tiff_stack(path))[...], data)


def test_reads_only_the_pages_of_the_box(tmp_path: Path) -> None:
    data = random_volume((8, 6, 5), np.uint16, seed=9)
    source = open_tiff_stack(write_tiff_stack(tmp_path / "lazy.tif", data))
    assert source.pages_read == 0  # opening reads page headers only
    volume = VolumeProxy(source)
    np.testing.assert_array_equal(volume[2:4, 1:3], data[2:4, 1:3])
    assert source.pages_read == 2
    np.testing.assert_array_equal(volume[7, :, 4], data[7, :, 4])
    assert source.pages_read == 3
    np.testing.assert_array_equal(volume[::-3, 2], data[::-3, 2])  # pages 7, 4, 1: a box of 7 pages
    assert source.pages_read == 10
    source.close()
    with pytest.raises(InvalidInputError, match="closed"):
        volume[0]


def test_spacing_round_trips_through_an_imagej_description(tmp_path: Path) -> None:
    data = random_volume((3, 4, 5), np.uint8)
    path = write_tiff_stack(tmp_path / "s.tif", data, spacing=(2.5, 0.25, 0.5))
    source = open_tiff_stack(path)
    assert source.spacing == pytest.approx((2.5, 0.25, 0.5), rel=1e-6)
    tags = walk_ifds(path)[0]
    assert b"".join(tags[270]).startswith(b"ImageJ=") and tags[296] == (1,)
    with pytest.raises(InvalidInputError, match="spacing"):
        write_tiff_stack(tmp_path / "bad.tif", data, spacing=(1.0, 0.0, 1.0))


def test_imagej_units_are_converted_to_mm(tmp_path: Path) -> None:
    path = tmp_path / "ij.tif"
    pages = list(np.zeros((2, 3, 4), np.uint8))
    description = "ImageJ=1.54f\nimages=2\nslices=2\nunit=micron\nspacing=4.0\nloop=false\n"
    path.write_bytes(tiff_bytes(pages, description=description, resolution=(2.0, 0.5, 1)))
    assert open_tiff_stack(path).spacing == pytest.approx((0.004, 0.002, 0.0005))


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ("unit=mm\nspacing=-4.0", "ImageJ spacing '-4.0' must be positive"),
        ("unit=mm\nspacing=nan", "ImageJ spacing 'nan' must be positive"),
        ("unit=mm\nspacing=inf", "ImageJ spacing 'inf' must be positive"),
        ("unit=mm\nspacing=four", "ImageJ spacing 'four' is not a number"),
        ("unit=m\nspacing=1e308", r"voxel size in mm \(ImageJ spacing, 1/YResolution, 1/XResolution\): expected "
                                  r"three finite numbers > 0, found \(inf, 2000.0, 500.0\)"),
        ("unit=nm\nspacing=1e-320", r"voxel size in mm .*: expected three finite numbers > 0, found \(0.0, 2e-06, "
                                    r"5e-07\)"),
    ],
)
def test_an_imagej_spacing_that_is_no_finite_positive_size_is_refused(tmp_path: Path, fields: str,
                                                                      message: str) -> None:
    path = tmp_path / "ij.tif"
    description = f"ImageJ=1.54f\nimages=2\nslices=2\n{fields}\nloop=false\n"
    path.write_bytes(tiff_bytes(list(np.zeros((2, 3, 4), np.uint8)), description=description, resolution=(2.0, 0.5, 1)))
    with pytest.raises(FormatError, match=rf"^{path}: {message}"):
        open_tiff_stack(path)


def test_plain_resolution_tags_do_not_set_the_spacing(tmp_path: Path) -> None:
    path = tmp_path / "dpi.tif"
    path.write_bytes(tiff_bytes(list(np.zeros((2, 3, 4), np.uint8)), resolution=(72.0, 72.0, 2)))
    source = open_tiff_stack(path)
    assert source.spacing == (1.0, 1.0, 1.0)
    assert source.resolution == (pytest.approx(72.0), pytest.approx(72.0), "in")


def test_the_directory_chain_counts_the_pages_and_refuses_a_loop(tmp_path: Path) -> None:
    path = write_tiff_stack(tmp_path / "whole.tif", random_volume((7, 10, 13), np.uint16, seed=4))
    assert check_directory_chain(path) == 7
    looped = bytearray(tiff_bytes(list(np.zeros((2, 3, 4), np.uint8))))
    first = int.from_bytes(looped[4:8], "little")
    entries = int.from_bytes(looped[first:first + 2], "little")
    looped[first + 2 + 12 * entries:first + 6 + 12 * entries] = first.to_bytes(4, "little")  # next -> itself
    (tmp_path / "loop.tif").write_bytes(bytes(looped))
    with pytest.raises(FormatError, match="loop.tif: page 1: its directory at offset .* loops back"):
        check_directory_chain(tmp_path / "loop.tif")


def test_a_stack_that_lost_pages_is_refused_not_shortened(tmp_path: Path) -> None:
    path = write_tiff_stack(tmp_path / "cut.tif", random_volume((7, 10, 13), np.uint16, seed=4))  # no ImageJ text
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # the later pages' directories are gone
    # found by haarvol's own walk of the directory chain, whatever libtiff version is installed
    with pytest.raises(FormatError, match=r"cut.tif: page \d: its directory .* past the end of the \d+-byte file"):
        open_tiff_stack(path)
    counted = tmp_path / "counted.tif"
    description = "ImageJ=1.54f\nimages=3\nslices=3\n"
    counted.write_bytes(tiff_bytes(list(np.zeros((2, 3, 4), np.uint8)), description=description))
    with pytest.raises(FormatError, match="counted.tif: the ImageJ description counts images=3, the file holds 2"):
        open_tiff_stack(counted)


def test_the_writer_takes_whole_pages_in_order_and_commits_only_a_full_stack(tmp_path: Path) -> None:
    data = random_volume((3, 4, 5), np.uint16, seed=8)
    target = tmp_path / "pages.tif"
    with pytest.raises(InvalidInputError, match=r"whole pages, in order: expected a box at \(0, 0, 0\)"):
        with TiffStackWriter(target, data.shape, data.dtype) as writer:
            writer.write_box((1, 0, 0), data[1:2])
    with pytest.raises(InvalidInputError, match=r"pages.tif: 2 of 3 pages written"):
        with TiffStackWriter(target, data.shape, data.dtype) as writer:
            writer.write_box((0, 0, 0), data[:2])
    assert list(tmp_path.iterdir()) == []
    with TiffStackWriter(target, data.shape, data.dtype) as writer:
        assert writer.slab_axis == 0 and writer.paths == (target,)
        writer.write_box((0, 0, 0), data[:2])
        writer.write_box((2, 0, 0), data[2:])
    np.testing.assert_array_equal(VolumeProxy(open_tiff_stack(target))[...], data, strict=True)


def test_pages_of_different_size_or_format_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "mixed.tif"
    pages = [np.zeros((3, 4), np.uint8), np.zeros((3, 4), np.uint8), np.zeros((3, 5), np.uint8)]
    path.write_bytes(tiff_bytes(pages))
    with pytest.raises(FormatError, match=r"mixed.tif: page 2 is 5x3 pixels, 1 channels of uint8; "
                                          r"page 0 is 4x3 pixels, 1 channels of uint8") as info:
        open_tiff_stack(path)
    assert isinstance(info.value, OSError)
    path.write_bytes(tiff_bytes([np.zeros((3, 4), np.uint8), np.zeros((3, 4), np.uint16)]))
    with pytest.raises(FormatError, match=r"page 1 is 4x3 pixels, 1 channels of uint16; page 0 .* of uint8"):
        open_tiff_stack(path)


def test_pages_written_by_openimageio_with_different_channels_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "channels.tif"
    specs = [oiio.ImageSpec(4, 3, 1, "uint8"), oiio.ImageSpec(4, 3, 3, "uint8")]
    out = oiio.ImageOutput.create("tiff")
    assert out.open(str(path), specs)
    assert out.write_image(np.zeros((3, 4, 1), np.uint8))
    assert out.open(str(path), specs[1], "AppendSubimage")
    assert out.write_image(np.zeros((3, 4, 3), np.uint8))
    assert out.close()
    with pytest.raises(FormatError, match=r"page 1 is 4x3 pixels, 3 channels of uint8"):
        open_tiff_stack(path)


def test_missing_and_non_tiff_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match=r"nope.tif: no such file"):
        open_tiff_stack(tmp_path / "nope.tif")
    garbage = tmp_path / "garbage.tif"
    garbage.write_bytes(b"this is not an image" * 10)
    with pytest.raises(FormatError, match=r"garbage.tif: not a readable TIFF"):
        open_tiff_stack(garbage)
    png = tmp_path / "really.png"
    out = oiio.ImageOutput.create(str(png))
    assert out.open(str(png), oiio.ImageSpec(4, 3, 1, "uint8")) and out.write_image(np.zeros((3, 4, 1), np.uint8))
    out.close()
    disguised = tmp_path / "disguised.tif"
    disguised.write_bytes(png.read_bytes())
    with pytest.raises(FormatError, match=r"disguised.tif: not a TIFF \(OpenImageIO reads it as png\)"):
        open_tiff_stack(disguised)


def test_writer_refusals_leave_no_file(tmp_path: Path) -> None:
    target = tmp_path / "out.tif"
    with pytest.raises(UnsupportedDtypeError, match="cannot write bool"):
        write_tiff_stack(target, np.zeros((2, 3, 4), bool))
    with pytest.raises(UnsupportedDtypeError, match="cannot write float16"):
        write_tiff_stack(target, np.zeros((2, 3, 4), np.float16))
    with pytest.raises(InvalidInputError, match="compression 'jpeg'"):
        write_tiff_stack(target, np.zeros((2, 3, 4), np.uint8), compression="jpeg")
    with pytest.raises(InvalidInputError, match=r"got shape \(3, 4\)"):
        write_tiff_stack(target, np.zeros((3, 4), np.uint8))
    with pytest.raises(InvalidInputError, match=r"got shape \(0, 3, 4\)"):
        write_tiff_stack(target, np.zeros((0, 3, 4), np.uint8))
    assert list(tmp_path.iterdir()) == []


def test_writer_replaces_atomically_and_accepts_any_layout(tmp_path: Path) -> None:
    target = tmp_path / "out.tif"
    target.write_bytes(b"old")
    data = random_volume((3, 6, 5), np.uint16, seed=11)
    view = np.asfortranarray(data).astype(">u2")  # non-contiguous order and big-endian input
    write_tiff_stack(target, view)
    assert [p.name for p in tmp_path.iterdir()] == ["out.tif"]  # no temporary left behind
    np.testing.assert_array_equal(VolumeProxy(open_tiff_stack(target))[...], data)


def test_missing_openimageio_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "OpenImageIO", None)  # what an environment without it imports
    with pytest.raises(MissingDependencyError, match=r"pip install haarvol\[io\]"):
        open_tiff_stack(tmp_path / "x.tif")
    with pytest.raises(MissingDependencyError, match=r"pip install haarvol\[io\]"):
        write_tiff_stack(tmp_path / "x.tif", np.zeros((1, 2, 2), np.uint8))

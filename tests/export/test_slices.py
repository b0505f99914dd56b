"""Image stacks through OpenImageIO: slice folders (EXR/PNG/TIFF along any axis) and the
multi-page TIFF of haarvol.io.sources.tiff, written by the export and read back bit-exactly,
one slice at a time."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

import haarvol
from haarvol.errors import FormatError, InvalidInputError, UnsupportedDtypeError
from haarvol.io.exports.levels import export
from haarvol.io.sources.slices import MANIFEST, open_slices, write_slices
from haarvol.io.sources.tiff import open_tiff_stack
from haarvol.volume.ops import convert
from haarvol.volume.source import VolumeProxy

SHAPE = (5, 6, 7)   # three different lengths: a swapped axis changes the shape


def _volume(dtype: str, channels: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = SHAPE + ((channels,) if channels > 1 else ())
    dt = np.dtype(dtype)
    if dt.kind == "f":
        data = rng.normal(scale=1000.0, size=shape).astype(dt)
        data.flat[:3] = [0.0, -0.0, np.finfo(dt).tiny]    # signed zero and a subnormal survive bit for bit
        return data
    info = np.iinfo(dt)
    data = rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dt)
    data.flat[:2] = [info.min, info.max]
    return data


CASES = [("png", "u1", 1), ("png", "u2", 1), ("png", "u1", 4), ("png", "u2", 3), ("exr", "f4", 1), ("exr", "f2", 1),
         ("exr", "u4", 1), ("exr", "f4", 4), ("tif", "u1", 1), ("tif", "u2", 1), ("tif", "f4", 2), ("tif", "i2", 1),
         ("tif", "f8", 1)]


@pytest.mark.parametrize("fmt,dtype,channels", CASES)
def test_slices_round_trip_bit_exactly_along_every_axis(tmp_path: Path, fmt: str, dtype: str, channels: int) -> None:
    data = _volume(dtype, channels, seed=len(fmt) + channels)
    for axis in (0, 1, 2):
        folder = tmp_path / f"axis{axis}"
        report = write_slices(folder, data, axis=axis, format=fmt, spacing=(3.0, 2.0, 0.5), name="s")
        assert len(report.files) == SHAPE[axis]
        # an independent look at one file: rows and columns are the other two axes, in order
        image = oiio.ImageBuf(str(report.files[1]))
        rows, cols = [n for a, n in enumerate(SHAPE) if a != axis]
        assert (image.spec().height, image.spec().width, image.spec().nchannels) == (rows, cols, channels)
        stack = open_slices(folder)
        assert stack.shape == data.shape and stack.dtype == data.dtype and stack.spacing == (3.0, 2.0, 0.5)
        back = stack.read_box((0, 0, 0), SHAPE)
        assert back.tobytes() == np.ascontiguousarray(data).tobytes(), (fmt, dtype, channels, axis)
        assert stack.slices_read == SHAPE[axis]


def test_reading_decodes_only_the_slices_a_box_needs(tmp_path: Path) -> None:
    data = _volume("u2", 1, seed=9)
    write_slices(tmp_path, data, axis=2, format="png")
    stack = open_slices(tmp_path)
    box = stack.read_box((1, 2, 3), (4, 5, 5))
    assert np.array_equal(box, data[1:4, 2:5, 3:5]) and stack.slices_read == 2
    proxy = VolumeProxy(stack)
    assert np.array_equal(proxy[:, 4, 6], data[:, 4, 6]) and stack.slices_read == 3
    # a real source: anything that takes one converts it slab by slab
    target = convert(stack, tmp_path / "copy.npy")
    assert np.array_equal(np.load(target), data)


def test_a_folder_without_manifest_is_read_in_number_order(tmp_path: Path) -> None:
    data = _volume("u1", 1, seed=4)
    for z in range(SHAPE[0]):   # written by OpenImageIO alone, named as other tools do
        name = tmp_path / f"img_{z * 5}.png"   # img_0, img_5, img_10, ... sorts wrongly as text
        buf = oiio.ImageBuf(oiio.ImageSpec(SHAPE[2], SHAPE[1], 1, "uint8"))
        buf.set_pixels(oiio.ROI(), data[z].reshape(SHAPE[1], SHAPE[2], 1))
        assert buf.write(str(name))
    stack = open_slices(tmp_path, spacing=(2.0, 1.0, 1.0))
    assert stack.shape == SHAPE and np.array_equal(stack.read_box((0, 0, 0), SHAPE), data)
    assert [f.name for f in stack.files][:3] == ["img_0.png", "img_5.png", "img_10.png"]
    odd = oiio.ImageBuf(oiio.ImageSpec(3, 3, 1, "uint8"))
    assert odd.write(str(tmp_path / "img_99.png"))
    with pytest.raises(FormatError, match="img_99.png: 3x3 pixels"):
        open_slices(tmp_path)


def test_slice_errors_are_clear(tmp_path: Path) -> None:
    with pytest.raises(UnsupportedDtypeError, match="PNG slices cannot hold int16"):
        write_slices(tmp_path / "a", np.zeros(SHAPE, np.int16), format="png")
    with pytest.raises(UnsupportedDtypeError, match="EXR slices cannot hold float64"):
        write_slices(tmp_path / "a", np.zeros(SHAPE), format="exr")
    with pytest.raises(InvalidInputError, match="axis must be 0"):
        write_slices(tmp_path / "a", np.zeros(SHAPE, np.uint8), axis=3)
    with pytest.raises(InvalidInputError, match="not one of png, exr, tif"):
        write_slices(tmp_path / "a", np.zeros(SHAPE, np.uint8), format="jpg")
    report = write_slices(tmp_path / "b", np.zeros(SHAPE, np.uint8), axis=1)
    with pytest.raises(InvalidInputError, match="along axis 1"):
        open_slices(tmp_path / "b", axis=0)
    report.files[2].unlink()
    with pytest.raises(FormatError, match=r"missing, first slice_0002.png"):
        open_slices(tmp_path / "b")
    (tmp_path / "b" / MANIFEST).write_text("{broken")
    with pytest.raises(FormatError, match="slices.json: not valid JSON"):
        open_slices(tmp_path / "b")
    with pytest.raises(FormatError, match="no such folder"):
        open_slices(tmp_path / "none")


def test_export_writes_tiff_stacks_and_slices_of_every_level(tmp_path: Path, colin) -> None:
    report = export(colin.url, all_levels=True, tiff=tmp_path / "tiff" / "colin.tif",
                    slices=tmp_path / "slices", slice_axis="y", slice_format="png")
    store = haarvol.open(colin.url)
    for item in report.levels:
        k = item.level
        expected = store.read(k)
        tiff = open_tiff_stack(tmp_path / "tiff" / f"colin_level{k}.tif")
        # dz only: OpenImageIO drops an X/YResolution below 1 pixel per unit, so io/sources/tiff.py
        # cannot record dy, dx > 1 mm (a stack.py limitation, reported; slices.json keeps all three)
        assert tiff.dtype == np.uint8 and tiff.spacing[0] == pytest.approx(2.0 ** k)
        assert np.array_equal(tiff.read_box((0, 0, 0), expected.shape), expected)
        tiff.close()
        stack = open_slices(tmp_path / "slices" / f"level{k}")
        assert stack.spacing == pytest.approx((2.0 ** k,) * 3)
        assert stack.axis == 1 and len(stack.files) == expected.shape[1]
        assert np.array_equal(stack.read_box((0, 0, 0), expected.shape), expected)
        manifest = json.loads((tmp_path / "slices" / f"level{k}" / MANIFEST).read_text())
        assert manifest["metadata"] == {"source": colin.url, "level": k, "lo": [0, 0, 0]}


def test_export_of_one_level_uses_the_names_given(tmp_path: Path, phantom) -> None:
    roi = ((2, 18), (0, 27), (5, 30))
    report = export(phantom.url, level=1, roi=roi, tiff=tmp_path / "ct.tiff", slices=tmp_path / "exr",
                    slice_format="tif", slice_axis=2)
    expected = haarvol.open(phantom.url).read(1, roi=roi)
    assert report.levels[0].shape == expected.shape
    tiff = open_tiff_stack(tmp_path / "ct.tiff")
    assert tiff.dtype == np.int16 and np.array_equal(tiff.read_box((0, 0, 0), expected.shape), expected)
    tiff.close()
    assert np.array_equal(open_slices(tmp_path / "exr").read_box((0, 0, 0), expected.shape), expected)

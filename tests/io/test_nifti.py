"""The NIfTI reader against nibabel (an independent implementation) and bad files."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import nibabel
import numpy as np
import pytest

from haarvol.errors import FormatError
from haarvol.io.sources.nifti import open_nifti
from haarvol.volume.source import VolumeProxy


def read_nifti(path):
    return VolumeProxy(open_nifti(path))

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.nii.gz"
NIBABEL_DATA = Path(nibabel.__file__).parent / "tests" / "data"


@pytest.mark.parametrize("path", [SAMPLE, NIBABEL_DATA / "anatomical.nii"])
def test_matches_nibabel_in_zyx_order(path: Path) -> None:
    ours = read_nifti(path)
    image = nibabel.load(path)
    theirs = np.asanyarray(image.dataobj.get_unscaled())
    # nibabel indexes (x, y, z); haarvol is C-ordered with x fastest: (z, y, x)
    assert ours.shape == tuple(reversed(theirs.shape))
    assert ours.dtype == image.get_data_dtype().newbyteorder("=")
    np.testing.assert_array_equal(ours[...], theirs.transpose())
    np.testing.assert_array_equal(ours[3:9, ::-3, 5], theirs.transpose()[3:9, ::-3, 5])
    zooms = image.header.get_zooms()
    assert ours.spacing == tuple(float(z) for z in reversed(zooms[:3]))
    slope, inter = image.header.get_slope_inter()
    assert (ours.source.scl_slope, ours.source.scl_inter) == (slope or 1.0, inter or 0.0)


def test_three_distinct_axis_lengths_keep_their_places(tmp_path: Path) -> None:
    data = np.arange(3 * 4 * 5, dtype=np.int16).reshape(5, 4, 3)  # nibabel order (x=5, y=4, z=3)
    image = nibabel.Nifti1Image(data, np.diag([0.5, 0.75, 2.0, 1.0]))
    path = tmp_path / "axes.nii.gz"
    nibabel.save(image, path)
    ours = read_nifti(path)
    assert ours.shape == (3, 4, 5)
    assert ours.spacing == (2.0, 0.75, 0.5)
    assert ours[2, 1, 4] == data[4, 1, 2]


def test_four_dimensional_data_is_refused() -> None:
    with pytest.raises(FormatError, match=r"4-D data \(128, 96, 24, 2\); only 3-D"):
        read_nifti(NIBABEL_DATA / "example4d.nii.gz")


def _header(path: Path) -> bytearray:
    return bytearray(gzip.open(path).read())


@pytest.mark.parametrize(
    ("offset", "value", "message"),
    [
        (0, struct.pack("<i", 123), "offset 0: sizeof_hdr"),
        (344, b"abcd", "offset 344: magic"),
        (70, struct.pack("<h", 99), "offset 70: datatype 99"),
        (72, struct.pack("<h", 16), "offset 72: bitpix 16"),
        (40, struct.pack("<h", 9), "offset 40: dim"),
        (108, struct.pack("<f", 10.0), "offset 108: vox_offset"),
    ],
)
def test_corrupt_headers_name_the_field(tmp_path: Path, offset: int, value: bytes, message: str) -> None:
    raw = _header(SAMPLE)
    raw[offset : offset + len(value)] = value
    path = tmp_path / "bad.nii"
    path.write_bytes(bytes(raw))
    with pytest.raises(FormatError, match=message) as info:
        read_nifti(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, OSError)


def test_truncated_voxel_data_is_refused(tmp_path: Path) -> None:
    raw = _header(SAMPLE)
    path = tmp_path / "short.nii"
    path.write_bytes(bytes(raw[:-1000]))
    with pytest.raises(FormatError, match="voxel data at offset 352 is"):
        read_nifti(path)


def test_short_file_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "tiny.nii"
    path.write_bytes(b"\x5c\x01\x00\x00")
    with pytest.raises(FormatError, match="header is 4 bytes, expected 348"):
        read_nifti(path)
    with pytest.raises(FormatError, match="no such file"):
        read_nifti(tmp_path / "absent.nii")

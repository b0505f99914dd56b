"""The Mesh Viewer .hdr sidecar: every key, raw 16-bit and float data, bad headers."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from haarvol.cli import main
from haarvol.errors import FormatError, HaarvolWarning
from haarvol.io import open_volume
from haarvol.io.sources.hdr import MeshHeader, open_hdr, read_hdr
from haarvol.io.sources.vol import VOLC_BITS, create_vol
from haarvol.volume.phantom import shepp_logan

FULL = """# Comment Line
Datafile:    ct.raw
Resolution:  7 6 5
Spacing:     0.5 0.75 2.0
VoxelType:   SCALAR
FieldType:   SHORT
MinVal:      -1024
MaxVal:      3071
ByteOrder:   LSB
CoordSystem: LEFT_HANDED
SkipBytes:   3
"""


def _file_order(zyx: np.ndarray) -> np.ndarray:
    """haarvol (z, y, x) -> the VOL family's file order (x, y, z), C-contiguous."""
    return np.ascontiguousarray(zyx.transpose(2, 1, 0, *range(3, zyx.ndim)))


def test_every_key_parses_and_round_trips() -> None:
    header = MeshHeader.parse(FULL, "ct.hdr")
    assert header.resolution == (7, 6, 5) and header.spacing == (0.5, 0.75, 2.0)
    assert header.zyx_spacing == (2.0, 0.75, 0.5)
    assert (header.voxel_type, header.channels, header.field_type) == ("SCALAR", 1, "SHORT")
    assert (header.min_val, header.max_val) == (-1024.0, 3071.0)
    assert (header.byte_order, header.coord_system, header.skip_bytes) == ("LSB", "LEFT_HANDED", 3)
    assert header.dtype == np.dtype("<i2")
    assert MeshHeader.parse(header.to_text()) == header


def test_raw_signed_16_bit_ct_little_endian(tmp_path: Path) -> None:
    ct = np.random.default_rng(2).integers(-1024, 3072, (5, 6, 7)).astype(np.int16)
    (tmp_path / "ct.raw").write_bytes(b"abc" + _file_order(ct).astype("<i2").tobytes())
    (tmp_path / "ct.hdr").write_text(FULL)
    volume = open_volume(tmp_path / "ct.hdr")
    assert volume.shape == (5, 6, 7) and volume.dtype == np.int16
    assert open_hdr(tmp_path / "ct.hdr").header == MeshHeader.parse(FULL)  # CoordSystem etc. kept, not applied
    assert volume.spacing == (2.0, 0.75, 0.5)
    np.testing.assert_array_equal(volume[...], ct)
    np.testing.assert_array_equal(volume[2:4, ::-1, 6], ct[2:4, ::-1, 6])


@pytest.mark.parametrize(("field", "dtype"), [("FLOAT", ">f4"), ("INT", ">i4"), ("BYTE", "u1")])
def test_big_endian_types_and_multi_channels(tmp_path: Path, field: str, dtype: str) -> None:
    data = (np.random.default_rng(3).standard_normal((4, 3, 2, 3)) * 100).astype(dtype)
    (tmp_path / "m.raw").write_bytes(_file_order(data).tobytes())
    (tmp_path / "m.hdr").write_text(
        f"Datafile: m.raw\nResolution: 2 3 4\nVoxelType: MULTI 3\nFieldType: {field}\nByteOrder: MSB\n"
    )
    volume = open_volume(tmp_path / "m.hdr")
    assert volume.shape == (4, 3, 2, 3) and volume.channels == 3
    np.testing.assert_array_equal(volume[...], data.astype(np.dtype(dtype).newbyteorder("=")))


def test_the_toolkit_example_skips_a_volc_header(tmp_path: Path) -> None:
    """SkipBytes: 18 over a #VOLC file reads its words as two big-endian INTs per voxel."""
    rng = np.random.default_rng(4)
    colours = np.stack([rng.integers(0, 1 << b, (3, 4, 5)) for b in VOLC_BITS], axis=-1).astype(np.uint16)
    with create_vol(tmp_path / "c.volc", colours.shape, hash_magic=True) as writer:
        writer.write_box((0, 0, 0), colours)
    (tmp_path / "c.hdr").write_text("Datafile: c.volc\nResolution: 5 4 3\nVoxelType: MULTI 2\nFieldType: INT\n"
                                    "ByteOrder: MSB\nSkipBytes: 18\n")
    words = open_volume(tmp_path / "c.hdr")[...].view(np.uint32)
    np.testing.assert_array_equal(words[..., 0] >> 22, colours[..., 0])
    np.testing.assert_array_equal(words[..., 1] & 0xFFFF, colours[..., 4])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("Datafile: a\nResolution: 1 1 1\nColour: red\n", "line 3: unknown key 'Colour'"),
        ("Datafile: a\nResolution: 1 1\n", r"line 2: Resolution: bad value '1 1': three positive integers"),
        ("Datafile: a\nResolution: 1 0 1\n", "three positive integers"),
        ("Datafile: a\nResolution: 1 1 1\nSpacing: 1 -1 1\n", "line 3: Spacing: bad value"),
        ("Datafile: a\nResolution: 1 1 1\nVoxelType: MULTI x\n", "line 3: VoxelType: bad value 'MULTI x'"),
        ("Datafile: a\nResolution: 1 1 1\nVoxelType: GREY\n", "SCALAR, RGB, RGBA or MULTI N expected"),
        ("Datafile: a\nResolution: 1 1 1\nFieldType: DOUBLE\n", "line 3: FieldType: bad value 'DOUBLE'"),
        ("Datafile: a\nResolution: 1 1 1\nByteOrder: PDP\n", "MSB or LSB expected"),
        ("Datafile: a\nResolution: 1 1 1\nCoordSystem: UP\n", "RIGHT_HANDED or LEFT_HANDED"),
        ("Datafile: a\nResolution: 1 1 1\nSkipBytes: -2\n", "SkipBytes: bad value '-2'"),
        ("Datafile: a\nResolution: 1 1 1\nMinVal: nan\n", "MinVal: bad value 'nan'"),
        ("Datafile: a\nResolution: 1 1 1\nResolution: 1 1 1\n", "line 3: Resolution given twice"),
        ("Resolution: 1 1 1\n", "the required key Datafile is missing"),
        ("Datafile: a\njust words\n", "line 2: unknown key 'just words'"),
    ],
)
def test_bad_headers_name_line_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.hdr"
    path.write_text(text)
    with pytest.raises(FormatError, match=message) as info:
        read_hdr(path)
    assert str(path) in str(info.value)


def test_data_file_must_match_the_header(tmp_path: Path) -> None:
    (tmp_path / "d.raw").write_bytes(bytes(10))
    (tmp_path / "d.hdr").write_text("Datafile: d.raw\nResolution: 3 3 3\nFieldType: SHORT\n")
    with pytest.raises(FormatError, match=r"expected 54 bytes .* found 10"):
        open_volume(tmp_path / "d.hdr")
    (tmp_path / "e.hdr").write_text("Datafile: missing.raw\nResolution: 3 3 3\n")
    with pytest.raises(FormatError, match="missing.raw: cannot open"):
        open_volume(tmp_path / "e.hdr")
    (tmp_path / "f.hdr").write_bytes(b"Datafile: \xff\n")
    with pytest.raises(FormatError, match="not ASCII text"):
        read_hdr(tmp_path / "f.hdr")


def test_a_c_order_raw_is_read_with_order_x_fastest_and_flagged_without_it(tmp_path: Path) -> None:
    """``numpy.tofile`` of a (z, y, x) array is X fastest; described as VOL order it
    would come out scrambled: the reader warns, and ``Order: X_FASTEST`` reads it exactly."""
    ct = shepp_logan((24, 30, 40))  # int16, three different lengths
    ct.tofile(tmp_path / "ct.raw")
    header = "Datafile: ct.raw\nResolution: 40 30 24\nFieldType: SHORT\nByteOrder: LSB\n"
    (tmp_path / "vol-order.hdr").write_text(header)
    with pytest.warns(HaarvolWarning, match=r"vol-order.hdr: the data look stored in the other order.*X_FASTEST"):
        open_volume(tmp_path / "vol-order.hdr")
    (tmp_path / "c-order.hdr").write_text(header + "Order: X_FASTEST\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(open_volume(tmp_path / "c-order.hdr")[...], ct)
    # data really in VOL order (X slowest) raise no warning
    np.ascontiguousarray(ct.transpose(2, 1, 0)).tofile(tmp_path / "vol.raw")
    (tmp_path / "vol.hdr").write_text(header.replace("ct.raw", "vol.raw"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(open_volume(tmp_path / "vol.hdr")[...], ct)
    with pytest.raises(FormatError, match="line 5: Order: bad value 'Y_FASTEST'"):
        MeshHeader.parse(header + "Order: Y_FASTEST\n", "bad.hdr")


def test_an_encode_gives_the_order_warning_once_not_once_per_brick(tmp_path: Path, capsys) -> None:
    shepp_logan((64, 70, 80)).tofile(tmp_path / "ct.raw")
    (tmp_path / "ct.hdr").write_text("Datafile: ct.raw\nResolution: 80 70 64\nFieldType: SHORT\nByteOrder: LSB\n")
    assert main(["encode", str(tmp_path / "ct.hdr"), str(tmp_path / "s.zarr"), "--levels", "2", "--chunk", "16"]) == 0
    assert capsys.readouterr().err.count("the data look stored in the other order") == 1  # 19 bricks

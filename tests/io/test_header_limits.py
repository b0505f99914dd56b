"""Header numbers that cannot describe a file are refused before any read is sized from
them (NIfTI, DICOM, TIFF), and the bounded gzip reader behind ``.nii.gz`` reads exactly."""

from __future__ import annotations

import gzip
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from haarvol.errors import FormatError
from haarvol.io.sources.dicom import open_dicom_series
from haarvol.io.sources.gzipped import MAX_RATIO, POINT_BYTES, GzipFile
from haarvol.io.sources.nifti import open_nifti


def nifti_header(shape_xyz: tuple[int, int, int], *, vox_offset: float = 352.0,
                 pixdim: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> bytearray:
    """A little-endian single-file NIfTI-1 header (uint8, no scaling) with its 4 extension bytes."""
    header = bytearray(352)
    struct.pack_into("<i", header, 0, 348)
    struct.pack_into("<8h", header, 40, 3, *shape_xyz, 1, 1, 1, 1)
    struct.pack_into("<2h", header, 70, 2, 8)
    struct.pack_into("<8f", header, 76, 1.0, *pixdim, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<f", header, 108, vox_offset)
    struct.pack_into("<2f", header, 112, 1.0, 0.0)
    header[344:348] = b"n+1\x00"
    return header


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf"), -352.0, 0.0, 352.5])
def test_vox_offset_that_is_not_an_offset_is_refused(tmp_path: Path, suffix: str, value: float) -> None:
    body = bytes(nifti_header((2, 2, 2), vox_offset=value)) + bytes(8)
    path = tmp_path / f"v{suffix}"
    path.write_bytes(gzip.compress(body) if suffix == ".nii.gz" else body)
    with pytest.raises(FormatError, match=rf"v\.nii.*offset 108: vox_offset {value}, expected an integer >= 352"):
        open_nifti(path)


def test_vox_offset_past_the_end_of_the_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "v.nii").write_bytes(bytes(nifti_header((2, 2, 2), vox_offset=1e9)) + bytes(8))
    with pytest.raises(FormatError, match=r"voxel data at offset 1000000000 is 0 bytes, expected 8"):
        open_nifti(tmp_path / "v.nii")


@pytest.mark.parametrize("pixdim", [(float("nan"), 1.0, 1.0), (1.0, float("inf"), 1.0), (1.0, 1.0, float("-inf"))])
def test_non_finite_pixdim_is_refused(tmp_path: Path, pixdim: tuple[float, float, float]) -> None:
    (tmp_path / "p.nii").write_bytes(bytes(nifti_header((2, 2, 2), pixdim=pixdim)) + bytes(8))
    with pytest.raises(FormatError, match=r"offset 80: pixdim\[1:4\].*expected three finite numbers > 0"):
        open_nifti(tmp_path / "p.nii")


def test_dims_that_are_absurd_are_refused_before_any_read(tmp_path: Path) -> None:
    header = nifti_header((32767, 32767, 32767))
    struct.pack_into("<8h", header, 40, 7, 32767, 32767, 32767, 1, 1, 1, 1)
    struct.pack_into("<2h", header, 70, 64, 64)  # float64: 2.8e14 bytes declared
    (tmp_path / "d.nii").write_bytes(bytes(header))
    with pytest.raises(FormatError, match=r"voxel data at offset 352 is 0 bytes, expected 281449207693304 for "
                                          r"shape \(32767, 32767, 32767\) of float64"):
        open_nifti(tmp_path / "d.nii")
    struct.pack_into("<8h", header, 40, 3, 4, -4, 4, 1, 1, 1, 1)
    (tmp_path / "d.nii").write_bytes(bytes(header))
    with pytest.raises(FormatError, match=r"offset 40: dim .* is not a valid NIfTI dimension list"):
        open_nifti(tmp_path / "d.nii")


def test_a_declared_size_the_gzip_cannot_inflate_to_is_refused_without_inflating(tmp_path: Path) -> None:
    path = tmp_path / "huge.nii.gz"
    path.write_bytes(gzip.compress(bytes(nifti_header((30000, 30000, 30000)))))
    size = path.stat().st_size
    with pytest.raises(FormatError, match=rf"declares {352 + 30000**3} bytes, but {size} gzip bytes inflate to "
                                          rf"at most {size * MAX_RATIO} \(deflate's limit is {MAX_RATIO}:1\)"):
        open_nifti(path)


@pytest.mark.parametrize("kept", [False, True], ids=["indexed", "kept whole"])
def test_gzip_reads_are_exact_anywhere_across_members_and_padding(tmp_path: Path, kept: bool) -> None:
    """Random reads of a three-member stream (with zero padding between two members) give
    exactly the bytes, from index points, from the cursor, backwards and forwards, or from
    the inflated bytes kept whole where they fit the keep budget."""
    rng = np.random.default_rng(7)
    data = rng.integers(0, 256, 5 << 20, dtype=np.uint8).tobytes() + bytes(3 << 20)
    cut1, cut2 = 1_234_567, 6_000_001
    path = tmp_path / "three.gz"
    path.write_bytes(gzip.compress(data[:cut1]) + bytes(100) + gzip.compress(data[cut1:cut2], 1)
                     + gzip.compress(data[cut2:]))
    file = GzipFile(path, len(data), 8 * POINT_BYTES,  # eight points: one every MiB
                    keep_budget=len(data) if kept else len(data) - 1)
    try:
        assert file.size() == len(data) and file.interval == 1 << 20
        assert file.index_points == 1 if kept else 4 <= file.index_points <= 9
        reads = [(0, 1), (len(data) - 1, 1), (cut1 - 5, 10), (cut2 - 3, 1 << 20), (len(data) - 100, 1000)]
        reads += [(int(o), int(n)) for o, n in zip(rng.integers(0, len(data), 40), rng.integers(1, 3 << 20, 40))]
        position = 0
        for offset, length in reads + [(position + k * 65536, 65536) for k in range(40)]:
            assert file.read_at(offset, length) == data[offset : offset + length], (offset, length)
    finally:
        file.close()


def test_a_gzip_that_inflates_past_its_declared_size_is_refused_at_that_byte(tmp_path: Path) -> None:
    path = tmp_path / "over.gz"
    path.write_bytes(gzip.compress(bytes(1000)))
    with pytest.raises(FormatError, match=r"over\.gz: the gzip stream inflates past the 999 bytes its header "
                                          r"declares: inflated byte 999 comes from the compressed bytes at offset"):
        GzipFile(path, 999, 1 << 16)
    with pytest.raises(FormatError, match=r"inflates past the 999 bytes its header declares"):
        GzipFile(path, 999, 1 << 16, keep_budget=1 << 20)  # kept whole: refused all the same
    assert GzipFile(path, 1000, 1 << 16).size() == 1000
    assert GzipFile(path, 1000, 1 << 16, keep_budget=1000).read_at(990, 20) == bytes(10)


@pytest.mark.parametrize("damage", ["truncated", "crc", "garbage"])
def test_a_corrupt_gzip_is_refused(tmp_path: Path, damage: str) -> None:
    body = gzip.compress(bytes(nifti_header((4, 4, 4))) + bytes(range(64)))
    if damage == "truncated":
        body = body[:-6]
    elif damage == "crc":
        body = body[:-8] + bytes(4) + body[-4:]
    else:
        body += b"not gzip"
    path = tmp_path / "c.nii.gz"
    path.write_bytes(body)
    expected = {"truncated": "before its end-of-stream marker", "crc": "incorrect data check",
                "garbage": "neither a gzip member nor zero padding"}[damage]
    with pytest.raises(FormatError, match=rf"c\.nii\.gz: .*{expected}"):
        open_nifti(path)


def test_nii_gz_reads_exactly_within_a_small_budget(tmp_path: Path) -> None:
    """A 12 MiB volume through a 1 MiB budget: the index and the page cache stay small, and
    every read matches the voxels."""
    shape_xyz = (256, 192, 256)
    data = (np.arange(np.prod(shape_xyz), dtype=np.uint64) * 2654435761 >> 24).astype(np.uint8)
    path = tmp_path / "v.nii.gz"
    path.write_bytes(gzip.compress(bytes(nifti_header(shape_xyz)) + data.tobytes(), 1))
    volume = open_nifti(path, budget=1 << 20)
    expected = data.reshape(shape_xyz[::-1])
    assert volume.paged.budget <= 1 << 20 and volume.paged.file.index_points <= 16
    for box in [((0, 0, 0), (256, 192, 256)), ((100, 3, 7), (101, 190, 250)), ((5, 0, 0), (9, 192, 256))]:
        (z0, y0, x0), (z1, y1, x1) = box
        np.testing.assert_array_equal(volume.read_box(*box), expected[z0:z1, y0:y1, x0:x1])
    assert volume.paged.cached_bytes <= 1 << 20
    volume.close()


def test_dicom_rows_and_columns_are_checked_against_the_file_and_the_budget(tmp_path: Path) -> None:
    pydicom = pytest.importorskip("pydicom")
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, RLELossless, generate_uid

    def write(path: Path, rows: int, columns: int) -> None:
        """An uncompressed CT image of 2 x 2 pixels whose Rows and Columns say otherwise."""
        meta = FileMetaDataset()
        meta.TransferSyntaxUID, meta.MediaStorageSOPClassUID = ExplicitVRLittleEndian, CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID, ds.SOPInstanceUID, ds.Modality = CTImageStorage, meta.MediaStorageSOPInstanceUID, "CT"
        ds.Rows, ds.Columns, ds.SamplesPerPixel, ds.PhotometricInterpretation = rows, columns, 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.PixelData = bytes(8)
        ds.save_as(path, enforce_file_format=True)

    write(tmp_path / "huge.dcm", 65535, 65535)
    with pytest.raises(FormatError, match=r"huge\.dcm: Rows 65535 x Columns 65535 x 1 samples of 16 bits x 1 "
                                          r"frames declare 8589672450 bytes of pixel data; the file has \d+ bytes"):
        open_dicom_series(tmp_path / "huge.dcm")
    # RLE: the size is not the file's, but one frame must fit the budget
    write(tmp_path / "rle.dcm", 4096, 4096)
    ds = pydicom.dcmread(tmp_path / "rle.dcm")
    ds.file_meta.TransferSyntaxUID = RLELossless
    ds.PixelData = pydicom.encaps.encapsulate([b"\x00" * 16])
    ds["PixelData"].VR = "OB"
    ds.save_as(tmp_path / "rle.dcm")
    with pytest.raises(FormatError, match=r"rle\.dcm: a frame of Rows 4096 x Columns 4096 .* is 33554432 bytes, "
                                          r"more than the memory budget of 16777216 bytes"):
        open_dicom_series(tmp_path / "rle.dcm", budget=16 << 20)
    write(tmp_path / "zero.dcm", 0, 4)
    with pytest.raises(FormatError, match=r"zero\.dcm: Rows 0: expected a number >= 1"):
        open_dicom_series(tmp_path / "zero.dcm")


def test_tiff_pages_that_declare_more_than_the_file_can_hold_are_refused(tmp_path: Path) -> None:
    pytest.importorskip("OpenImageIO")
    from haarvol.io.sources.tiff import open_tiff_stack

    path = tmp_path / "bomb.tif"
    path.write_bytes(hand_made_tiff(40000, 40000, zlib.compress(bytes(40000 * 16), 9), rows_per_strip=16))
    # haarvol's own check; a newer OpenImageIO (Python 3.13's wheel) refuses the header itself first
    with pytest.raises(FormatError, match=r"bomb\.tif: (1 pages of 40000x40000 pixels, 1 channels of uint8 "
                                          r"\(1600000000 bytes each, compression zip\) need at least 1550388 bytes"
                                          r"|not a readable TIFF: tiff header claims a \d+ MB image from a \d+ byte "
                                          r"file)"):
        open_tiff_stack(path)
    path.write_bytes(hand_made_tiff(1000, 1000, bytes(1000), compression=1, rows_per_strip=1000))
    with pytest.raises(FormatError, match=r"compression none\) need at least 1000000 bytes of file, the file has"):
        open_tiff_stack(path)


def hand_made_tiff(width: int, height: int, strip: bytes, *, compression: int = 8, rows_per_strip: int) -> bytes:
    """A little-endian uint8 greyscale TIFF whose every strip is ``strip`` (all strips share
    its bytes: the classic way to declare much in little)."""
    strips = -(-height // rows_per_strip)
    tags = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (259, 3, 1, compression), (262, 3, 1, 1),
            (273, 4, strips, 0), (277, 3, 1, 1), (278, 4, 1, rows_per_strip), (279, 4, strips, 0)]
    ifd_at = 8
    arrays_at = ifd_at + 2 + 12 * len(tags) + 4
    strip_at = arrays_at + (8 * strips if strips > 1 else 0)
    entries = b""
    for tag, kind, count, value in tags:
        if tag in (273, 279):
            value = (strip_at if tag == 273 else len(strip)) if strips == 1 else arrays_at + (4 * strips if tag == 279
                                                                                               else 0)
        entries += struct.pack("<HHII", tag, kind, count, value) if kind == 4 else \
            struct.pack("<HHIHH", tag, kind, count, value, 0)
    arrays = (struct.pack(f"<{strips}I", *[strip_at] * strips) + struct.pack(f"<{strips}I", *[len(strip)] * strips)
              if strips > 1 else b"")
    return b"II*\x00" + struct.pack("<I", ifd_at) + struct.pack("<H", len(tags)) + entries + bytes(4) + arrays + strip

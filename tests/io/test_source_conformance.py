"""One behavioural contract for every volume reader, and the format table's extension point.

:class:`SourceConformance` is what any :class:`~haarvol.volume.source.VolumeSource` that
:func:`haarvol.io.sources.formats.open_source` returns must do: shape, dtype and channels
as the file holds them, spacing in ``(dz, dy, dx)`` order, ``read_box`` equal bit for bit
to the same box of the whole volume (random boxes, boxes on each face, single voxels), and
``close()`` releasing every file it opened; :class:`FileConformance` adds that a truncated
file is a :class:`FormatError` naming that file. One small class per reader builds its file
with haarvol's writers or the format's reference library (nibabel, pydicom, numpy; ngff-zarr,
ome-zarr-py and CloudVolume for the pyramids), and every format of the table has at least
one. The three axis lengths differ, and so do the three spacings, so that any swap of axes
shows.

The last part registers a toy format from outside haarvol, through the table only, and
drives ``haarvol info``, ``encode`` and ``convert`` on it in-process.
"""

from __future__ import annotations

import copy
import json
import os
import re
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import nibabel
import numpy as np
import ome_zarr.writer
import pydicom
import pytest
import zarr
from pydicom.data import get_testdata_file
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import EnhancedCTImageStorage, ExplicitVRLittleEndian, generate_uid

import haarvol
from haarvol.cli import main
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.base import Format
from haarvol.io.sources.formats import (
    READ_FORMATS,
    find_format,
    formats,
    open_source,
    register_format,
    unregister_format,
)
from haarvol.io.sources.slices import write_slices
from haarvol.io.sources.tiff import write_tiff_stack
from haarvol.io.sources.vol import VOLC_BITS
from haarvol.io.sources.writers import WRITE_FORMATS, create_writer
from haarvol.volume.paged import LocalFile, PagedFile
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.source import RawLayout, RawVolume, VolumeSource

from .pyramids import cloud_volume, ngff

SHAPE = (7, 10, 13)           # (z, y, x): three distinct lengths
SPACING = (2.5, 0.75, 0.5)    # (dz, dy, dx): three distinct sizes
UNIT = (1.0, 1.0, 1.0)


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def truncate(path: Path) -> Path:
    """Cut ``path`` to half its size (past any header) and return it."""
    size = path.stat().st_size
    with open(path, "r+b") as handle:
        handle.truncate(size // 2)
    return path


class SourceConformance:
    """The contract; a subclass sets what its file holds and :meth:`build` writes it."""

    format_name: str                 # the table entry that must claim the path
    source_format: str               # what the opened source calls its format
    dtype: str
    channels = 1
    spacing: tuple[float, float, float] = SPACING   # what the file carries, (dz, dy, dx)

    def reference(self) -> np.ndarray:
        """The volume to write: random values of the dtype, each channel different."""
        rng = np.random.default_rng(sum(map(ord, type(self).__name__)))
        shape = SHAPE + ((self.channels,) if self.channels > 1 else ())
        dtype = np.dtype(self.dtype)
        if dtype.kind == "f":
            return rng.standard_normal(shape).astype(dtype)
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, shape, endpoint=True, dtype=dtype)

    def build(self, folder: Path, data: np.ndarray) -> Path:
        """Write ``data`` in the format under ``folder``; the path to open."""
        raise NotImplementedError

    @pytest.fixture
    def made(self, tmp_path: Path) -> tuple[Path, np.ndarray]:
        data = self.reference()
        return self.build(tmp_path, data), data

    @pytest.fixture
    def source(self, made: tuple[Path, np.ndarray]) -> Iterator[VolumeSource]:
        opened = open_source(made[0])
        yield opened
        opened.close()

    def test_the_table_claims_the_path(self, made: tuple[Path, np.ndarray], source: VolumeSource) -> None:
        assert find_format(made[0]).name == self.format_name
        assert source.format == self.source_format

    def test_shape_dtype_and_channels_are_the_files(self, made: tuple[Path, np.ndarray],
                                                     source: VolumeSource) -> None:
        data = made[1]
        assert tuple(source.shape) == data.shape
        assert source.dtype == data.dtype
        assert source.channels == self.channels
        assert len(source.shape) == 3 + (self.channels > 1)

    def test_spacing_is_dz_dy_dx(self, source: VolumeSource) -> None:
        assert tuple(source.spacing) == pytest.approx(self.spacing, rel=1e-6)

    def test_the_whole_volume_reads_bit_for_bit(self, made: tuple[Path, np.ndarray], source: VolumeSource) -> None:
        whole = source.read_box((0, 0, 0), SHAPE)
        assert whole.dtype == made[1].dtype
        np.testing.assert_array_equal(whole, made[1], strict=True)

    def test_random_boxes_equal_the_same_box_of_the_whole(self, made: tuple[Path, np.ndarray],
                                                          source: VolumeSource) -> None:
        rng = np.random.default_rng(7)
        for _ in range(24):
            lo = [int(rng.integers(0, n)) for n in SHAPE]
            hi = [int(rng.integers(a + 1, n + 1)) for a, n in zip(lo, SHAPE)]
            self.check_box(source, made[1], lo, hi)

    def test_boxes_on_each_face_and_single_voxels(self, made: tuple[Path, np.ndarray],
                                                  source: VolumeSource) -> None:
        rng = np.random.default_rng(11)
        for axis, n in enumerate(SHAPE):
            for face in (0, n - 1):
                lo = [int(rng.integers(0, m // 2)) for m in SHAPE]
                hi = [int(rng.integers(m // 2 + 1, m + 1)) for m in SHAPE]
                lo[axis], hi[axis] = (0, int(rng.integers(1, n + 1))) if face == 0 else (int(rng.integers(0, n)), n)
                self.check_box(source, made[1], lo, hi)
                slab_lo, slab_hi = [0, 0, 0], list(SHAPE)
                slab_lo[axis], slab_hi[axis] = face, face + 1  # the one-voxel-thick face itself
                self.check_box(source, made[1], slab_lo, slab_hi)
        corners = [[c * (n - 1) for c, n in zip(bits, SHAPE)] for bits in np.ndindex(2, 2, 2)]
        for voxel in corners + [[n // 2 for n in SHAPE]]:
            self.check_box(source, made[1], voxel, [v + 1 for v in voxel])

    def test_channels_are_the_last_axis_each_its_own(self, made: tuple[Path, np.ndarray],
                                                     source: VolumeSource) -> None:
        box = source.read_box((1, 2, 3), (4, 6, 9))
        if self.channels == 1:
            assert box.shape == (3, 4, 6)
            return
        assert box.shape == (3, 4, 6, self.channels)
        for channel in range(self.channels):
            np.testing.assert_array_equal(box[..., channel], made[1][1:4, 2:6, 3:9, channel], strict=True)
        assert len({box[..., c].tobytes() for c in range(self.channels)}) == self.channels  # a swap would show

    def test_close_releases_every_file(self, made: tuple[Path, np.ndarray]) -> None:
        before = open_fds()
        opened = open_source(made[0])
        opened.read_box((0, 0, 0), (2, 2, 2))
        opened.close()
        assert open_fds() == before
        opened.close()  # closing twice is harmless

    @staticmethod
    def check_box(source: VolumeSource, data: np.ndarray, lo: list[int], hi: list[int]) -> None:
        box = source.read_box(lo, hi)
        expected = data[tuple(slice(a, b) for a, b in zip(lo, hi))]
        assert box.dtype == data.dtype, (lo, hi)
        np.testing.assert_array_equal(box, expected, strict=True, err_msg=f"box {lo}..{hi}")


class FileConformance(SourceConformance):
    """A reader of files: a truncated one is refused, naming it."""

    def damage(self, path: Path) -> Path:
        """Truncate the file (of those the format reads) that this test damages; return it."""
        return truncate(path)

    def test_a_truncated_file_is_a_format_error_naming_it(self, made: tuple[Path, np.ndarray]) -> None:
        victim = self.damage(made[0])
        with pytest.raises(FormatError, match=re.escape(victim.name)):
            opened = open_source(made[0])
            try:
                opened.read_box((0, 0, 0), SHAPE)
            finally:
                opened.close()


def written_by_haarvol(path: Path, data: np.ndarray, spacing: tuple[float, float, float]) -> Path:
    with create_writer(path, data.shape, data.dtype, spacing=spacing) as writer:
        writer.write_box((0, 0, 0), data)
    return path


class TestVols(FileConformance):
    format_name, source_format, dtype = "vol", "vols", "u1"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return written_by_haarvol(folder / "grey.vols", data, SPACING)  # the spacing goes to a .hdr sidecar


class TestVolb(FileConformance):
    format_name, source_format, dtype, channels, spacing = "vol", "volb", "u1", 4, UNIT

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return written_by_haarvol(folder / "rgba.volb", data, UNIT)


class TestVolc(FileConformance):
    format_name, source_format, dtype, channels = "vol", "volc", "u2", 5

    def reference(self) -> np.ndarray:
        rng = np.random.default_rng(3)
        return np.stack([rng.integers(0, 1 << bits, SHAPE, dtype=np.uint16) for bits in VOLC_BITS], axis=-1)

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return written_by_haarvol(folder / "colour.volc", data, SPACING)


class TestHdrRaw(FileConformance):
    format_name, source_format, dtype = "hdr", "hdr", "i2"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return written_by_haarvol(folder / "ct.hdr", data, SPACING)

    def damage(self, path: Path) -> Path:
        return truncate(path.with_suffix(".raw"))


class TestHdrRgb(TestHdrRaw):
    dtype, channels = "u1", 3


def nibabel_image(data: np.ndarray) -> Any:
    dz, dy, dx = SPACING
    image = nibabel.Nifti1Image(np.ascontiguousarray(data.transpose()), np.diag([dx, dy, dz, 1.0]))
    image.header.set_zooms((dx, dy, dz))
    return image


class TestNifti(FileConformance):
    format_name, source_format, dtype = "nifti", "nifti", "i2"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        nibabel.save(nibabel_image(data), folder / "t1.nii")
        return folder / "t1.nii"


class TestNiftiGz(FileConformance):
    format_name, source_format, dtype = "nifti", "nifti", "f4"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        nibabel.save(nibabel_image(data), folder / "t1.nii.gz")
        return folder / "t1.nii.gz"


class TestNpy(FileConformance):
    format_name, source_format, dtype, channels, spacing = "npy", "npy", "f4", 2, UNIT

    def build(self, folder: Path, data: np.ndarray) -> Path:
        np.save(folder / "volume.npy", data)
        return folder / "volume.npy"


class TestDicomFolder(FileConformance):
    """A series written slice by slice with pydicom over its own CT test file, named in the
    reverse of z order so that only the positions can order it."""

    format_name, source_format, dtype = "dicom", "dicom", "i2"

    def reference(self) -> np.ndarray:
        # 12 stored bits, rescale intercept -1024: the values CT stores, read as int16
        return np.random.default_rng(5).integers(0, 1 << 12, SHAPE).astype(np.int16) - 1024

    def build(self, folder: Path, data: np.ndarray) -> Path:
        template = pydicom.dcmread(get_testdata_file("CT_small.dcm"))
        series = folder / "series"
        series.mkdir()
        dz, dy, dx = SPACING
        for z, plane in enumerate(data):
            ds = copy.deepcopy(template)
            ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
            ds.Rows, ds.Columns = plane.shape
            ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 12, 11, 0
            ds.RescaleSlope, ds.RescaleIntercept = 1, -1024
            ds.PixelSpacing = [dy, dx]
            ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
            ds.ImagePositionPatient = [0, 0, z * dz]
            ds.PixelData = (plane.astype(np.int32) + 1024).astype("<u2").tobytes()
            ds.save_as(series / f"slice_{len(data) - z:03d}.dcm")
        return series

    def damage(self, path: Path) -> Path:
        return truncate(path / "slice_004.dcm")


def dicom_item(**elements: Any) -> Dataset:
    """A dataset (a sequence item) of ``elements`` by keyword."""
    item = Dataset()
    for keyword, value in elements.items():
        setattr(item, keyword, value)
    return item


class TestDicomMultiFrame(TestDicomFolder):
    """One Enhanced CT file, built with pydicom: spacing, orientation and rescale in the shared
    functional groups, and a position per frame, the frames stored in the reverse of z order
    so that only the positions can order them."""

    def build(self, folder: Path, data: np.ndarray) -> Path:
        dz, dy, dx = SPACING
        meta = FileMetaDataset()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        meta.MediaStorageSOPClassUID = EnhancedCTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        ds = dicom_item(SOPClassUID=EnhancedCTImageStorage, SOPInstanceUID=meta.MediaStorageSOPInstanceUID,
                        Modality="CT", SeriesInstanceUID=generate_uid(), NumberOfFrames=len(data),
                        Rows=data.shape[1], Columns=data.shape[2], SamplesPerPixel=1,
                        PhotometricInterpretation="MONOCHROME2", BitsAllocated=16, BitsStored=12, HighBit=11,
                        PixelRepresentation=0)
        ds.file_meta = meta
        ds.SharedFunctionalGroupsSequence = [dicom_item(
            PixelMeasuresSequence=[dicom_item(PixelSpacing=[dy, dx], SliceThickness=dz)],
            PlaneOrientationSequence=[dicom_item(ImageOrientationPatient=[1, 0, 0, 0, 1, 0])],
            PixelValueTransformationSequence=[dicom_item(RescaleSlope=1, RescaleIntercept=-1024, RescaleType="HU")],
        )]
        frames = range(len(data) - 1, -1, -1)  # the z of each stored frame
        ds.PerFrameFunctionalGroupsSequence = [
            dicom_item(PlanePositionSequence=[dicom_item(ImagePositionPatient=[0, 0, z * dz])]) for z in frames
        ]
        ds.PixelData = (data[list(frames)].astype(np.int32) + 1024).astype("<u2").tobytes()
        ds.save_as(folder / "enhanced.dcm", enforce_file_format=True)
        return folder / "enhanced.dcm"

    def damage(self, path: Path) -> Path:
        return truncate(path)


class TestTiffStack(FileConformance):
    format_name, source_format, dtype = "tiff", "tiff", "u2"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return write_tiff_stack(folder / "stack.tif", data, spacing=SPACING)


class TestSliceFolder(FileConformance):
    format_name, source_format, dtype = "slices", "slices", "u2"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        write_slices(folder / "slices", data, format="png", spacing=SPACING)
        return folder / "slices"

    def damage(self, path: Path) -> Path:
        return truncate(path / "slice_0003.png")


MM = {"z": "millimeter", "y": "millimeter", "x": "millimeter"}


def chunk_file(folder: Path) -> Path:
    """The first chunk file (by name) under ``folder``: what a test of a pyramid damages."""
    return min(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith((".z", "zarr.json", "info")))


class TestOmeZarr04(FileConformance):
    """OME-Zarr 0.4 on Zarr v2, written by ngff-zarr in chunks of 4 (partial at every far face)."""

    format_name, source_format, dtype = "ome-zarr", "ome-zarr", "u2"
    version = "0.4"

    def build(self, folder: Path, data: np.ndarray) -> Path:
        dz, dy, dx = self.spacing
        return ngff(folder / "image.ome.zarr", data, self.version, scale={"z": dz, "y": dy, "x": dx}, units=MM,
                    levels=2)

    def damage(self, path: Path) -> Path:
        return truncate(chunk_file(path / "scale0"))


class TestOmeZarr05(TestOmeZarr04):
    """OME-Zarr 0.5 on Zarr v3 (a ``zarr.json`` folder, which is not a haarvol store)."""

    dtype, version = "f4", "0.5"


class TestOmeZarrChannels(FileConformance):
    """OME-Zarr 0.5 with a channel axis first (``czyx``), written by ome-zarr-py."""

    format_name, source_format, dtype, channels = "ome-zarr", "ome-zarr", "u1", 3

    def build(self, folder: Path, data: np.ndarray) -> Path:
        dz, dy, dx = self.spacing
        group = zarr.open_group(folder / "channels.zarr", mode="w")
        ome_zarr.writer.write_image(np.ascontiguousarray(np.moveaxis(data, -1, 0)), group, axes="czyx",
                                    scale_factors=[2], scale={"c": 1.0, "z": dz, "y": dy, "x": dx}, axes_units=MM,
                                    storage_options={"chunks": (1, 4, 4, 4)})
        return folder / "channels.zarr"

    def damage(self, path: Path) -> Path:
        return truncate(chunk_file(path / "s0"))


class TestPrecomputedRaw(FileConformance):
    """Raw chunk files, written by CloudVolume uncompressed, 4^3 chunks from a voxel offset."""

    format_name, source_format, dtype = "precomputed", "precomputed", "i2"
    compress: str | bool = False

    def build(self, folder: Path, data: np.ndarray) -> Path:
        resolution = tuple(s * 1e6 for s in self.spacing[::-1])  # nm, x y z
        return cloud_volume(folder / "volume", data, compress=self.compress, resolution=resolution,
                            voxel_offset=(3, 1, 2))

    def damage(self, path: Path) -> Path:
        return truncate(chunk_file(path))


class TestPrecomputedGzip(TestPrecomputedRaw):
    """Gzipped chunk files (``.gz``, as CloudVolume names them in a folder), three channels."""

    dtype, channels, compress = "f4", 3, "gzip"


class TestPhantom(SourceConformance):
    format_name, source_format, dtype, spacing = "phantom", "phantom", "i2", UNIT

    def reference(self) -> np.ndarray:
        return shepp_logan(SHAPE)

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return Path("phantom:{}x{}x{}".format(*SHAPE))


def conformance_classes() -> list[type[SourceConformance]]:
    """Every test class of the contract in this module (those pytest collects)."""
    found: list[type[SourceConformance]] = []
    pending = [SourceConformance]
    while pending:
        for subclass in pending.pop().__subclasses__():
            pending.append(subclass)
            if subclass.__name__.startswith("Test") and subclass.__module__ == __name__:
                found.append(subclass)
    return found


def test_every_format_of_the_table_has_a_conformance_class() -> None:
    covered = {cls.format_name for cls in conformance_classes()}
    table = {fmt.name for fmt in formats()}
    assert table - covered == set(), "formats without a conformance class"
    assert covered - table == {TOY.name}, "conformance classes of formats the table lacks"


# --- a format registered from outside haarvol ------------------------------------------

TOY_MAGIC = b"TOY1"  # then z, y, x as little-endian uint32: a 16-byte header before uint16 voxels


def write_toy(path: Path, data: np.ndarray) -> Path:
    path.write_bytes(TOY_MAGIC + struct.pack("<3I", *data.shape) + data.astype("<u2").tobytes())
    return path


def open_toy(path: Path, budget: int | None) -> RawVolume:
    file = LocalFile(path)
    try:
        head = file.read_at(0, 16)
        if len(head) < 16 or not head.startswith(TOY_MAGIC):
            raise FormatError(f"{path}: offset 0: {head[:4]!r} is not the toy magic {TOY_MAGIC!r}")
        layout = RawLayout(16, struct.unpack("<3I", head[4:]), (0, 1, 2), np.dtype("<u2"))
        layout.check_fits(str(path), file.size(), exact=True)
    except BaseException:
        file.close()
        raise
    return RawVolume(PagedFile(file, budget=budget), layout, dtype=np.dtype("u2"), channels=1, format="toy")


TOY = Format(name="toy", description="a toy raw format with a 16-byte header", suffixes=(".toy",), open=open_toy)


@pytest.fixture
def toy() -> Iterator[Format]:
    register_format(TOY)
    yield TOY
    unregister_format(TOY.name)


class TestToy(FileConformance):
    """The registered toy meets the same contract as the built-in formats."""

    format_name, source_format, dtype, spacing = "toy", "toy", "u2", UNIT

    @pytest.fixture(autouse=True)
    def registered(self, toy: Format) -> None:
        pass

    def build(self, folder: Path, data: np.ndarray) -> Path:
        return write_toy(folder / "x.toy", data)


def test_a_registered_format_works_in_info_encode_convert_and_the_help(
    toy: Format, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = np.random.default_rng(9).integers(0, 4096, SHAPE).astype(np.uint16)
    source = str(write_toy(tmp_path / "x.toy", data))
    assert main(["info", source, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["format"], info["shape"], info["dtype"], info["max"]) == ("toy", list(SHAPE), "uint16",
                                                                           [int(data.max())])
    assert main(["encode", source, str(tmp_path / "store")]) == 0
    np.testing.assert_array_equal(haarvol.open(str(tmp_path / "store")).read(0), data, strict=True)
    assert main(["convert", source, str(tmp_path / "out.nii")]) == 0
    np.testing.assert_array_equal(np.asarray(nibabel.load(tmp_path / "out.nii").dataobj).transpose(), data)
    capsys.readouterr()
    for command in ("info", "convert"):
        with pytest.raises(SystemExit) as done:
            main([command, "--help"])
        assert done.value.code == 0
        assert ".toy (a toy raw format with a 16-byte header)" in " ".join(capsys.readouterr().out.split())


def test_unknown_formats_list_the_table_and_a_registration_ends(toy: Format, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    odd = tmp_path / "volume.xyz"
    odd.write_bytes(b"x")
    with pytest.raises(FormatError, match="unknown volume format") as unknown:
        open_source(odd)
    assert all(f.label in str(unknown.value) for f in formats()) and TOY.label in str(unknown.value)
    with pytest.raises(InvalidInputError, match="cannot write this format") as unwritable:
        create_writer(tmp_path / "x.toy", SHAPE, np.uint16)
    listed = str(unwritable.value).split("haarvol writes: ")[1]
    assert listed == "; ".join(WRITE_FORMATS) and ".toy" not in listed
    unregister_format(TOY.name)
    try:
        assert TOY.label not in READ_FORMATS
        assert main(["info", str(write_toy(tmp_path / "y.toy", np.zeros(SHAPE, np.uint16)))]) == 2
        assert "unknown volume format" in capsys.readouterr().err
    finally:
        register_format(TOY)  # for the fixture to remove


def test_the_table_refuses_a_taken_name_or_suffix_and_malformed_formats(toy: Format) -> None:
    with pytest.raises(InvalidInputError, match="'toy' is already registered"):
        register_format(TOY)
    with pytest.raises(InvalidInputError, match=r"\.nii\.gz already belong to format 'nifti'"):
        register_format(Format(name="gz", description="gzip", suffixes=(".nii.gz",), open=open_toy))
    with pytest.raises(InvalidInputError, match="must be lower case"):
        Format(name="loud", description="upper case", suffixes=(".TOY",), open=open_toy)
    with pytest.raises(InvalidInputError, match="no path is ever this format"):
        Format(name="none", description="nothing", suffixes=(), open=open_toy)
    with pytest.raises(InvalidInputError, match="no format 'nope' is registered; the formats are vol, hdr"):
        unregister_format("nope")


def test_the_longest_suffix_wins_and_detection_comes_first(tmp_path: Path) -> None:
    assert find_format("phantom:8").name == "phantom"  # not a file, yet a source
    (tmp_path / "a.nii.gz").write_bytes(b"")
    (tmp_path / "b.GZ").write_bytes(b"")
    register_format(Format(name="gzip", description="any gzip file", suffixes=(".gz",), open=open_toy))
    try:
        assert find_format(tmp_path / "a.nii.gz").name == "nifti"
        assert find_format(tmp_path / "b.GZ").name == "gzip"  # suffixes compare case-insensitively
    finally:
        unregister_format("gzip")
    (tmp_path / "dir.nii").mkdir()
    assert find_format(tmp_path / "dir.nii").name == "dicom"  # a folder, whatever its name
    with pytest.raises(FormatError, match="missing.nii: no such file or folder"):
        find_format(tmp_path / "missing.nii")


def test_importing_haarvol_io_imports_no_backend() -> None:
    code = ("import sys, haarvol.io, haarvol.cli\n"
            "print([m for m in ('pydicom', 'OpenImageIO', 'zarr', 'bpy', 'nibabel') if m in sys.modules])")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stdout.strip() == "[]", result.stdout + result.stderr

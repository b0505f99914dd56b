"""The DICOM series reader on series written with pydicom and on pydicom's own real files."""

from __future__ import annotations

import math
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.pixels import apply_rescale, get_decoder
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

from haarvol.errors import FormatError, MissingDependencyError
from haarvol.io import open_volume
from haarvol.io.sources.dicom import DicomSeries, open_dicom_series
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.source import VolumeProxy

TEST_FILES = Path(pydicom.__file__).parent / "data" / "test_files"
DICOMDIR_TESTS = TEST_FILES / "dicomdirtests"
AXIAL = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def write_slice(
    path: Path,
    stored: np.ndarray,
    *,
    position: Sequence[float] | None,
    orientation: Sequence[float] | None = AXIAL,
    pixel_spacing: Sequence[float] | None = (0.75, 0.5),
    series_uid: str = "1.2.826.0.1.3680043.8.498.1",
    bits_stored: int = 12,
    signed: bool = False,
    slope: float | None = 1.0,
    intercept: float | None = -1024.0,
    instance: int = 1,
    **elements: object,
) -> None:
    """One single-frame CT slice: ``stored`` is (rows, columns), 16 bits allocated; ``elements``
    are more attributes by keyword (SeriesNumber, ImageType...)."""
    meta = FileMetaDataset()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.StudyInstanceUID = "1.2.826.0.1.3680043.8.498.0"
    ds.SeriesInstanceUID = series_uid
    ds.InstanceNumber = instance
    if position is not None:
        ds.ImagePositionPatient = [f"{v:.4f}" for v in position]
    if orientation is not None:
        ds.ImageOrientationPatient = [f"{v:.6f}" for v in orientation]
    if pixel_spacing is not None:
        ds.PixelSpacing = [f"{v:g}" for v in pixel_spacing]
    ds.Rows, ds.Columns = stored.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = bits_stored
    ds.HighBit = bits_stored - 1
    ds.PixelRepresentation = 1 if signed else 0
    if slope is not None:
        ds.RescaleSlope = f"{slope:g}"
    if intercept is not None:
        ds.RescaleIntercept = f"{intercept:g}"
    ds.PixelData = np.ascontiguousarray(stored, dtype=np.int16 if signed else np.uint16).tobytes()
    for keyword, value in elements.items():
        setattr(ds, keyword, value)
    ds.save_as(path, enforce_file_format=True)


def write_series(
    folder: Path,
    stored: np.ndarray,
    *,
    dz: float = 2.5,
    origin: Sequence[float] = (-12.0, -8.0, 40.0),
    orientation: Sequence[float] = AXIAL,
    seed: int = 1,
    **slice_options: object,
) -> list[Path]:
    """Slices ``stored[k]`` at ``origin + k * dz * normal``, in shuffled file names; z order returned."""
    folder.mkdir(parents=True, exist_ok=True)
    cosines = np.asarray(orientation, dtype=np.float64)
    normal = np.cross(cosines[:3], cosines[3:])
    names = np.random.default_rng(seed).permutation(len(stored))
    paths = []
    for k, image in enumerate(stored):
        path = folder / f"IM{names[k]:04d}"
        write_slice(path, image, position=np.asarray(origin) + k * dz * normal, orientation=orientation,
                    instance=int(names[k]) + 1, **slice_options)  # type: ignore[arg-type]
        paths.append(path)
    return paths


@pytest.fixture
def phantom_series(tmp_path: Path) -> tuple[Path, np.ndarray, list[Path]]:
    """The CT phantom (z=12, y=20, x=24) as 12-bit unsigned slices with intercept -1024."""
    hu = shepp_logan((12, 20, 24))
    folder = tmp_path / "series"
    paths = write_series(folder, (hu.astype(np.int32) + 1024).astype(np.uint16))
    (folder / "README.txt").write_text("not a DICOM file\n")
    shutil.copy(TEST_FILES / "dicomdirtests" / "DICOMDIR", folder / "DICOMDIR")
    return folder, hu, paths


def test_phantom_series_values_order_spacing_and_dtype(phantom_series) -> None:
    folder, hu, paths = phantom_series
    assert sorted(p.name for p in paths) != [p.name for p in paths]  # the file order is not the z order
    source = open_dicom_series(folder)
    assert isinstance(source, DicomSeries)
    assert source.shape == (12, 20, 24)
    assert source.dtype == np.int16  # 12 stored bits - 1024 fit int16
    assert source.spacing == (2.5, 0.75, 0.5)
    assert source.channels == 1 and source.format == "dicom" and source.name == str(folder)
    assert source.files == tuple(p.name for p in paths)
    assert source.positions == tuple(40.0 + 2.5 * k for k in range(12))
    assert sorted(source.skipped) == ["DICOMDIR", "README.txt"]
    volume = VolumeProxy(source)
    data = volume[...]
    assert data.dtype == np.int16
    np.testing.assert_array_equal(data, hu)
    np.testing.assert_array_equal(volume[7, 3:17, ::-2], hu[7, 3:17, ::-2])


def test_read_box_decodes_only_the_slices_it_needs(phantom_series) -> None:
    folder, hu, paths = phantom_series
    source = open_dicom_series(folder)
    assert source.decoded == 0  # opening reads headers only
    volume = VolumeProxy(source)
    np.testing.assert_array_equal(volume[3:5, 2:10, 4], hu[3:5, 2:10, 4])
    assert source.decoded == 2
    paths[0].unlink()  # z = 0 is never decoded again, so reads elsewhere still work
    np.testing.assert_array_equal(volume[11], hu[11])
    assert source.decoded == 3
    with pytest.raises(FormatError, match=rf"{paths[0].name}: cannot decode pixel data"):
        volume[0]


def test_registry_opens_a_folder_as_a_dicom_series(phantom_series) -> None:
    folder, hu, _ = phantom_series
    volume = open_volume(folder)
    assert volume.spacing == (2.5, 0.75, 0.5)
    np.testing.assert_array_equal(volume[5:7], hu[5:7])


def test_slices_sort_along_the_normal_not_by_patient_z(tmp_path: Path) -> None:
    # sagittal slices: rows run along patient y, columns down patient z; normal is -x
    stored = np.random.default_rng(3).integers(0, 4096, size=(5, 6, 7), dtype=np.uint16)
    orientation = (0.0, 1.0, 0.0, 0.0, 0.0, -1.0)
    paths = write_series(tmp_path / "sag", stored, dz=1.25, origin=(30.0, -5.0, 12.0), orientation=orientation,
                         intercept=0.0)
    source = open_dicom_series(tmp_path / "sag")
    assert source.files == tuple(p.name for p in paths)
    assert source.positions == pytest.approx([-30.0 + 1.25 * k for k in range(5)])
    assert source.spacing == pytest.approx((1.25, 0.75, 0.5))
    assert source.dtype == np.uint16
    np.testing.assert_array_equal(VolumeProxy(source)[...], stored)


@pytest.mark.parametrize(
    ("bits", "signed", "slope", "intercept", "dtype"),
    [
        (12, False, 1, -1024, np.int16),
        (16, False, 1, -1024, np.int32),  # 0..65535 - 1024 no longer fits int16
        (12, False, 1, 0, np.uint16),
        (8, False, 1, 0, np.uint8),
        (8, False, 1, -128, np.int8),
        (16, True, 1, 0, np.int16),
        (12, True, 1, 1024, np.int16),
        (12, False, 2, -1024, np.int16),  # -1024..7166
        (16, False, -1, 0, np.int32),  # a negative slope flips the range
        (12, False, 0.5, -1024, np.float32),
        (12, False, 1, -1024.5, np.float32),
    ],
)
def test_dtype_holds_the_rescaled_range_of_the_stored_bits(
    tmp_path: Path, bits: int, signed: bool, slope: float, intercept: float, dtype: type
) -> None:
    low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    stored = np.random.default_rng(bits).integers(low, high, size=(3, 4, 5), endpoint=True)
    stored[0, 0, :2] = low, high  # both ends of the range must survive the cast
    storage = np.int16 if signed else np.uint16
    write_series(tmp_path / "s", stored.astype(storage), bits_stored=bits, signed=signed, slope=slope,
                 intercept=intercept)
    source = open_dicom_series(tmp_path / "s")
    assert source.dtype == dtype
    data = VolumeProxy(source)[...]
    assert data.dtype == dtype
    np.testing.assert_array_equal(data, stored * slope + intercept)


def test_per_slice_rescale_is_applied_slice_by_slice(tmp_path: Path) -> None:
    stored = np.random.default_rng(5).integers(0, 4096, size=(4, 3, 5)).astype(np.uint16)
    folder = tmp_path / "pet"
    folder.mkdir()
    slopes, intercepts = (1, 2, 1, 3), (-1024, 0, 100, -5)
    for k in range(4):
        write_slice(folder / f"s{k}", stored[k], position=(0, 0, 3.0 * k), slope=slopes[k], intercept=intercepts[k])
    source = open_dicom_series(folder)
    assert source.dtype == np.int16  # the union -1024 .. 3*4095-5
    expected = stored * np.array(slopes)[:, None, None] + np.array(intercepts)[:, None, None]
    np.testing.assert_array_equal(VolumeProxy(source)[...], expected)


def test_missing_rescale_and_pixel_spacing_default(tmp_path: Path) -> None:
    stored = np.arange(2 * 3 * 4, dtype=np.uint16).reshape(2, 3, 4)
    write_series(tmp_path / "s", stored, slope=None, intercept=None, pixel_spacing=None)
    source = open_dicom_series(tmp_path / "s")
    assert source.dtype == np.uint16 and source.spacing == (2.5, 1.0, 1.0)
    np.testing.assert_array_equal(VolumeProxy(source)[...], stored)


def test_positions_rounded_within_the_tolerance_are_accepted(tmp_path: Path) -> None:
    folder = tmp_path / "jitter"
    folder.mkdir()
    jitter = (0.0, 0.004, -0.003, 0.002, 0.0)  # rounding of the DS strings, well under 1% of 2 mm
    for k, j in enumerate(jitter):
        write_slice(folder / f"s{k}", np.full((2, 2), k, np.uint16), position=(0, 0, 2.0 * k + j))
    source = open_dicom_series(folder)
    assert source.spacing[0] == pytest.approx(2.0)
    np.testing.assert_array_equal(VolumeProxy(source)[:, 0, 0], np.arange(5) - 1024)


def test_a_single_slice_takes_dz_from_its_header(tmp_path: Path) -> None:
    folder = tmp_path / "one"
    folder.mkdir()
    write_slice(folder / "only", np.ones((3, 4), np.uint16), position=None, orientation=None)
    source = open_dicom_series(folder)
    assert source.shape == (1, 3, 4) and source.spacing == (1.0, 0.75, 0.5)
    np.testing.assert_array_equal(VolumeProxy(source)[...], np.full((1, 3, 4), -1023))
    ct = open_dicom_series(TEST_FILES / "CT_small.dcm")  # a file path works too; SliceThickness 5
    assert ct.shape == (1, 128, 128) and ct.spacing == pytest.approx((5.0, 0.661468, 0.661468))


# --- pydicom's real files --------------------------------------------------------------


def test_real_ct_series_matches_pydicom() -> None:
    folder = DICOMDIR_TESTS / "98892001" / "CT5N"
    source = open_dicom_series(folder)
    # instance numbers run 6..10 downwards in patient z; z = 0 is the lowest slice
    assert source.files == ("3353", "3023", "2693", "2392", "2062")
    assert source.positions == pytest.approx([-1.2375, 1.2625, 3.7625, 6.2625, 8.7625])
    assert source.spacing == pytest.approx((2.5, 0.488281, 0.488281))
    assert source.dtype == np.int32  # 16 signed stored bits - 1024 need int32
    expected = []
    for name in source.files:
        ds = pydicom.dcmread(folder / name)
        expected.append(apply_rescale(ds.pixel_array, ds))
    np.testing.assert_array_equal(VolumeProxy(source)[...], np.stack(expected))


@pytest.mark.parametrize("name", ["emri_small.dcm", "emri_small_RLE.dcm", "emri_small_big_endian.dcm"])
def test_real_enhanced_mr_multiframe_file(name: str, tmp_path: Path) -> None:
    path = Path(get_testdata_file(name))
    reference = pydicom.dcmread(get_testdata_file("emri_small.dcm")).pixel_array
    source = open_dicom_series(path)
    assert source.shape == (10, 64, 64)
    assert source.dtype == np.uint16  # 12 bits stored, no rescale
    assert source.spacing == (1.2, 1.0, 1.0)  # SpacingBetweenSlices; no PixelSpacing in this file
    assert source.positions is None  # no per-frame positions: file order
    volume = VolumeProxy(source)
    np.testing.assert_array_equal(volume[3], reference[3])
    assert source.decoded == 1
    np.testing.assert_array_equal(volume[...], reference)
    shutil.copy(path, tmp_path / name)
    (tmp_path / "notes.txt").write_text("x")
    np.testing.assert_array_equal(VolumeProxy(open_dicom_series(tmp_path))[...], reference)


def test_real_enhanced_ct_uses_functional_groups() -> None:
    path = Path(get_testdata_file("eCT_Supplemental.dcm"))
    source = open_dicom_series(path)
    # the normal of (-1,0,0),(0,1,0) is -z: frame 2 at z=-149 comes before frame 1 at z=-159
    assert source.files == ("eCT_Supplemental.dcm frame 2", "eCT_Supplemental.dcm frame 1")
    assert source.spacing == pytest.approx((10.0, 0.388672, 0.388672))
    assert source.dtype == np.int32  # 16 unsigned bits, shared-group intercept -1024
    frames = pydicom.dcmread(path).pixel_array.astype(np.int32) - 1024
    np.testing.assert_array_equal(VolumeProxy(source)[...], frames[::-1])


# --- refusals --------------------------------------------------------------------------


def test_empty_or_non_dicom_folder_is_refused(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match=rf"{tmp_path}: no DICOM images found$"):
        open_dicom_series(tmp_path)
    (tmp_path / "a.txt").write_text("hello")
    shutil.copy(DICOMDIR_TESTS / "DICOMDIR", tmp_path / "DICOMDIR")
    with pytest.raises(FormatError, match=r"no DICOM images found \(skipped 2 non-image or non-DICOM files\)") as info:
        open_dicom_series(tmp_path)
    assert isinstance(info.value, OSError)
    with pytest.raises(FormatError, match=r"a.txt: not a DICOM file"):
        open_dicom_series(tmp_path / "a.txt")
    with pytest.raises(FormatError, match="no such file or folder"):
        open_dicom_series(tmp_path / "missing")


def test_several_series_are_refused_with_their_uids_and_counts(tmp_path: Path) -> None:
    stored = np.zeros((3, 2, 2), np.uint16)
    write_series(tmp_path, stored, series_uid="1.2.3.4", seed=1)
    folder = tmp_path
    for k in range(2):
        write_slice(folder / f"other{k}", stored[k], position=(0, 0, k), series_uid="1.2.3.5")
    with pytest.raises(FormatError) as info:
        open_dicom_series(folder)
    message = str(info.value)
    assert message.startswith(f"{folder}: 5 images from 2 series, expected one")
    assert "1.2.3.4: 3 files" in message and "1.2.3.5: 2 files (e.g. other0)" in message


def test_real_folder_of_three_series_is_refused() -> None:
    with pytest.raises(FormatError, match=r"7 images from 3 series") as info:
        open_dicom_series(DICOMDIR_TESTS / "98892003" / "MR2")
    assert "18148.0.136: 3 files" in str(info.value) and "18148.0.481: 1 files" in str(info.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"stored": np.zeros((3, 2), np.uint16)}, r"Rows differs between slices: 2 in s0, 3 in s2"),
        ({"stored": np.zeros((2, 3), np.uint16)}, r"Columns differs between slices: 2 in s0, 3 in s2"),
        ({"pixel_spacing": (0.75, 0.55)},
         r"PixelSpacing differs between slices: \[0.75, 0.5\] in s0, \[0.75, 0.55\] in s2"),
        ({"pixel_spacing": None}, r"PixelSpacing differs between slices: \[0.75, 0.5\] in s0, none in s2"),
        ({"orientation": (1, 0, 0, 0, 0.98, 0.198997)}, r"ImageOrientationPatient differs between slices"),
        ({"bits_stored": 16}, r"BitsStored differs between slices: 12 in s0, 16 in s2"),
        ({"signed": True}, r"PixelRepresentation \(signed\) differs"),
    ],
)
def test_slices_that_disagree_are_refused(tmp_path: Path, change: dict, message: str) -> None:
    for k in range(4):
        options = {"stored": np.zeros((2, 2), np.uint16), "position": (0, 0, 2.0 * k)}
        if k == 2:
            options.update(change)
        write_slice(tmp_path / f"s{k}", options.pop("stored"), **options)  # type: ignore[arg-type]
    with pytest.raises(FormatError, match=message) as info:
        open_dicom_series(tmp_path)
    assert str(info.value).startswith(f"{tmp_path}: ")


@pytest.mark.parametrize("folder", ["98892003/MR700", "98892001/CT2N"])
def test_real_series_with_changing_orientation_are_refused(folder: str) -> None:
    with pytest.raises(FormatError, match=r"ImageOrientationPatient differs between slices"):
        open_dicom_series(DICOMDIR_TESTS / folder)


def test_a_missing_slice_is_refused_with_the_gap(phantom_series) -> None:
    folder, _, paths = phantom_series
    paths[5].unlink()
    with pytest.raises(FormatError) as info:
        open_dicom_series(folder)
    assert str(info.value) == (
        f"{folder}: uneven slice spacing: gap of 5.0000 mm between {paths[4].name} and {paths[6].name} "
        "(z 4 and 5), expected 2.5000 mm within 0.0250 mm; about 1 slice(s) missing"
    )


def test_real_series_with_missing_slices_is_refused() -> None:
    with pytest.raises(FormatError, match=r"gap of 202.5000 mm between 17106 and 17136 .*about 161 slice\(s\) missing"):
        open_dicom_series(DICOMDIR_TESTS / "77654033" / "CT2")


def test_uneven_spacing_is_refused(tmp_path: Path) -> None:
    for k, z in enumerate((0.0, 2.0, 4.0, 6.6, 8.6)):
        write_slice(tmp_path / f"s{k}", np.zeros((2, 2), np.uint16), position=(0, 0, z))
    with pytest.raises(FormatError, match=r"uneven slice spacing: gap of 2.6000 mm between s2 and s3 \(z 2 and 3\), "
                                          r"expected 2.0000 mm within 0.0200 mm$"):
        open_dicom_series(tmp_path)


def test_slices_at_the_same_position_are_refused(tmp_path: Path) -> None:
    for k, z in enumerate((0.0, 2.0, 2.0, 4.0)):
        write_slice(tmp_path / f"s{k}", np.zeros((2, 2), np.uint16), position=(0, 0, z))
    with pytest.raises(FormatError, match=r"s1 and s2 lie at the same position 2.0000 mm"):
        open_dicom_series(tmp_path)


def test_missing_position_is_refused(tmp_path: Path) -> None:
    write_slice(tmp_path / "a", np.zeros((2, 2), np.uint16), position=(0, 0, 0))
    write_slice(tmp_path / "b", np.zeros((2, 2), np.uint16), position=None)
    with pytest.raises(FormatError, match=rf"{tmp_path}: b: ImagePositionPatient is missing; cannot order the slices"):
        open_dicom_series(tmp_path)


@pytest.mark.parametrize(
    ("pixel_spacing", "message"),
    [
        ((-0.75, 0.5), r"PixelSpacing \[-0.75, 0.5\]: expected two numbers > 0"),
        ((0.75, 0.0), r"PixelSpacing \[0.75, 0.0\]: expected two numbers > 0"),
        ((0.75, math.inf), r"PixelSpacing \[0.75, inf\] must be 2 finite numbers"),
    ],
)
@pytest.mark.filterwarnings("ignore:Invalid value for VR DS")  # pydicom's, on writing the inf
def test_a_pixel_spacing_that_is_not_finite_and_positive_is_refused(tmp_path: Path, pixel_spacing: tuple[float, float],
                                                                    message: str) -> None:
    write_series(tmp_path / "s", np.zeros((3, 2, 2), np.uint16), pixel_spacing=pixel_spacing)
    with pytest.raises(FormatError, match=rf"^{tmp_path / 's'}: IM\d{{4}}: {message}$"):
        open_dicom_series(tmp_path / "s")


def test_a_negative_slice_gap_in_the_header_is_refused_and_a_zero_one_skipped(tmp_path: Path) -> None:
    folder = tmp_path / "one"
    folder.mkdir()
    write_slice(folder / "only", np.ones((3, 4), np.uint16), position=None, orientation=None)
    ds = pydicom.dcmread(folder / "only")
    ds.SpacingBetweenSlices, ds.SliceThickness = "-2.5", "3"
    ds.save_as(folder / "only")
    with pytest.raises(FormatError, match=rf"^{folder}: only: SpacingBetweenSlices -2.5: expected a number > 0"):
        open_dicom_series(folder)
    ds.SpacingBetweenSlices = "0"  # none: SliceThickness gives dz
    ds.save_as(folder / "only")
    assert open_dicom_series(folder).spacing == (3.0, 0.75, 0.5)


def test_a_slice_gap_that_overflows_is_refused(tmp_path: Path) -> None:
    paths = write_series(tmp_path / "far", np.zeros((3, 2, 2), np.uint16))
    for path, z in zip(paths, ("-1e308", "0", "1e308")):  # even gaps of 1e308 mm, 2e308 mm in all: inf
        ds = pydicom.dcmread(path)
        ds.ImagePositionPatient = ["0", "0", z]
        ds.save_as(path)
    with pytest.raises(FormatError, match=r"far: spacing \(slice gap, PixelSpacing\): expected three finite "
                                          r"numbers > 0, found \(inf, 0.75, 0.5\)"):
        open_dicom_series(tmp_path / "far")


def test_a_truncated_slice_is_refused_not_skipped(tmp_path: Path) -> None:
    write_series(tmp_path, np.zeros((3, 2, 2), np.uint16))
    victim = sorted(tmp_path.iterdir())[0]
    victim.write_bytes(victim.read_bytes()[:300])  # the file meta survives, the image header does not
    with pytest.raises(FormatError, match=rf"{victim.name}: CT Image Storage without Rows/Columns"):
        open_dicom_series(tmp_path)


def test_a_multiframe_file_of_the_same_series_among_slices_is_refused(tmp_path: Path) -> None:
    multi = pydicom.dcmread(get_testdata_file("emri_small.dcm"))
    write_series(tmp_path, np.zeros((2, 64, 64), np.uint16), series_uid=multi.SeriesInstanceUID)
    shutil.copy(get_testdata_file("emri_small.dcm"), tmp_path / "multi.dcm")
    with pytest.raises(FormatError, match=r"1 multi-frame files among 3 images \(multi.dcm\); haarvol reads one"):
        open_dicom_series(tmp_path)


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("SC_rgb.dcm", r"SamplesPerPixel 3; only greyscale is supported"),
        ("liver.dcm", r"BitsAllocated 1 / BitsStored 1 is not supported"),
    ],
)
def test_unsupported_real_images_are_refused(name: str, message: str) -> None:
    with pytest.raises(FormatError, match=message):
        open_dicom_series(get_testdata_file(name))


def test_compressed_pixel_data_needs_its_decoder() -> None:
    path = Path(get_testdata_file("MR_small_jp2klossless.dcm"))
    reference = pydicom.dcmread(TEST_FILES / "MR_small.dcm").pixel_array
    if get_decoder(pydicom.dcmread(path, stop_before_pixels=True).file_meta.TransferSyntaxUID).is_available:
        np.testing.assert_array_equal(VolumeProxy(open_dicom_series(path))[0], reference)
    else:
        with pytest.raises(MissingDependencyError, match=r"JPEG 2000 .* needs one of: .*haarvol\[io\]"):
            open_dicom_series(path)


def test_missing_pydicom_names_the_extra(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "pydicom", None)  # what an environment without pydicom imports
    with pytest.raises(MissingDependencyError, match=r"pip install haarvol\[io\]") as info:
        open_dicom_series(tmp_path)
    assert isinstance(info.value, ImportError)

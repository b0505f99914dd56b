"""DICOM as real exams come, and DICOM's part of the world frame.

One head (the Colin27 T1 read with nibabel, subsampled to 4 x 5 x 6 mm and turned into a
pseudo-CT with rescale slope 2 and intercept -1024) is written with pydicom as an axial,
a coronal and a sagittal series in one folder, with a localizer series, a localizer inside
the axial series and a stray axial image inside the coronal one. The slices are cut from
the head's array by hand, from DICOM's definitions (columns along ImageOrientationPatient's
row direction, rows along its column direction, PixelSpacing row spacing first, LPS
positions), not with haarvol's maths; every voxel the reader returns is then traced
through its geometry and the head's NIfTI affine back to the head's array.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import nibabel
import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.dataset import FileMetaDataset
from pydicom.uid import EnhancedCTImageStorage, ExplicitVRLittleEndian, generate_uid

import haarvol
from haarvol.cli import main, parser
from haarvol.errors import FormatError, HaarvolWarning, InvalidInputError
from haarvol.io import open_source, open_volume
from haarvol.io.sources.dicom import DicomSeries, SeriesInfo, list_series, open_dicom_series
from haarvol.render.sheet import iter_levels
from haarvol.volume.geometry import geometry_of
from haarvol.volume.source import VolumeProxy

from .test_dicom import write_slice
from .test_source_conformance import dicom_item

SAMPLE = Path(__file__).parents[2] / "samples" / "data" / "colin27_t1.nii.gz"
STEP = (4, 5, 6)  # sample voxels per head voxel along i (R), j (A), k (S): 4, 5 and 6 mm
SLOPE, INTERCEPT = 2, -1024
AXIAL = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)      # rows run to the patient's left, columns to posterior
CORONAL = (1.0, 0.0, 0.0, 0.0, 0.0, -1.0)   # left, then down (inferior)
SAGITTAL = (0.0, 1.0, 0.0, 0.0, 0.0, -1.0)  # posterior, then down


@dataclass(frozen=True)
class Head:
    """The pseudo-CT head: ``hu[i, j, k]`` towards R, A, S and the NIfTI affine of ``hu``."""

    hu: np.ndarray
    affine: np.ndarray

    @property
    def stored(self) -> np.ndarray:
        return ((self.hu.astype(np.int32) - INTERCEPT) // SLOPE).astype(np.uint16)

    def lps(self, i: int, j: int, k: int) -> tuple[float, float, float]:
        """The DICOM patient position of voxel (i, j, k): RAS with X and Y negated."""
        x, y, z, _ = self.affine @ (i, j, k, 1)
        return -x, -y, z


@dataclass(frozen=True)
class Series:
    uid: str
    number: int
    description: str


@pytest.fixture(scope="module")
def head() -> Head:
    image = nibabel.load(SAMPLE)
    assert nibabel.aff2axcodes(image.affine) == ("R", "A", "S")
    t1 = np.asarray(image.dataobj)[:: STEP[0], :: STEP[1], :: STEP[2]]
    hu = t1.astype(np.int16) * 8 - 1000  # -1000 (air) .. 1040: stored (hu + 1024) / 2 fits 12 bits
    affine = image.affine @ np.diag([*STEP, 1])
    assert hu.shape == (46, 44, 31)
    return Head(hu, affine)


def write_image(path: Path, stored: np.ndarray, series: Series, *,
                image_type: Sequence[str] = ("ORIGINAL", "PRIMARY", "AXIAL"), **options: object) -> None:
    """One single-frame CT image of ``stored`` (rows, columns) in ``series``, with the head's rescale."""
    write_slice(path, stored, series_uid=series.uid, slope=SLOPE, intercept=INTERCEPT,
                SeriesNumber=series.number, SeriesDescription=series.description, ImageType=list(image_type),
                **options)


def planes(head: Head, orientation: str) -> tuple[list[tuple[np.ndarray, tuple[float, float, float]]],
                                                  tuple[float, ...], tuple[float, float]]:
    """The head as slices of one orientation, in the order of the head's array: (pixels,
    ImagePositionPatient) each, then ImageOrientationPatient and PixelSpacing. ``pixels[y, x]``:
    x runs along the row direction, y along the column direction; the position is that of
    pixel (0, 0)."""
    stored = head.stored
    ni, nj, nk = stored.shape
    di, dj, dk = STEP
    if orientation == "axial":  # x: i downwards (to L), y: j downwards (to P), one slice per k
        return ([(stored[::-1, ::-1, k].T, head.lps(ni - 1, nj - 1, k)) for k in range(nk)], AXIAL, (dj, di))
    if orientation == "coronal":  # x: i downwards (to L), y: k downwards (to I), one slice per j
        return ([(stored[::-1, j, ::-1].T, head.lps(ni - 1, j, nk - 1)) for j in range(nj)], CORONAL, (dk, di))
    assert orientation == "sagittal"  # x: j downwards (to P), y: k downwards (to I), one slice per i
    return ([(stored[i, ::-1, ::-1].T, head.lps(i, nj - 1, nk - 1)) for i in range(ni)], SAGITTAL, (dk, dj))


def write_planes(folder: Path, head: Head, orientation: str, series: Series, prefix: str) -> list[Path]:
    """The head as one series, in file names that are not in slice order."""
    folder.mkdir(parents=True, exist_ok=True)
    slices, cosines, pixel_spacing = planes(head, orientation)
    names = np.random.default_rng(len(slices)).permutation(len(slices))
    paths = [folder / f"{prefix}{names[n]:04d}" for n in range(len(slices))]
    for path, (pixels, position), n in zip(paths, slices, names):
        write_image(path, pixels, series, position=position, orientation=cosines, pixel_spacing=pixel_spacing,
                    instance=int(n) + 1)
    return paths


SCOUT = Series("1.2.826.0.1.3680043.8.498.101", 1, "Scout")
AX = Series("1.2.826.0.1.3680043.8.498.102", 2, "Ax head")
COR = Series("1.2.826.0.1.3680043.8.498.103", 3, "Cor head")
SAG = Series("1.2.826.0.1.3680043.8.498.104", 4, "Sag head")


@pytest.fixture(scope="module")
def exam(head: Head, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One folder as a scanner exports an exam: a localizer series of two images, the axial
    series with a localizer of its own, the coronal series with a stray axial image, and
    the sagittal series."""
    folder = tmp_path_factory.mktemp("exam")
    for orientation, series, prefix in (("axial", AX, "AX"), ("coronal", COR, "COR"), ("sagittal", SAG, "SAG")):
        write_planes(folder, head, orientation, series, prefix)
    localizer = ("ORIGINAL", "PRIMARY", "LOCALIZER")
    coronal, _, _ = planes(head, "coronal")
    sagittal, _, _ = planes(head, "sagittal")
    for name, (pixels, position), cosines, spacing in (("LOC1", coronal[22], CORONAL, (6, 4)),
                                                        ("LOC2", sagittal[23], SAGITTAL, (6, 5))):
        write_image(folder / name, pixels, SCOUT, position=position, orientation=cosines, pixel_spacing=spacing,
                    image_type=localizer)
    axial, _, _ = planes(head, "axial")
    write_image(folder / "AX_LOC", coronal[20][0], AX, position=coronal[20][1], orientation=CORONAL,
                pixel_spacing=(6, 4), image_type=localizer)
    write_image(folder / "COR_EXTRA", axial[15][0], COR, position=axial[15][1], orientation=AXIAL,
                pixel_spacing=(5, 4))
    (folder / "README.txt").write_text("exported by the scanner\n")
    return folder


def assert_traces_to_the_head(source: DicomSeries, head: Head) -> None:
    """Every voxel of ``source`` lies, by its geometry, at a voxel centre of the head (by
    the head's NIfTI affine), and holds that voxel's value."""
    data = VolumeProxy(source)[...]
    assert data.dtype == np.int16 and sorted(data.shape) == sorted(head.hu.shape)
    zyx = np.indices(data.shape).reshape(3, -1)
    world = source.geometry.matrix @ np.vstack([zyx, np.ones(zyx.shape[1])])
    ijk = np.linalg.inv(head.affine) @ world
    index = np.rint(ijk[:3]).astype(int)
    np.testing.assert_allclose(ijk[:3], index, atol=1e-6)
    np.testing.assert_array_equal(data.ravel(), head.hu[index[0], index[1], index[2]])


# --- several series ------------------------------------------------------------------


def test_list_series_gives_number_description_modality_slices_and_size(exam: Path) -> None:
    found = list_series(exam)
    assert [s.number for s in found] == [1, 2, 3, 4]
    assert [s.description for s in found] == ["Scout", "Ax head", "Cor head", "Sag head"]
    assert [s.uid for s in found] == [SCOUT.uid, AX.uid, COR.uid, SAG.uid]
    assert {s.modality for s in found} == {"CT"}
    assert [s.localizer for s in found] == [True, False, False, False]
    assert [s.slices for s in found] == [2, 32, 45, 46]  # the localizer and the stray image counted in
    # rows x columns x slices of the most common size: the stray images do not count there
    assert [s.size for s in found] == [(31, 46, 1), (44, 46, 31), (31, 46, 44), (31, 44, 46)]
    assert found[1].files[0] == "AX0000" and len(found[1].files) == 32 and "AX_LOC" in found[1].files
    assert str(found[1]) == (f"series 2 'Ax head' CT, 32 slices, 44 x 46 x 31, UID {AX.uid}: 32 files (e.g. AX0000)")
    assert str(found[0]).startswith("series 1 'Scout' CT, localizer, 2 slices")
    assert isinstance(found[0], SeriesInfo) and found[0].label == "series 1 'Scout'"


def test_a_folder_of_several_series_is_refused_with_the_list(exam: Path) -> None:
    with pytest.raises(FormatError) as info:
        open_dicom_series(exam)
    message = str(info.value)
    assert message.startswith(f"{exam}: 125 images from 4 series, expected one; choose one with series= (--series) "
                              "by SeriesNumber, SeriesInstanceUID or SeriesDescription: series 1 'Scout' CT")
    for series in list_series(exam):
        assert str(series) in message


@pytest.mark.parametrize("choice", [4, "4", SAG.uid, "Sag head"])
def test_a_series_is_chosen_by_number_uid_or_description(exam: Path, choice: str | int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", HaarvolWarning)  # the sagittal series has no localizer to skip
        source = open_dicom_series(exam, series=choice)
    assert source.series.uid == SAG.uid and source.series_uid == SAG.uid
    assert source.shape == (46, 31, 44) and source.localizers == ()
    assert source.skipped == ("README.txt",)
    # through the format table, the same reader option
    assert open_source(exam, series=choice).shape == (46, 31, 44)
    assert open_volume(exam, series=choice).spacing == (4.0, 6.0, 5.0)


def test_a_choice_that_matches_no_series_or_several_is_refused(exam: Path, tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=rf"^{exam}: no series has the SeriesNumber, SeriesInstanceUID or "
                                                r"SeriesDescription 'Ax '; the series: series 1 'Scout'") as info:
        open_dicom_series(exam, series="Ax ")  # exact: neither "Ax head" nor a stripped "Ax"
    assert "series 4 'Sag head' CT, 46 slices" in str(info.value)
    with pytest.raises(InvalidInputError, match="no series has .* 'ax head'"):
        open_dicom_series(exam, series="ax head")
    pixels = np.zeros((4, 5), np.uint16)
    for uid, description in (("1.2.3.1", "T1"), ("1.2.3.2", "T1"), ("1.2.3.3", "T2")):
        for k in range(3):
            write_image(tmp_path / f"{uid}-{k}", pixels, Series(uid, 7 if uid != "1.2.3.3" else 8, description),
                        position=(0, 0, 2.0 * k), orientation=AXIAL, pixel_spacing=(1, 1))
    for choice in (7, "T1"):
        with pytest.raises(InvalidInputError) as info:
            open_dicom_series(tmp_path, series=choice)
        message = str(info.value)
        assert message.startswith(f"{tmp_path}: series '{choice}' is ambiguous, 2 series match it: series 7 'T1' CT")
        assert "UID 1.2.3.1: 3 files" in message and "UID 1.2.3.2: 3 files" in message and "1.2.3.3" not in message
        assert message.endswith("; choose one by its SeriesInstanceUID")
    assert open_dicom_series(tmp_path, series="1.2.3.2").files == ("1.2.3.2-0", "1.2.3.2-1", "1.2.3.2-2")
    assert open_dicom_series(tmp_path, series="T2").series.number == 8


def test_the_reader_option_is_refused_by_a_format_that_takes_none(tmp_path: Path) -> None:
    np.save(tmp_path / "v.npy", np.zeros((2, 3, 4), np.uint8))
    with pytest.raises(InvalidInputError, match=r"v.npy: the npy reader takes no option series$"):
        open_volume(tmp_path / "v.npy", series="2")
    assert open_volume(tmp_path / "v.npy", series=None).shape == (2, 3, 4)  # None: not given


# --- localizers -------------------------------------------------------------------------


def test_a_localizer_in_the_series_is_skipped_with_one_warning(exam: Path, head: Head) -> None:
    with pytest.warns(HaarvolWarning) as caught:
        source = open_dicom_series(exam, series="Ax head")
    assert [str(w.message) for w in caught] == [f"{exam}: skipped localizer images: AX_LOC (ImageType LOCALIZER)"]
    assert source.localizers == ("AX_LOC",)
    assert source.shape == (31, 44, 46) and "AX_LOC" not in source.files
    assert_traces_to_the_head(source, head)


def test_an_image_of_another_size_and_orientation_is_skipped_as_a_scout(exam: Path, head: Head) -> None:
    with pytest.warns(HaarvolWarning) as caught:
        source = open_dicom_series(exam, series=3)
    assert [str(w.message) for w in caught] == [f"{exam}: skipped localizer images: COR_EXTRA (Rows 44, not the "
                                                "series' 31)"]
    assert source.localizers == ("COR_EXTRA",) and source.shape == (44, 31, 46)
    assert_traces_to_the_head(source, head)


def test_a_localizer_series_beside_one_series_is_passed_over(exam: Path, tmp_path: Path) -> None:
    for path in exam.iterdir():
        if path.name.startswith(("LOC", "SAG")):
            shutil.copy(path, tmp_path / path.name)
    with pytest.warns(HaarvolWarning) as caught:
        source = open_dicom_series(tmp_path)
    assert [str(w.message) for w in caught] == [
        f"{tmp_path}: skipped localizer images: series 1 'Scout' (2 localizer files: LOC1, LOC2)"]
    assert source.series.number == 4 and source.localizers == ("LOC1", "LOC2")
    # chosen on purpose, a localizer series is read as it is: two planes are no volume
    with pytest.raises(FormatError, match=rf"^{tmp_path}: Columns differs between slices: 46 in LOC1, 44 in LOC2$"):
        open_dicom_series(tmp_path, series="Scout")


def test_slices_of_another_size_or_orientation_inside_the_stack_are_named(head: Head, tmp_path: Path) -> None:
    paths = write_planes(tmp_path / "cols", head, "axial", AX, "AX")
    for path in (paths[10], paths[20]):  # two slices in the stack, cut narrower: no scouts
        ds = pydicom.dcmread(path)
        ds.PixelData = np.ascontiguousarray(ds.pixel_array[:, :45]).tobytes()
        ds.Columns = 45
        ds.save_as(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", HaarvolWarning)
        with pytest.raises(FormatError) as info:
            open_dicom_series(tmp_path / "cols")
    first = min(p.name for p in paths if p not in (paths[10], paths[20]))
    named = sorted(p.name for p in (paths[10], paths[20]))
    assert str(info.value).startswith(f"{tmp_path / 'cols'}: Columns differs between slices: 46 in {first}, 45 in ")
    assert str(info.value).endswith(f"; 2 of 31 slices differ from {first}: {named[0]}, {named[1]}")

    paths = write_planes(tmp_path / "tilted", head, "axial", AX, "AX")
    ds = pydicom.dcmread(paths[15])
    ds.ImageOrientationPatient = ["1", "0", "0", "0", "0.9848077530", "0.1736481777"]  # 10 degrees off
    ds.save_as(paths[15])
    with pytest.raises(FormatError, match=rf"ImageOrientationPatient differs between slices: \[1, 0, 0, 0, 1, 0\] "
                                          rf"in AX\d{{4}}, \[1, 0, 0, 0, 0.984808, 0.173648\] in {paths[15].name}$"):
        open_dicom_series(tmp_path / "tilted")


# --- the world frame --------------------------------------------------------------------


@pytest.mark.parametrize(("series", "codes", "shape", "spacing"), [
    ("Ax head", "LPS", (31, 44, 46), (6.0, 5.0, 4.0)),
    ("Cor head", "LIP", (44, 31, 46), (5.0, 6.0, 4.0)),
    ("Sag head", "PIR", (46, 31, 44), (4.0, 6.0, 5.0)),
])
def test_every_orientation_maps_the_anatomy_to_the_same_ras_millimetres(
        exam: Path, head: Head, series: str, codes: str, shape: tuple[int, ...], spacing: tuple[float, ...]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", HaarvolWarning)
        source = open_dicom_series(exam, series=series)
    geometry = geometry_of(source)
    assert geometry is source.geometry
    assert (geometry.frame, geometry.source_frame, geometry.oblique) == ("RAS", "DICOM LPS", False)
    assert geometry.axis_codes() == codes
    assert source.shape == shape and source.spacing == spacing == geometry.spacing
    assert_traces_to_the_head(source, head)
    # one point of anatomy, by hand: the head's voxel (30, 20, 10) is where the geometry puts it
    i, j, k = 30, 20, 10
    ras = head.affine @ (i, j, k, 1)
    zyx = np.linalg.solve(geometry.matrix, ras)[:3]
    z, y, x = (int(v) for v in np.rint(zyx))
    np.testing.assert_allclose(zyx, (z, y, x), atol=1e-9)
    assert VolumeProxy(source)[z, y, x] == head.hu[i, j, k]
    # and slice 0, row 0, column 0 is the first position the files give, in RAS
    first = pydicom.dcmread(exam / source.files[0])
    lps = [float(v) for v in first.ImagePositionPatient]
    assert geometry.origin == (-lps[0], -lps[1], lps[2])


def test_an_enhanced_ct_takes_its_geometry_from_the_functional_groups(exam: Path, head: Head,
                                                                      tmp_path: Path) -> None:
    slices, cosines, (dy, dx) = planes(head, "axial")
    order = list(range(len(slices)))[::-1]  # frames stored top down: only the positions order them
    meta = FileMetaDataset()
    meta.TransferSyntaxUID, meta.MediaStorageSOPClassUID = ExplicitVRLittleEndian, EnhancedCTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    rows, columns = slices[0][0].shape
    ds = dicom_item(SOPClassUID=EnhancedCTImageStorage, SOPInstanceUID=meta.MediaStorageSOPInstanceUID, Modality="CT",
                    SeriesInstanceUID=generate_uid(), NumberOfFrames=len(slices), Rows=rows, Columns=columns,
                    SamplesPerPixel=1, PhotometricInterpretation="MONOCHROME2", BitsAllocated=16, BitsStored=12,
                    HighBit=11, PixelRepresentation=0)
    ds.file_meta = meta
    ds.SharedFunctionalGroupsSequence = [dicom_item(
        PixelMeasuresSequence=[dicom_item(PixelSpacing=[dy, dx], SliceThickness=STEP[2])],
        PlaneOrientationSequence=[dicom_item(ImageOrientationPatient=list(cosines))],
        PixelValueTransformationSequence=[dicom_item(RescaleSlope=SLOPE, RescaleIntercept=INTERCEPT,
                                                     RescaleType="HU")],
    )]
    ds.PerFrameFunctionalGroupsSequence = [
        dicom_item(PlanePositionSequence=[dicom_item(ImagePositionPatient=list(slices[k][1]))]) for k in order]
    ds.PixelData = np.stack([slices[k][0] for k in order]).astype("<u2").tobytes()
    ds.save_as(tmp_path / "enhanced.dcm", enforce_file_format=True)
    source = open_dicom_series(tmp_path / "enhanced.dcm")
    assert source.files[0] == f"enhanced.dcm frame {len(slices)}"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", HaarvolWarning)
        axial = open_dicom_series(exam, series="Ax head")
    assert source.geometry == axial.geometry
    assert_traces_to_the_head(source, head)


def test_a_real_enhanced_ct_places_its_frames_by_the_per_frame_positions() -> None:
    path = get_testdata_file("eCT_Supplemental.dcm")
    geometry = open_dicom_series(path).geometry
    groups = pydicom.dcmread(path, stop_before_pixels=True).PerFrameFunctionalGroupsSequence
    lowest = [float(v) for v in groups[1].PlanePositionSequence[0].ImagePositionPatient]  # frame 2 comes first
    assert geometry.origin == (-lowest[0], -lowest[1], lowest[2])
    # rows run to the patient's right (-1, 0, 0), columns to posterior: the normal points down
    np.testing.assert_allclose(geometry.matrix[:3, :3], [[0, 0, 0.388672], [0, -0.388672, 0], [-10, 0, 0]])
    assert geometry.axis_codes() == "RPI" and not geometry.oblique


def rotation(degrees_z: float, degrees_x: float) -> np.ndarray:
    cz, sz = math.cos(math.radians(degrees_z)), math.sin(math.radians(degrees_z))
    cx, sx = math.cos(math.radians(degrees_x)), math.sin(math.radians(degrees_x))
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])


def test_an_oblique_series_keeps_its_full_affine(tmp_path: Path) -> None:
    turn = rotation(20, 15)
    row, column, normal = turn[:, 0], turn[:, 1], turn[:, 2]  # LPS directions of x, y and the slices
    origin, dz, (dy, dx) = np.array([-80.0, 60.0, -30.0]), 3.0, (0.8, 0.6)
    stored = np.random.default_rng(2).integers(0, 4096, (5, 6, 7)).astype(np.uint16)
    for k in (3, 0, 4, 1, 2):
        write_image(tmp_path / f"OB{k}", stored[k], AX, position=origin + k * dz * normal,
                    orientation=(*row, *column), pixel_spacing=(dy, dx))
    source = open_dicom_series(tmp_path)
    geometry = source.geometry
    expected = np.eye(4)
    expected[:3, 0], expected[:3, 1], expected[:3, 2], expected[:3, 3] = dz * normal, dy * column, dx * row, origin
    expected[:2] *= -1  # LPS to RAS
    np.testing.assert_allclose(geometry.matrix, expected, atol=1e-4)
    assert geometry.oblique and geometry.frame == "RAS" and geometry.axis_codes() == "LPS"
    assert source.spacing == pytest.approx((dz, dy, dx), abs=1e-4)
    np.testing.assert_allclose(geometry.spacing, source.spacing, rtol=1e-12)
    np.testing.assert_array_equal(open_volume(tmp_path)[...], stored.astype(np.int16) * SLOPE + INTERCEPT)


def test_gantry_tilt_keeps_the_sheared_grid(tmp_path: Path) -> None:
    # a CT gantry tilted 12 degrees: the slices lean, the table moves straight along z
    tilt = math.radians(12)
    column = (0.0, math.cos(tilt), math.sin(tilt))
    table = 2.5
    for k in range(4):
        write_image(tmp_path / f"T{k}", np.full((3, 4), k, np.uint16), AX, position=(-20.0, -30.0, 10.0 + k * table),
                    orientation=(1.0, 0.0, 0.0, *column), pixel_spacing=(0.5, 0.5))
    source = open_dicom_series(tmp_path)
    matrix = source.geometry.matrix
    np.testing.assert_allclose(matrix[:3, 0], (0.0, 0.0, table), atol=1e-9)  # the step from slice to slice
    np.testing.assert_allclose(matrix[:3, 1], (0.0, -0.5 * column[1], 0.5 * column[2]), atol=1e-6)
    assert source.spacing == pytest.approx((table, 0.5, 0.5)) and source.geometry.oblique
    assert source.positions == pytest.approx([30 * math.sin(tilt) + (10.0 + k * table) * math.cos(tilt)
                                              for k in range(4)], abs=1e-4)


def test_a_series_without_orientation_has_the_unknown_frame(tmp_path: Path) -> None:
    write_image(tmp_path / "only", np.ones((3, 4), np.uint16), AX, position=None, orientation=None,
                pixel_spacing=(0.75, 0.5))
    geometry = open_dicom_series(tmp_path).geometry
    assert geometry.frame == "unknown" and geometry.spacing == (1.0, 0.75, 0.5)
    assert geometry.source_frame == "DICOM (no ImageOrientationPatient)"


# --- the command line -------------------------------------------------------------------


def test_every_command_that_reads_a_source_takes_series() -> None:
    command_line = parser()
    for argv in (["info", "exam"], ["convert", "exam", "out.nii"], ["encode", "exam", "store"],
                 ["transform", "exam"], ["render", "exam", "-o", "out.png"]):
        assert command_line.parse_args([*argv, "--series", "Ax head"]).series == "Ax head"
        assert command_line.parse_args(argv).series is None


def test_info_chooses_the_series_and_prints_the_warning_in_one_line(exam: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(exam), "--series", "3", "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["shape"] == [44, 31, 46]
    assert err == f"haarvol info: warning: {exam}: skipped localizer images: COR_EXTRA (Rows 44, not the series' 31)\n"
    assert main(["info", str(exam)]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1
    assert err.startswith(f"haarvol info: error: {exam}: 125 images from 4 series, expected one; choose one with "
                          "series= (--series)")
    assert main(["info", str(exam), "--series", "9"]) == 2
    assert "no series has the SeriesNumber, SeriesInstanceUID or SeriesDescription '9'" in capsys.readouterr().err


def test_encode_reads_the_chosen_series(exam: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["encode", str(exam), str(tmp_path / "sag.zarr"), "--series", "Sag head"]) == 0
    assert "warning" not in capsys.readouterr().err  # the sagittal series has nothing to skip
    store = haarvol.open(tmp_path / "sag.zarr")
    assert store.meta.source == f"{exam} (series=Sag head)"
    expected = open_volume(exam, series="Sag head")[...]
    np.testing.assert_array_equal(store.read(0), expected)


def test_convert_to_nifti_keeps_the_anatomy_in_place(exam: Path, head: Head, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["convert", str(exam), str(tmp_path / "cor.nii"), "--series", "Cor head"]) == 0
    assert capsys.readouterr().err == (f"haarvol convert: warning: {exam}: skipped localizer images: COR_EXTRA "
                                       "(Rows 44, not the series' 31)\n")
    image = nibabel.load(tmp_path / "cor.nii")
    assert nibabel.aff2axcodes(image.affine) == ("L", "I", "P")  # not the +diag of an unknown frame
    data = np.asarray(image.dataobj)
    ijk = np.indices(data.shape).reshape(3, -1)
    index = np.linalg.inv(head.affine) @ image.affine @ np.vstack([ijk, np.ones(ijk.shape[1])])
    found = np.rint(index[:3]).astype(int)
    np.testing.assert_allclose(index[:3], found, atol=1e-4)  # the sform is float32
    np.testing.assert_array_equal(data.ravel(), head.hu[found[0], found[1], found[2]])


def test_transform_reads_the_chosen_series(exam: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["transform", str(exam), "--series", SAG.uid]) == 0
    out = capsys.readouterr().out
    assert "shape (z, y, x): (46, 31, 44)" in out and "round trip: exact, bit for bit" in out


def test_the_levels_to_render_are_those_of_the_chosen_series(exam: Path) -> None:
    finest = list(iter_levels(str(exam), options={"series": "Sag head"}))[-1]
    assert finest.level == 0 and finest.spacing == (4.0, 6.0, 5.0)
    np.testing.assert_array_equal(finest.data, open_volume(exam, series="Sag head")[...])


def test_series_given_for_a_file_that_takes_none_is_one_error_line(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    np.save(tmp_path / "v.npy", np.zeros((2, 3, 4), np.uint8))
    assert main(["info", str(tmp_path / "v.npy"), "--series", "2"]) == 2
    assert capsys.readouterr().err == (f"haarvol info: error: {tmp_path / 'v.npy'}: the npy reader takes no "
                                       "option series\n")


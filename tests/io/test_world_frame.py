"""The patient/world frame end to end (issue 15): NIfTI in, through ``convert`` or a store,
NIfTI out, with nibabel as the independent reader.

The head is the Colin27 template (the repository's sample, the head of MRIcron's
``ch2.nii.gz``), cropped, stored neurologically (RAS) and radiologically (x flipped in the
array, the affine's x column negated): the same anatomy in world space. Whatever path it
takes, every output voxel must land, in millimetres, on the reference voxel of the same value.
"""

from __future__ import annotations

import json
import math
import re
import struct
import warnings
from pathlib import Path

import nibabel
import numpy as np
import pytest

from haarvol.cli import main
from haarvol.errors import FormatError, HaarvolWarning
from haarvol.io.sources.formats import open_source
from haarvol.io.sources.hdr import read_hdr
from haarvol.io.sources.nifti import open_nifti
from haarvol.io.sources.writers import create_writer
from haarvol.stream.refine import open_store
from haarvol.volume.geometry import Geometry, geometry_of
from haarvol.volume.source import VolumeProxy

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.nii.gz"
CROP = (slice(40, 136), slice(50, 162), slice(40, 136))  # (x, y, z): even lengths, so levels pair alike
ORIENTATION_BYTES = [(76, 92), (252, 328)]  # pixdim[0:4]; qform/sform codes, quatern, qoffset, srow


def level_matrix(k: int) -> np.ndarray:
    """Level k's voxel i in full-resolution indices (the centre convention), in NIfTI (i, j, k) order."""
    size = 2.0**k
    scale = np.diag([size, size, size, 1.0])
    scale[:3, 3] = (size - 1) / 2
    return scale


def save(data: np.ndarray, path: Path, sform: np.ndarray | None, qform: np.ndarray | None = None,
         sform_code: int = 1, qform_code: int = 1) -> Path:
    image = nibabel.Nifti1Image(data, sform if sform is not None else qform)
    image.set_sform(sform, code=sform_code if sform is not None else 0)
    image.set_qform(qform, code=qform_code if qform is not None else 0)
    nibabel.save(image, path)
    return path


@pytest.fixture(scope="module")
def heads(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``neuro`` and ``radio``: the same cropped head, as RAS and as LAS NIfTI files."""
    folder = tmp_path_factory.mktemp("heads")
    template = nibabel.load(SAMPLE)
    data = np.asanyarray(template.dataobj)[CROP]
    affine = template.affine.copy()
    affine[:3, 3] += affine[:3, :3] @ [s.start for s in CROP]
    flip = np.eye(4)
    flip[0, 0], flip[0, 3] = -1.0, data.shape[0] - 1  # radiological index i' is neurological nx - 1 - i
    return {"neuro": save(data, folder / "neuro.nii", affine, affine),
            "radio": save(np.ascontiguousarray(data[::-1]), folder / "radio.nii", affine @ flip, affine @ flip)}


@pytest.fixture(scope="module")
def stores(heads: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("stores")
    for name, path in heads.items():
        assert main(["encode", str(path), str(folder / f"{name}.haar"), "--levels", "2"]) == 0
    return {name: folder / f"{name}.haar" for name in heads}


def assert_same_anatomy(image: nibabel.Nifti1Image, reference: nibabel.Nifti1Image) -> None:
    """Every voxel of ``image`` lies, in world millimetres, on a voxel of ``reference`` that
    holds the same value (the whole array resampled by index)."""
    data, expected = np.asanyarray(image.dataobj), np.asanyarray(reference.dataobj)
    index = np.indices(data.shape).reshape(3, -1)
    world = image.affine @ np.vstack([index, np.ones(index.shape[1])])
    there = np.linalg.solve(reference.affine, world)[:3]
    rounded = np.round(there).astype(int)
    np.testing.assert_allclose(there, rounded, atol=1e-4)  # voxel centres on voxel centres
    assert all((0 <= rounded[a]).all() and (rounded[a] < expected.shape[a]).all() for a in range(3))
    np.testing.assert_array_equal(data.reshape(-1), expected[tuple(rounded)])


def orientation_bytes(path: Path) -> bytes:
    raw = path.read_bytes()
    return b"".join(raw[a:b] for a, b in ORIENTATION_BYTES)


def test_the_two_heads_are_one_anatomy(heads: dict[str, Path]) -> None:
    neuro, radio = (nibabel.load(heads[n]) for n in ("neuro", "radio"))
    assert nibabel.aff2axcodes(neuro.affine) == ("R", "A", "S")
    assert nibabel.aff2axcodes(radio.affine) == ("L", "A", "S")
    assert_same_anatomy(radio, neuro)


@pytest.mark.parametrize("name", ["neuro", "radio"])
def test_the_source_geometry_is_nibabels_affine(heads: dict[str, Path], name: str) -> None:
    source = open_nifti(heads[name])
    expected = nibabel.load(heads[name])
    assert np.array_equal(source.geometry.nifti_affine(), expected.affine)
    assert source.geometry.frame == "RAS"
    assert source.geometry.source_frame == "NIfTI sform (code 1, scanner)"
    assert source.geometry.axis_codes() == "".join(nibabel.aff2axcodes(expected.affine))


@pytest.mark.parametrize("name", ["neuro", "radio"])
def test_convert_keeps_the_world_frame_bit_for_bit(heads: dict[str, Path], tmp_path: Path, name: str) -> None:
    out = tmp_path / "out.nii"
    assert main(["convert", str(heads[name]), str(out)]) == 0
    assert orientation_bytes(out) == orientation_bytes(heads[name])
    assert_same_anatomy(nibabel.load(out), nibabel.load(heads["neuro"]))


@pytest.mark.parametrize("name", ["neuro", "radio"])
def test_a_store_keeps_the_world_frame(heads: dict[str, Path], stores: dict[str, Path], tmp_path: Path,
                                       name: str) -> None:
    store = open_store(str(stores[name]))
    assert store.geometry == open_nifti(heads[name]).geometry
    out = tmp_path / "level0.nii"
    assert main(["decode", str(stores[name]), "-o", str(out)]) == 0
    assert orientation_bytes(out) == orientation_bytes(heads[name])  # level 0: the source's header fields
    assert_same_anatomy(nibabel.load(out), nibabel.load(heads["neuro"]))


@pytest.mark.parametrize("level", [1, 2])
def test_decoded_levels_lie_where_the_voxels_they_cover_do(heads: dict[str, Path], stores: dict[str, Path],
                                                           tmp_path: Path, level: int) -> None:
    decoded = {}
    for name in ("neuro", "radio"):
        out = tmp_path / f"{name}{level}.nii"
        assert main(["decode", str(stores[name]), "--level", str(level), "-o", str(out)]) == 0
        decoded[name] = image = nibabel.load(out)
        source = nibabel.load(heads[name])
        # the centre of level voxel i is the mean of the full-resolution centres it covers
        np.testing.assert_allclose(image.affine, source.affine @ level_matrix(level), atol=1e-5)
        assert image.header["sform_code"] == image.header["qform_code"] == 1
        np.testing.assert_allclose(image.get_qform(), image.affine, atol=1e-5)
    assert_same_anatomy(decoded["radio"], decoded["neuro"])


def test_a_decoded_region_starts_at_its_first_voxel(heads: dict[str, Path], stores: dict[str, Path],
                                                    tmp_path: Path) -> None:
    out = tmp_path / "roi.nii"
    assert main(["decode", str(stores["radio"]), "--roi", "10:30,20:50,5:40", "-o", str(out)]) == 0
    region = nibabel.load(out)
    assert region.shape == (35, 30, 20)  # x, y, z
    assert_same_anatomy(region, nibabel.load(heads["neuro"]))


def test_the_store_records_ngff_style_transforms(heads: dict[str, Path], stores: dict[str, Path]) -> None:
    attrs = json.loads((stores["radio"] / "zarr.json").read_text())["attributes"]["haarvol"]
    source = nibabel.load(heads["radio"])
    assert attrs["geometry"]["frame"] == "RAS"
    listed = attrs["coordinateTransformations"]
    assert [entry["level"] for entry in listed] == [0, 1, 2]
    for entry in listed:
        k = entry["level"]
        level_affine = source.affine @ level_matrix(k)
        scale, translation = entry["coordinateTransformations"]
        assert scale == {"type": "scale", "scale": pytest.approx([2.0**k] * 3)}
        # index axes (z, y, x) run along world +Z, +Y and -X: voxel 0 at (Z, Y, -X) of its centre
        x, y, z = level_affine[:3, 3]
        assert translation == {"type": "translation", "translation": pytest.approx([z, y, -x])}
        np.testing.assert_allclose(np.array(entry["affine"]), level_affine @ np.eye(4)[[2, 1, 0, 3]], atol=1e-9)


def test_a_store_written_before_geometry_reads_as_the_unknown_frame(stores: dict[str, Path],
                                                                    tmp_path: Path, edit_root) -> None:
    import shutil

    old = tmp_path / "old.haar"
    shutil.copytree(stores["radio"], old)
    edit_root(old, lambda attrs: [attrs.pop("geometry"), attrs.pop("coordinateTransformations")], sealed=False)
    store = open_store(str(old))
    assert store.geometry == Geometry.from_spacing(store.spacing)
    out = tmp_path / "old.nii"
    assert main(["decode", str(old), "-o", str(out)]) == 0
    assert np.array_equal(nibabel.load(out).affine, np.diag([1.0, 1.0, 1.0, 1.0]))  # as haarvol always wrote it


def test_a_malformed_store_geometry_names_the_field(stores: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    bad = tmp_path / "bad.haar"
    shutil.copytree(stores["neuro"], bad)
    document = json.loads((bad / "zarr.json").read_text())
    document["attributes"]["haarvol"]["geometry"]["affine"][3] = [0, 0, 1, 1]
    (bad / "zarr.json").write_text(json.dumps(document))
    with pytest.raises(FormatError, match=r"zarr\.json: field geometry\.affine: the last row must be 0 0 0 1"):
        open_store(str(bad))


def test_info_says_the_frame_in_words(heads: dict[str, Path], stores: dict[str, Path],
                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(heads["radio"])]) == 0
    out = capsys.readouterr().out
    assert "frame: RAS (source: NIfTI sform (code 1, scanner))" in out
    assert "axes: LAS: x towards left, y towards anterior, z towards superior" in out
    origin = nibabel.load(heads["radio"]).affine[:3, 3]
    assert f"origin: ({origin[0]:.1f}, {origin[1]:.1f}, {origin[2]:.1f}) mm" in out
    assert "oblique" not in out
    assert main(["info", str(stores["neuro"])]) == 0
    out = capsys.readouterr().out
    assert "axes: RAS: x towards right" in out and "frame: RAS (source: NIfTI sform (code 1, scanner))" in out
    assert main(["info", "--json", str(stores["neuro"])]) == 0
    assert json.loads(capsys.readouterr().out)["geometry"]["axis_codes"] == "RAS"


def test_info_prints_float32_spacing_in_its_own_digits(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = save(np.zeros((4, 5, 6), np.uint8), tmp_path / "s.nii", np.diag([1.914, 0.7, 3.3, 1.0]))
    assert main(["info", str(path)]) == 0
    assert "spacing: (3.3, 0.7, 1.914) mm (dz, dy, dx)" in capsys.readouterr().out


def rotation(angles: tuple[float, float, float]) -> np.ndarray:
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    rz = np.array([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]])
    result: np.ndarray = rz @ ry @ rx
    return result


@pytest.fixture(scope="module")
def oblique(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An oblique head: its sform (code 2) and its qform (code 1) turned by different angles."""
    data = np.random.default_rng(15).integers(0, 1000, size=(10, 12, 14)).astype(np.int16)
    sform, qform = np.eye(4), np.eye(4)
    sform[:3, :3] = rotation((0.3, -0.2, 0.5)) @ np.diag([0.9, 1.1, 2.5])
    sform[:3, 3] = (-80.5, 12.25, 33.0)
    qform[:3, :3] = rotation((0.31, -0.2, 0.49)) @ np.diag([0.9, 1.1, -2.5])
    qform[:3, 3] = (-80.0, 12.0, 33.5)
    return save(data, tmp_path_factory.mktemp("oblique") / "oblique.nii", sform, qform, sform_code=2)


def test_oblique_frames_survive_bit_for_bit_and_are_flagged(oblique: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    source = open_nifti(oblique)
    assert source.geometry.oblique
    assert np.array_equal(source.geometry.nifti_affine(), nibabel.load(oblique).affine)
    converted, store, decoded = tmp_path / "c.nii", tmp_path / "o.haar", tmp_path / "d.nii"
    assert main(["convert", str(oblique), str(converted)]) == 0
    assert main(["encode", str(oblique), str(store), "--levels", "1"]) == 0
    assert main(["decode", str(store), "-o", str(decoded)]) == 0
    for out in (converted, decoded):
        assert orientation_bytes(out) == orientation_bytes(oblique)
        header, original = nibabel.load(out).header, nibabel.load(oblique).header
        assert np.array_equal(header.get_qform(), original.get_qform())
        assert (int(header["sform_code"]), int(header["qform_code"])) == (2, 1)
    capsys.readouterr()
    for path in (oblique, store):
        assert main(["info", str(path)]) == 0
        assert "oblique: the full affine is kept; not axis-aligned" in capsys.readouterr().out
    attrs = json.loads((store / "zarr.json").read_text())["attributes"]["haarvol"]
    assert [t["type"] for t in attrs["coordinateTransformations"][0]["coordinateTransformations"]] == ["scale"]
    level1 = tmp_path / "d1.nii"
    assert main(["decode", str(store), "--level", "1", "-o", str(level1)]) == 0
    image = nibabel.load(level1)
    np.testing.assert_allclose(image.affine, nibabel.load(oblique).affine @ level_matrix(1), atol=1e-5)
    assert int(image.header["sform_code"]) == int(image.header["qform_code"]) == 2  # the code of the sform it came from


def test_a_qform_only_file(tmp_path: Path) -> None:
    data = np.arange(4 * 6 * 8, dtype=np.uint8).reshape(8, 6, 4)
    qform = np.eye(4)
    qform[:3, :3] = rotation((0.0, 0.0, math.pi)) @ np.diag([1.5, 1.5, 3.0])  # LPS
    qform[:3, 3] = (10.0, 20.0, -30.0)
    path = save(data, tmp_path / "q.nii", None, qform, qform_code=2)
    assert int(nibabel.load(path).header["sform_code"]) == 0
    geometry = open_nifti(path).geometry
    assert geometry.source_frame == "NIfTI qform (code 2, aligned)"
    assert np.array_equal(geometry.nifti_affine(), nibabel.load(path).affine)
    assert geometry.axis_codes() == "LPS"
    converted, store, level1 = tmp_path / "c.nii", tmp_path / "q.haar", tmp_path / "q1.nii"
    assert main(["convert", str(path), str(converted)]) == 0
    assert orientation_bytes(converted) == orientation_bytes(path)
    assert main(["encode", str(path), str(store), "--levels", "1"]) == 0
    assert main(["decode", str(store), "--level", "1", "-o", str(level1)]) == 0
    image = nibabel.load(level1)
    np.testing.assert_allclose(image.affine, nibabel.load(path).affine @ level_matrix(1), atol=1e-5)
    assert int(image.header["sform_code"]) == int(image.header["qform_code"]) == 2


def test_a_file_without_codes_is_the_unknown_frame_and_keeps_its_fields(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    path = save(np.zeros((3, 4, 5), np.int16), tmp_path / "none.nii", None, None)
    geometry = open_nifti(path).geometry
    assert geometry.frame == "unknown"
    assert geometry.affine == Geometry.from_spacing((1.0, 1.0, 1.0)).affine
    assert main(["info", str(path)]) == 0
    assert "frame: unknown (source: NIfTI (sform and qform codes 0)): no anatomical orientation" in (
        capsys.readouterr().out)
    converted = tmp_path / "c.nii"
    assert main(["convert", str(path), str(converted)]) == 0
    assert orientation_bytes(converted) == orientation_bytes(path)


def test_frameless_sources_write_the_header_haarvol_always_wrote(tmp_path: Path) -> None:
    data = np.arange(60, dtype=np.uint16).reshape(3, 4, 5)
    np.save(tmp_path / "a.npy", data)
    out = tmp_path / "a.nii"
    assert main(["convert", str(tmp_path / "a.npy"), str(out)]) == 0
    header = nibabel.load(out).header
    assert (int(header["sform_code"]), int(header["qform_code"])) == (1, 0)
    assert np.array_equal(header.get_sform(), np.eye(4))
    for source in (open_source(tmp_path / "a.npy"), open_source("phantom:8")):
        assert geometry_of(source) == Geometry.from_spacing(source.spacing)


def test_hdr_handedness_is_kept_and_read(heads: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "radio.hdr"
    assert main(["convert", str(heads["radio"]), str(out)]) == 0
    assert read_hdr(out).coord_system == "LEFT_HANDED"  # the radiological head's index axes
    geometry = geometry_of(open_source(out))
    assert (geometry.frame, geometry.right_handed) == ("unknown", False)
    assert geometry.source_frame == "hdr (CoordSystem LEFT_HANDED)"
    again = tmp_path / "again.hdr"
    assert main(["convert", str(out), str(again)]) == 0
    assert read_hdr(again).coord_system == "LEFT_HANDED"
    assert geometry_of(open_source(again)) == geometry
    vol = tmp_path / "head.vols"
    assert main(["convert", str(out), str(vol)]) == 0
    assert geometry_of(open_source(vol)) == geometry  # through its .hdr sidecar


def write_scaled(path: Path, stored: np.ndarray, slope: float, inter: float) -> Path:
    """A NIfTI of ``stored`` values (x, y, z order) with the header's scl_slope and scl_inter."""
    save(stored, path, np.eye(4))
    raw = bytearray(path.read_bytes())
    struct.pack_into("<2f", raw, 112, slope, inter)
    path.write_bytes(bytes(raw))
    return path


@pytest.mark.parametrize(
    ("storage", "low", "high", "slope", "inter", "dtype"),
    [
        (np.int16, 0, 4095, 1.0, -1024.0, np.int16),  # CT: Hounsfield units
        (np.uint16, 0, 4095, 1.0, -1024.0, np.int16),
        (np.int16, -32768, 0, 1.0, -1024.0, np.int32),  # the scaled range leaves int16
        (np.uint8, 0, 255, 1.0, -128.0, np.int8),
        (np.uint8, 0, 200, 2.0, 0.0, np.uint16),
        (np.uint8, 0, 255, 1e10, 0.0, np.uint64),
        (np.uint8, 0, 255, -1e10, 5.0, np.int64),
        (np.int16, -100, 100, -1.0, 0.0, np.int8),
        (np.int16, 0, 4095, 0.5, -1024.0, np.float32),
        (np.int16, 0, 4095, 1.0, 0.25, np.float32),
        (np.float32, 0, 1, 2.0, 1.0, np.float32),
        (np.float64, 0, 1, 2.0, 1.0, np.float64),
    ],
)
def test_scaling_is_applied_exactly(tmp_path: Path, storage: type, low: int, high: int, slope: float, inter: float,
                                    dtype: type) -> None:
    rng = np.random.default_rng(int(high))
    stored = (rng.uniform(low, high, size=(5, 6, 7)) if np.dtype(storage).kind == "f"
              else rng.integers(low, high, size=(5, 6, 7), endpoint=True)).astype(storage)
    stored[0, 0, :2] = low, high  # both ends of the range
    path = write_scaled(tmp_path / "ct.nii", stored, slope, inter)
    source = open_nifti(path)
    assert source.dtype == dtype
    data = VolumeProxy(source)[...]
    assert data.dtype == dtype
    expected = nibabel.load(path).get_fdata(dtype=np.float64).transpose()
    if np.dtype(dtype).kind == "f":
        np.testing.assert_array_equal(data, expected.astype(dtype))
    else:  # exact integers, however large: against Python's integers
        exact = np.array([int(v) * int(slope) + int(inter) for v in stored.transpose().reshape(-1)], dtype=object)
        assert data.reshape(-1).tolist() == exact.tolist()
        np.testing.assert_array_equal(data, expected)


@pytest.mark.parametrize("slope", [0.0, float("nan"), float("inf")])
def test_a_zero_or_non_finite_slope_means_no_scaling(tmp_path: Path, slope: float) -> None:
    stored = np.arange(60, dtype=np.int16).reshape(5, 4, 3)
    source = open_nifti(write_scaled(tmp_path / "raw.nii", stored, slope, 7.0))
    assert (source.dtype, source.scl_slope, source.scl_inter) == (np.int16, 1.0, 0.0)
    np.testing.assert_array_equal(VolumeProxy(source)[...], stored.transpose())


def test_a_slope_with_a_non_finite_intercept_is_refused(tmp_path: Path) -> None:
    path = write_scaled(tmp_path / "bad.nii", np.zeros((2, 2, 2), np.int16), 1.0, float("nan"))
    with pytest.raises(FormatError, match=r"bad\.nii: offset 116: scl_inter nan with scl_slope 1\.0"):
        open_nifti(path)


def test_a_scaled_ct_is_stored_and_decoded_in_hounsfield_units(tmp_path: Path) -> None:
    stored = np.random.default_rng(3).integers(0, 4096, size=(6, 7, 8)).astype(np.int16)
    path = write_scaled(tmp_path / "ct.nii", stored, 1.0, -1024.0)
    store, out = tmp_path / "ct.haar", tmp_path / "hu.nii"
    assert main(["encode", str(path), str(store)]) == 0
    assert open_store(str(store)).meta.dtype == np.int16
    assert main(["decode", str(store), "-o", str(out)]) == 0
    image = nibabel.load(out)
    assert image.get_data_dtype() == np.int16
    assert struct.unpack_from("<2f", out.read_bytes(), 112) == (1.0, 0.0)  # values written scaled
    np.testing.assert_array_equal(np.asanyarray(image.dataobj), stored.astype(np.int32) - 1024)


def test_garbage_in_an_unused_field_does_not_reach_the_store(tmp_path: Path) -> None:
    qform = np.diag([2.0, 2.0, 2.0, 1.0])
    path = save(np.zeros((4, 4, 4), np.uint8), tmp_path / "g.nii", None, qform)
    raw = bytearray(path.read_bytes())
    struct.pack_into("<4f", raw, 280, *[float("nan")] * 4)  # srow_x, which sform code 0 leaves unused
    path.write_bytes(bytes(raw))
    geometry = open_nifti(path).geometry
    assert geometry.source_frame == "NIfTI qform (code 1, scanner)" and geometry.nifti is None
    store, out = tmp_path / "g.haar", tmp_path / "out.nii"
    assert main(["encode", str(path), str(store)]) == 0
    assert open_store(str(store)).geometry == geometry
    assert main(["decode", str(store), "-o", str(out)]) == 0
    assert np.array_equal(nibabel.load(out).affine, nibabel.load(path).affine)


@pytest.mark.parametrize("suffix, dropped", [
    (".npy", "cannot hold the spacing (3.0, 2.0, 1.0) (dz, dy, dx) or the RAS world frame (axes LAS"),
    (".vols", "cannot hold the RAS world frame (axes LAS"), (".hdr", "cannot hold the RAS world frame (axes LAS")])
def test_writing_a_format_that_drops_the_frame_warns(tmp_path, suffix: str, dropped: str) -> None:
    """A .npy holds neither spacing nor orientation, VOL and .hdr no orientation: the
    writer says what it leaves out instead of passing the file off as the scan."""
    geometry = Geometry(((0.0, 0.0, -1.0, 10.0), (0.0, 2.0, 0.0, 20.0), (3.0, 0.0, 0.0, 30.0), (0.0, 0.0, 0.0, 1.0)),
                        "RAS", "test")
    with pytest.warns(HaarvolWarning, match=f"a .* file {re.escape(dropped)}"):
        create_writer(tmp_path / f"v{suffix}", (4, 5, 6), np.uint8, spacing=(3.0, 2.0, 1.0), geometry=geometry).abort()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the NIfTI keeps both: no warning
        create_writer(tmp_path / "v.nii", (4, 5, 6), np.uint8, spacing=(3.0, 2.0, 1.0), geometry=geometry).abort()

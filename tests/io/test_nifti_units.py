"""NIfTI lengths in any unit xyzt_units names come into haarvol's world frame in millimetres
(files written by nibabel, an independent implementation), and haarvol's NIfTI says mm."""

from __future__ import annotations

from pathlib import Path

import nibabel
import numpy as np
import pytest

import haarvol
from haarvol.io.sources.nifti import open_nifti
from haarvol.volume.ops import convert

# one head, 1 x 1.5 x 2 mm voxels, voxel 0 at (-90, -126, -72) mm; x flipped (radiological)
MM = np.array([[-1.0, 0.0, 0.0, -90.0], [0.0, 1.5, 0.0, -126.0], [0.0, 0.0, 2.0, -72.0], [0.0, 0.0, 0.0, 1.0]])
PER_MM = {"meter": 0.001, "mm": 1.0, "micron": 1000.0, "unknown": 1.0}   # the unit's length of 1 mm


def _write(path: Path, unit: str, *, sform: bool = True, qform: bool = True) -> np.ndarray:
    """A 4x5x6 (x, y, z) int16 file of MM in ``unit``; returns its data."""
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    affine = MM.copy()
    affine[:3] *= PER_MM[unit]
    image = nibabel.Nifti1Image(data, None)
    image.header.set_sform(affine, code="scanner" if sform else "unknown")
    image.header.set_qform(affine, code="scanner" if qform else "unknown")
    image.header.set_zooms(tuple(abs(float(v)) for v in np.diag(affine)[:3]))
    image.header.set_xyzt_units(unit, "sec")
    nibabel.save(image, path)
    return data


@pytest.mark.parametrize("unit", ["meter", "mm", "micron", "unknown"])
@pytest.mark.parametrize("fields", ["sform", "qform"])
def test_any_unit_reads_in_millimetres(tmp_path: Path, unit: str, fields: str) -> None:
    path = tmp_path / f"{unit}.nii"
    _write(path, unit, sform=fields == "sform", qform=fields == "qform")
    assert nibabel.load(path).header.get_xyzt_units() == (unit, "sec")
    source = open_nifti(path)
    assert source.spacing == (2.0, 1.5, 1.0)                         # (dz, dy, dx), mm
    assert np.array_equal(source.geometry.nifti_affine(), MM), source.geometry.nifti_affine()
    assert source.geometry.source_frame.startswith(f"NIfTI {fields}")


@pytest.mark.parametrize("unit", ["meter", "micron"])
def test_a_file_without_a_frame_reads_its_spacing_in_millimetres(tmp_path: Path, unit: str) -> None:
    path = tmp_path / "plain.nii"
    _write(path, unit, sform=False, qform=False)
    source = open_nifti(path)
    assert source.geometry.frame == "unknown" and source.spacing == (2.0, 1.5, 1.0)


def test_written_nifti_says_mm_and_holds_millimetres(tmp_path: Path) -> None:
    data = _write(tmp_path / "m.nii", "meter")
    out = convert(open_nifti(tmp_path / "m.nii"), tmp_path / "copy.nii")
    written = nibabel.load(out)
    assert written.header.get_xyzt_units()[0] == "mm"
    assert np.array_equal(written.affine, MM) and np.array_equal(written.header.get_sform(), MM)
    assert written.header.get_zooms() == (1.0, 1.5, 2.0)
    assert np.array_equal(np.asarray(written.dataobj), data)


def test_a_store_of_a_file_in_metres_is_in_millimetres(tmp_path: Path) -> None:
    _write(tmp_path / "m.nii", "meter")
    haarvol.encode(tmp_path / "m.nii", tmp_path / "m.zarr", levels=1)
    store = haarvol.open(str(tmp_path / "m.zarr"))
    assert store.spacing == (2.0, 1.5, 1.0) and np.array_equal(store.geometry.nifti_affine(), MM)

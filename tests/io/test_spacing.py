"""Spacing read from a file is three finite numbers > 0.

A negative, NaN or infinite spacing (or a wrong count, or not numbers) is a FormatError
naming the file and the field, what was expected and what was found: never a source whose
spacing the store that ``encode`` writes would then carry (``haarvol.open`` refuses it).
Where a format reads a 0 or a missing value as 1, it still does. A spacing given as an
argument is an InvalidInputError. DICOM and TIFF have theirs in test_dicom.py and
test_stack.py (they build their files with those modules' helpers).
"""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import nibabel
import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError, InvalidInputError
from haarvol.io import open_volume
from haarvol.io.sources.base import checked_spacing
from haarvol.io.sources.hdr import read_hdr
from haarvol.io.sources.nifti import open_nifti
from haarvol.io.sources.slices import MANIFEST, open_slices, write_slices
from haarvol.io.sources.vol import create_vol, open_vol
from haarvol.io.sources.writers import create_writer

SPACING = (2.5, 0.75, 0.5)  # (dz, dy, dx)
EXPECTED = "expected three finite numbers > 0"
BAD = [[1.0, -2.0], [1.0, -2.0, 1.0], [0.0, 1.0, 1.0], [1.0, math.nan, 1.0], [1.0, 1.0, math.inf],
       [1.0, 1.0, 1.0, 1.0]]


@pytest.mark.parametrize("values", BAD + [[1, "2", 1], [1, True, 1], "1 1 1", None])
def test_the_check_names_the_field_and_what_it_found(values: object) -> None:
    with pytest.raises(FormatError) as info:
        checked_spacing(values, "f.x: field s")
    assert str(info.value) == f"f.x: field s: {EXPECTED}, found {values!r}"
    with pytest.raises(InvalidInputError, match="spacing"):
        checked_spacing(values, "spacing", InvalidInputError)


def test_the_check_keeps_the_order_and_makes_floats() -> None:
    found = checked_spacing((3, np.float32(0.5), 1e-300), "x")
    assert found == (3.0, 0.5, 1e-300) and all(type(v) is float for v in found)


# --- a folder of slices ----------------------------------------------------------------


def slices_with_spacing(folder: Path, stored: object) -> Path:
    """A folder of PNG slices whose slices.json says ``stored`` for its spacing."""
    write_slices(folder, np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4), spacing=SPACING)
    manifest = folder / MANIFEST
    fields = json.loads(manifest.read_text())
    fields["spacing"] = stored
    manifest.write_text(json.dumps(fields))  # NaN and Infinity as Python's json writes them
    return manifest


@pytest.mark.parametrize("stored", BAD + [[1, "2", 1], "1 1 1"])
def test_a_slices_manifest_with_a_bad_spacing_is_refused(tmp_path: Path, stored: object) -> None:
    manifest = slices_with_spacing(tmp_path / "s", stored)
    with pytest.raises(FormatError) as info:
        open_slices(tmp_path / "s")
    assert str(info.value) == f"{manifest}: field spacing: {EXPECTED}, found {stored!r}"


def test_encode_refuses_such_a_folder_instead_of_writing_a_store_open_refuses(tmp_path: Path) -> None:
    manifest = slices_with_spacing(tmp_path / "s", [1.0, -2.0])
    with pytest.raises(FormatError, match=f"{MANIFEST}: field spacing: {EXPECTED}"):
        haarvol.encode(tmp_path / "s", tmp_path / "store")
    assert not (tmp_path / "store").exists()
    slices_with_spacing(tmp_path / "s", list(SPACING))  # the same folder, repaired, encodes and opens
    haarvol.encode(tmp_path / "s", tmp_path / "store")
    assert haarvol.open(str(tmp_path / "store")).spacing == SPACING
    assert manifest.is_file()


def test_a_spacing_argument_is_checked_with_a_manifest_and_without(tmp_path: Path) -> None:
    slices_with_spacing(tmp_path / "with", list(SPACING))
    slices_with_spacing(tmp_path / "without", list(SPACING))
    (tmp_path / "without" / MANIFEST).unlink()
    assert open_slices(tmp_path / "with", spacing=(1, 2, 3)).spacing == (1.0, 2.0, 3.0)
    assert open_slices(tmp_path / "without").spacing == (1.0, 1.0, 1.0)
    for name in ("with", "without"):
        with pytest.raises(InvalidInputError, match=rf"{name}: spacing: {EXPECTED}, found \(1, -2, 3\)"):
            open_slices(tmp_path / name, spacing=(1, -2, 3))
    with pytest.raises(InvalidInputError, match=f"spacing: {EXPECTED}"):
        write_slices(tmp_path / "w", np.zeros((2, 3, 4), np.uint8), spacing=(1.0, math.inf, 1.0))
    assert not (tmp_path / "w").exists()


# --- NIfTI pixdim ----------------------------------------------------------------------


def nifti_with_pixdim(path: Path, pixdim: tuple[float, float, float]) -> Path:
    """A small .nii (nibabel's) whose pixdim[1:4] (dx, dy, dz) are then set to ``pixdim``."""
    nibabel.save(nibabel.Nifti1Image(np.zeros((4, 3, 2), np.int16), np.eye(4)), path)
    raw = bytearray(path.read_bytes())
    assert struct.unpack_from("<i", raw, 0)[0] == 348  # little-endian, as struct below writes
    struct.pack_into("<3f", raw, 80, *pixdim)
    path.write_bytes(bytes(raw))
    return path


@pytest.mark.parametrize("pixdim", [(1.0, math.nan, 1.0), (1.0, 1.0, math.inf), (-math.inf, 1.0, 1.0)])
def test_a_nan_or_infinite_pixdim_is_refused(tmp_path: Path, pixdim: tuple[float, float, float]) -> None:
    path = nifti_with_pixdim(tmp_path / "p.nii", pixdim)
    with pytest.raises(FormatError) as info:
        open_nifti(path)
    message = str(info.value)
    assert message.startswith(f"{path}: offset 80: pixdim[1:4]") and EXPECTED in message
    assert "found [" in message


def test_a_negative_pixdim_reads_as_its_size_as_nibabel_does(tmp_path: Path) -> None:
    path = nifti_with_pixdim(tmp_path / "n.nii", (-0.5, 2.0, 3.0))
    assert open_nifti(path).spacing == (3.0, 2.0, 0.5)
    assert tuple(float(v) for v in nibabel.load(path).header.get_zooms()) == (0.5, 2.0, 3.0)


def test_a_zero_pixdim_still_reads_as_one(tmp_path: Path) -> None:
    path = nifti_with_pixdim(tmp_path / "z.nii", (0.25, 0.0, 3.0))
    assert open_nifti(path).spacing == (3.0, 1.0, 0.25)


# --- Mesh Viewer .hdr, and the .hdr beside a VOL file ----------------------------------


@pytest.mark.parametrize("spacing", ["1 -1 1", "1 nan 1", "1 1 inf", "0 1 1", "1 1", "1 1 1 1", "1 x 1"])
def test_a_hdr_spacing_must_be_three_finite_positive_numbers(tmp_path: Path, spacing: str) -> None:
    path = tmp_path / "bad.hdr"
    path.write_text(f"Datafile: a.raw\nResolution: 1 1 1\nSpacing: {spacing}\n")
    with pytest.raises(FormatError) as info:
        read_hdr(path)
    assert str(info.value).startswith(f"{path}: line 3: Spacing: bad value {spacing!r}")


def test_a_vol_sidecar_with_a_bad_spacing_is_refused_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "v.vols"
    with create_vol(path, (2, 3, 4), spacing=SPACING) as writer:
        writer.write_box((0, 0, 0), np.zeros((2, 3, 4), np.uint8))
    assert open_vol(path).spacing == SPACING
    sidecar = path.with_suffix(".hdr")
    sidecar.write_text(sidecar.read_text().replace("Spacing: 0.5 0.75 2.5", "Spacing: 0.5 -0.75 2.5"))
    with pytest.raises(FormatError, match=r"v\.hdr: line \d+: Spacing: bad value '0.5 -0.75 2.5'"):
        open_volume(path)


# --- writers ---------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".nii", ".hdr", ".npy", ".vols", ".tif"])
def test_writers_refuse_a_spacing_no_reader_would_take(tmp_path: Path, suffix: str) -> None:
    for spacing in ([1.0, -1.0, 1.0], [math.nan, 1.0, 1.0], [1.0, 1.0]):
        with pytest.raises(InvalidInputError, match=f"spacing \\(dz, dy, dx\\): {EXPECTED}"):
            create_writer(tmp_path / f"out{suffix}", (2, 3, 4), np.uint8, spacing=spacing)
    assert list(tmp_path.iterdir()) == []

"""``.npy`` holds voxels only: writing one warns once about the spacing and frame it drops
and writes nothing beside it (no sidecar; docs/FORMATS.md, "What a .npy keeps")."""

from __future__ import annotations

import warnings
from pathlib import Path

import nibabel
import numpy as np
import pytest

from haarvol.errors import HaarvolWarning
from haarvol.io.sources.nifti import open_nifti
from haarvol.io.sources.npy import open_npy
from haarvol.volume.ops import convert


def test_a_npy_of_an_oriented_scan_warns_once_and_writes_only_the_voxels(tmp_path: Path) -> None:
    data = np.arange(4 * 5 * 6, dtype=np.int16).reshape(4, 5, 6)
    affine = np.diag([-1.0, 1.5, 2.0, 1.0])
    nibabel.save(nibabel.Nifti1Image(data, affine), tmp_path / "head.nii")
    (tmp_path / "out").mkdir()
    with pytest.warns(HaarvolWarning) as caught:
        out = convert(open_nifti(tmp_path / "head.nii"), tmp_path / "out" / "head.npy")
    messages = [str(w.message) for w in caught if issubclass(w.category, HaarvolWarning)]
    assert len(messages) == 1, messages
    assert "cannot hold the spacing (2.0, 1.5, 1.0) (dz, dy, dx) or the RAS world frame" in messages[0]
    assert "write .nii to keep the frame" in messages[0]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["head.npy"]
    assert np.array_equal(np.load(out), data.transpose())              # (z, y, x)
    back = open_npy(out)
    assert back.spacing == (1.0, 1.0, 1.0)
    back.close()


def test_a_npy_of_a_frameless_unit_volume_is_silent(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", np.zeros((2, 3, 4), np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        convert(open_npy(tmp_path / "a.npy"), tmp_path / "b.npy")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "b.npy"]

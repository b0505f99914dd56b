"""Exports window by default when the source declared its modality; ``--raw`` keeps the values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pydicom
import pytest

import haarvol
from haarvol.cli import main as haarvol_main
from haarvol.errors import InvalidInputError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import read_vdb
from haarvol.io.exports.window import auto_window, window_fraction, windows_by_default
from haarvol.volume.stats import Modality

CT_SERIES = Path(pydicom.__file__).parent / "data" / "test_files" / "dicomdirtests" / "98892001" / "CT5N"


@pytest.fixture(scope="module")
def dicom_ct(tmp_path_factory: pytest.TempPathFactory) -> str:
    store = tmp_path_factory.mktemp("dicom") / "ct.zarr"
    haarvol.encode(CT_SERIES, store, levels=1)
    return str(store)


def test_only_a_declared_modality_windows_by_default() -> None:
    assert windows_by_default(Modality("CT", "from the source: DICOM Modality CT"))
    assert windows_by_default(Modality("MR", "from the source: descrip names T1"))
    assert not windows_by_default(Modality("CT", "values look like Hounsfield units (...)"))
    assert not windows_by_default(Modality("unknown", "from the source: DICOM Modality PT is neither CT nor MR"))
    assert not windows_by_default(None)


def test_a_dicom_ct_vdb_is_windowed_unless_raw(tmp_path: Path, dicom_ct: str) -> None:
    store = haarvol.open(dicom_ct)
    level = store.read(0)
    assert store.meta.modality is not None and store.meta.modality.name == "CT"
    window = auto_window(store.meta.values, store.meta.modality, level)
    report = export(dicom_ct, level=0, vdb=tmp_path / "default", name="ct")
    assert report.levels[0].window == window
    grid = read_vdb(tmp_path / "default" / "ct_0002.vdb")["density"]
    assert np.array_equal(grid.data, window_fraction(level, window))     # air is 0: inactive, not -1024
    assert report.levels[0].vdb.active_voxels == int(np.count_nonzero(window_fraction(level, window)))
    raw = export(dicom_ct, level=0, vdb=tmp_path / "raw", name="ct", raw=True)
    assert raw.levels[0].window is None
    assert np.array_equal(read_vdb(tmp_path / "raw" / "ct_0002.vdb")["density"].data, level.astype(np.float32))
    with pytest.raises(InvalidInputError, match="--raw"):
        export(dicom_ct, level=0, vdb=tmp_path / "both", raw=True, window=(0.0, 1.0))
    with pytest.raises(SystemExit):  # the CLI refuses both flags
        haarvol_main(["export", dicom_ct, "--level", "0", "--vdb", str(tmp_path / "cli"), "--raw", "--window", "auto"])
    assert haarvol_main(["export", dicom_ct, "--level", "0", "--vdb", str(tmp_path / "cli"), "--raw",
                         "--no-progress"]) == 0

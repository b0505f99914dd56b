"""``haarvol render --preset auto`` (the default): the store's recorded modality and values
choose the transfer function; a file's hint and values do where there is no store."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pydicom
import pytest

import haarvol
from haarvol.cli import main

pytestmark = pytest.mark.gpu
CT_SERIES = Path(pydicom.__file__).parent / "data" / "test_files" / "dicomdirtests" / "98892001" / "CT5N"


def _window(printed: str) -> tuple[str, float, float]:
    found = re.search(r"transfer function: (.*), window (\S+) \.\. (\S+)\n", printed)
    assert found, printed
    return found[1], float(found[2]), float(found[3])


def test_auto_on_a_dicom_ct_store_and_its_series_picks_the_ct_window(gl, tmp_path: Path, capsys) -> None:
    store = tmp_path / "ct.zarr"
    haarvol.encode(CT_SERIES, store, levels=1)
    for source in (store, CT_SERIES):
        assert main(["render", str(source), "--size", "16", "-o", str(tmp_path / "a.png")]) == 0
        name, low, high = _window(capsys.readouterr().out)
        assert (low, high) == (-1000.0, 2000.0) and name == "auto: ct (CT: from the source: DICOM Modality CT)"
    assert main(["render", str(store), "--size", "16", "--window", "400", "--center", "40",
                 "-o", str(tmp_path / "w.png")]) == 0
    assert _window(capsys.readouterr().out)[1:] == (-160.0, 240.0)


def test_an_old_store_falls_back_to_the_rendered_data(gl, tmp_path: Path, capsys, edit_root) -> None:
    store = tmp_path / "old.zarr"
    haarvol.encode("phantom:16", store, levels=1)
    recorded = haarvol.open(store).meta.values
    assert recorded is not None
    mr = {"name": "MR", "reason": "test"}
    edit_root(store, lambda attrs: attrs.update(modality=mr))   # recorded: MR over the recorded percentiles
    assert main(["render", str(store), "--size", "16", "-o", str(tmp_path / "mr.png")]) == 0
    assert _window(capsys.readouterr().out) == ("auto: mri (MR: test)", recorded.percentile(0.5),
                                                recorded.percentile(99.5))
    edit_root(store, lambda attrs: [attrs.pop("values"), attrs.pop("modality")], sealed=False)
    assert main(["render", str(store), "--size", "16", "-o", str(tmp_path / "old.png")]) == 0
    name, low, high = _window(capsys.readouterr().out)
    assert name.startswith("auto: ct (CT: values look like Hounsfield units") and (low, high) == (-1000.0, 2000.0)


def test_auto_on_an_mri_file_is_mri_over_its_percentiles(gl, tmp_path: Path, capsys) -> None:
    data = np.random.default_rng(0).integers(0, 256, (12, 12, 12)).astype(np.uint8)
    np.save(tmp_path / "v.npy", data)
    assert main(["render", str(tmp_path / "v.npy"), "--size", "16", "-o", str(tmp_path / "v.png")]) == 0
    name, low, high = _window(capsys.readouterr().out)
    assert name.startswith("auto: mri (unknown: ")
    assert (low, high) == (float(np.percentile(data, 1, method="lower")), float(np.percentile(data, 99.5,
                                                                                             method="lower")))

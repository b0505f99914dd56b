"""``export --window auto``: the ``auto`` transfer preset's window, from the statistics and
modality the encoder recorded, one window for every level and every display output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.cli import main as haarvol_main
from haarvol.errors import InvalidInputError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import read_vdb
from haarvol.io.exports.window import window_fraction
from haarvol.io.sources.slices import MANIFEST
from haarvol.render.transfer import auto_transfer
from haarvol.volume.stats import value_stats


def _store(folder: Path, name: str, data: np.ndarray) -> str:
    np.save(folder / f"{name}.npy", data)
    haarvol.encode(folder / f"{name}.npy", folder / f"{name}.zarr", levels=2)
    return str(folder / f"{name}.zarr")


@pytest.fixture(scope="module")
def ct(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Hounsfield-like int16: mostly air (-1000), a soft-tissue block and some bone."""
    rng = np.random.default_rng(1)
    data = np.full((16, 20, 24), -1000, np.int16)
    data[4:12, 5:15, 6:18] = rng.integers(0, 80, (8, 10, 12))
    data[6:8, 8:10, 9:12] = 1500
    return _store(tmp_path_factory.mktemp("ct"), "ct", data)


@pytest.fixture(scope="module")
def mr(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Positive uint16 intensities with no units."""
    rng = np.random.default_rng(2)
    return _store(tmp_path_factory.mktemp("mr"), "mr", rng.gamma(2.0, 300.0, (16, 20, 24)).astype(np.uint16))


def test_a_ct_store_gets_the_hounsfield_window_on_every_output(tmp_path: Path, ct: str) -> None:
    report = export(ct, all_levels=True, vdb=tmp_path / "vdb", slices=tmp_path / "sl", window="auto")
    store = haarvol.open(ct)
    assert store.meta.modality is not None and store.meta.modality.name == "CT"
    assert [item.window for item in report.levels] == [(-1000.0, 2000.0)] * (store.levels + 1)
    full = report.levels[-1]
    grid = read_vdb(full.vdb.path)["density"]
    assert grid.data.tobytes() == window_fraction(store.read(0), (-1000.0, 2000.0)).tobytes()
    assert json.loads((tmp_path / "sl" / "level0" / MANIFEST).read_text())["metadata"]["window"] == [-1000.0, 2000.0]


def test_an_mr_store_gets_its_recorded_percentiles_for_every_level(tmp_path: Path, mr: str) -> None:
    store = haarvol.open(mr)
    assert store.meta.values is not None
    expected = auto_transfer(store.meta.modality, store.meta.values).window_ends()
    # the recorded statistics are the full-resolution data's: the window is its p0.5/p1 .. p99.5
    full = store.read(0)
    assert expected[1] == float(np.percentile(full, 99.5, method="lower"))
    report = export(mr, all_levels=True, tiff=tmp_path / "mr.tif", window="auto")
    assert {item.window for item in report.levels} == {expected}


def test_a_store_without_statistics_takes_the_window_from_the_first_level_exported(tmp_path: Path, mr: str,
                                                                                  edit_root) -> None:
    import shutil

    old = tmp_path / "old.zarr"
    shutil.copytree(mr, old)
    edit_root(old, lambda attrs: [attrs.pop("values"), attrs.pop("modality")], sealed=False)
    store = haarvol.open(str(old))
    assert store.meta.values is None
    coarsest = store.read(store.levels)
    report = export(str(old), all_levels=True, slices=tmp_path / "sl", window="auto")
    expected = auto_transfer(None, value_stats(coarsest)).window_ends()
    assert {item.window for item in report.levels} == {expected}


def test_the_cli_takes_auto_and_refuses_other_words(tmp_path: Path, ct: str, capsys: pytest.CaptureFixture[str]
                                                    ) -> None:
    assert haarvol_main(["export", ct, "--level", "0", "--slices", str(tmp_path / "png"), "--window", "auto",
                         "--no-progress"]) == 0
    assert "| -1000:2000 |" in capsys.readouterr().out
    with pytest.raises(SystemExit) as refused:  # argparse's own exit for a bad argument
        haarvol_main(["export", ct, "--level", "0", "--slices", str(tmp_path / "x"), "--window", "bone"])
    assert refused.value.code == 2
    assert "expected 2 numbers" in capsys.readouterr().err
    with pytest.raises(InvalidInputError, match="expected LOW:HIGH or auto"):
        export(ct, level=0, slices=tmp_path / "y", window="bone")

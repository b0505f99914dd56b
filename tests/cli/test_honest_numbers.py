"""What the commands print is what happened: a region's error is the region's, a preview is
never called exact, byte counts are the bytes, and warnings where a user should know."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.cli import main
from haarvol.metrics import error_stats, expand
from haarvol.volume.phantom import shepp_logan

ROI = ((5, 30), (3, 21), (8, 33))
ROI_TEXT = "5:30,3:21,8:33"


@pytest.fixture(scope="module")
def ct(tmp_path_factory) -> tuple[Path, np.ndarray]:
    folder = tmp_path_factory.mktemp("honest")
    data = shepp_logan((36, 30, 40), noise_hu=20.0, seed=5)
    np.save(folder / "ct.npy", data)
    assert main(["encode", str(folder / "ct.npy"), str(folder / "ct.zarr"), "--levels", "3"]) == 0
    return folder / "ct.zarr", data


def table(text: str) -> dict[int, tuple[float, float]]:
    """level -> (max abs err, RMSE) from a stream table."""
    rows = re.findall(r"^\| (\d) \| [\dx]+ \| [\d,]+ \| \d+ \| [\d.]+ \| ([\d.e+-]+) \| ([\d.e+-]+) \|", text, re.M)
    return {int(level): (float(m), float(r)) for level, m, r in rows}


def test_stream_with_a_roi_reports_the_regions_error(ct, capsys) -> None:
    store, data = ct
    capsys.readouterr()
    assert main(["stream", str(store), "--roi", ROI_TEXT]) == 0
    out = capsys.readouterr().out
    assert "error: the region's, measured against its exact level 0" in out
    rows = table(out)
    assert sorted(rows) == [0, 1, 2, 3]
    region = data[tuple(slice(a, b) for a, b in ROI)]
    whole = haarvol.open(str(store)).meta.level_info
    for level, (max_abs, rmse) in rows.items():
        # the region at this level, measured here independently of the command
        dec = haarvol.forward(data, 3)
        approx = haarvol.inverse(dec, level)
        grown = expand(approx, data.shape, (1 << level,) * 3)[tuple(slice(a, b) for a, b in ROI)]
        expected = error_stats(region, grown)
        assert max_abs == pytest.approx(expected.max_abs, rel=1e-5), level
        assert rmse == pytest.approx(expected.rmse, rel=1e-5), level
    info = {i.level: i for i in whole}
    assert any(rows[k][0] != pytest.approx(info[k].max_abs, rel=1e-5) for k in (1, 2, 3)), \
        "the region's figures equal the whole volume's: the test cannot tell them apart"


def test_stream_of_the_whole_volume_says_whose_figures_they_are(ct, capsys) -> None:
    store, _ = ct
    capsys.readouterr()
    assert main(["stream", str(store)]) == 0
    assert "error: the whole volume's, from the store's level figures" in capsys.readouterr().out


def test_a_roi_past_the_axis_is_refused_not_clamped(ct, capsys) -> None:
    store, _ = ct
    assert main(["stream", str(store), "--roi", "0:10,0:10,0:41"]) == 2
    assert "x stop 41 is past the axis, whose length is 40" in capsys.readouterr().err


def test_a_decoded_preview_is_not_called_exact(ct, tmp_path, capsys) -> None:
    store, _ = ct
    capsys.readouterr()
    assert main(["decode", str(store), "--level", "1", "-o", str(tmp_path / "p.nii")]) == 0
    out = capsys.readouterr().out
    assert "exact (lossless)" not in out and "a level-1 preview, not the exact data" in out
    assert main(["decode", str(store), "-o", str(tmp_path / "full.nii")]) == 0
    assert "values: exact (lossless)" in capsys.readouterr().out


def test_render_of_a_file_counts_the_files_voxel_bytes(tmp_path, capsys) -> None:
    data = shepp_logan((16, 16, 16))  # int16: its lossless coefficients are wider
    np.save(tmp_path / "v.npy", data)
    capsys.readouterr()
    assert main(["render", str(tmp_path / "v.npy"), "--size", "16x16", "-o", str(tmp_path / "v.png")]) == 0
    assert f"({data.nbytes:,} bytes)" in capsys.readouterr().out


def test_bench_never_replaces_a_file_that_is_not_its_report(tmp_path, capsys) -> None:
    notes = tmp_path / "notes.md"
    notes.write_text("# my notes\n")
    assert main(["bench", "--quick", "--only", "transform", "-o", str(notes)]) == 2
    assert "is not a haarvol benchmark report" in capsys.readouterr().err
    assert notes.read_text() == "# my notes\n"

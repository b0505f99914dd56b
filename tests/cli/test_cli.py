"""The ``haarvol`` command, run as a user runs it (a subprocess of the console script)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

import haarvol
from haarvol.cli import main

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.nii.gz"


def _haarvol(*args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert exe, "the console script 'haarvol' is not installed beside this Python"
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=120)


def test_version_and_help() -> None:
    version = _haarvol("--version")
    assert version.returncode == 0
    assert version.stdout.strip() == f"haarvol {haarvol.__version__}"
    helped = _haarvol("--help")
    assert helped.returncode == 0
    assert "transform" in helped.stdout and "usage: haarvol" in helped.stdout


def test_transform_of_the_real_sample_reports_every_level_and_is_exact() -> None:
    result = _haarvol("transform", str(SAMPLE), "--levels", "4")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert "shape (z, y, x): (181, 217, 181)  dtype: uint8" in out
    rows = re.findall(r"^\| (\d) \| (\d+)x(\d+)x(\d+) \|", out, flags=re.M)
    assert [int(r[0]) for r in rows] == [4, 3, 2, 1, 0]
    assert tuple(int(n) for n in rows[-1][1:]) == (181, 217, 181)
    assert tuple(int(n) for n in rows[0][1:]) == (12, 14, 12)  # ceil(n / 16) per axis
    assert "round trip: exact, bit for bit" in out
    last = [line for line in out.splitlines() if line.startswith("| 0 |")][0]
    assert last.rstrip().endswith("| 0 | 0 | inf |")


def test_level_table_figures_are_consistent(capsys) -> None:
    assert main(["transform", "phantom:24x20x18", "--levels", "2"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|")[1:-1] for line in out.splitlines() if re.match(r"^\| \d \|", line)]
    added = [int(r[2].replace(",", "")) for r in rows]
    cumulative = [int(r[3].replace(",", "")) for r in rows]
    assert cumulative == list(np.cumsum(added))
    p = haarvol.plan((24, 20, 18), 2, np.int16)
    assert added == [p.approx_nbytes(2), p.detail_nbytes(2), p.detail_nbytes(1)]
    rmse = [float(r[8]) for r in rows]
    assert rmse[0] >= rmse[1] >= rmse[2] == 0.0


def test_errors_are_reported_not_raised(tmp_path: Path, capsys) -> None:
    assert main(["transform", str(tmp_path / "missing.nii")]) == 2
    assert "missing.nii: no such file" in capsys.readouterr().err
    bad = tmp_path / "volume.xyz"
    bad.write_bytes(b"x")
    assert main(["transform", str(bad)]) == 2
    assert "unknown volume format" in capsys.readouterr().err
    assert main(["transform", "phantom:8", "--levels", "9"]) == 2
    assert "levels=9 is outside 0..3" in capsys.readouterr().err


def test_average_mode_and_npy_source(tmp_path: Path, capsys) -> None:
    path = tmp_path / "v.npy"
    np.save(path, np.arange(60, dtype=np.uint16).reshape(3, 4, 5))
    assert main(["transform", str(path), "--mode", "average"]) == 0
    assert "round trip (average mode, float64): max abs error 0" in capsys.readouterr().out

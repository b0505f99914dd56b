"""``haarvol export``: the command registered by add_export, run in-process on a
fresh parser (as haarvol.cli wires it) and as a subprocess; bad arguments fail
clearly and before anything is written."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.cli import main as haarvol_main
from haarvol.cli.export import add_export
from haarvol.errors import FormatError, InvalidInputError, LevelError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import read_vdb
from haarvol.io.exports.usd import validate_stage
from haarvol.io.sources.slices import open_slices
from haarvol.stream.requests import parse_roi


def main(argv: list[str]) -> int:
    """``haarvol export ARGV``, in this process."""
    return haarvol_main(["export", *argv])


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="haarvol")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    assert add_export(commands).prog == "haarvol export"
    return parser


def _run(*argv: str) -> int:
    args = _parser().parse_args(["export", *argv])
    return args.run(args)


def test_all_outputs_at_once(tmp_path: Path, phantom, capsys) -> None:
    code = _run(phantom.url, "--all-levels", "--vdb", str(tmp_path / "vdb"), "--usd", str(tmp_path / "ct.usda"),
                "--tiff", str(tmp_path / "ct.tif"), "--slices", str(tmp_path / "sl"), "--slice-format", "tif",
                "--window=-1000:1000", "--tolerance", "0.01")
    assert code == 0
    out = capsys.readouterr().out
    assert "exported" in out and out.count("| ") >= 3 + 2
    assert sorted(p.name for p in (tmp_path / "vdb").iterdir()) == ["ct_0001.vdb", "ct_0002.vdb", "ct_0003.vdb"]
    assert validate_stage(tmp_path / "ct.usda")[0] == []
    store = haarvol.open(phantom.url)
    for k in range(phantom.levels + 1):
        assert (tmp_path / f"ct_level{k}.tif").is_file()
        # --window applies to the slices too: 8 bits of (v + 1000) / 2000, clipped, rounded half up
        eight_bit = (np.clip((store.read(k).astype(np.float32) + 1000) / 2000, 0, 1) * 255 + 0.5).astype(np.uint8)
        assert np.array_equal(open_slices(tmp_path / "sl" / f"level{k}").read_box((0, 0, 0), store.level_shape(k)),
                              eight_bit)
        grid = read_vdb(tmp_path / "vdb" / f"ct_{phantom.levels - k + 1:04d}.vdb")["density"]
        assert grid.metadata["haarvol_window"] == (-1000.0, 1000.0)


def test_one_level_of_a_region(tmp_path: Path, colin, capsys) -> None:
    assert _run(colin.url, "--level", "1", "--roi", "10:100,20:200,30:150", "--usd", str(tmp_path / "r.usd"),
                "--name", "part", "--no-progress") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["part_0003.vdb", "r.usd"]
    grid = read_vdb(tmp_path / "part_0003.vdb")["density"]
    assert grid.lo == (5, 10, 15) and grid.data.shape == (45, 90, 60)
    assert np.array_equal(grid.data, haarvol.open(colin.url).read(1, roi=((10, 100), (20, 200), (30, 150))))
    assert validate_stage(tmp_path / "r.usd")[0] == []
    assert "| 1 | 45x90x60 |" in capsys.readouterr().out


def test_progress_reaches_the_total(tmp_path: Path, colin) -> None:
    calls: list[tuple[int, int]] = []
    export(colin.url, all_levels=True, vdb=tmp_path, usd=tmp_path / "s.usda",
           progress=lambda d, t: calls.append((d, t)))
    done = [d for d, _ in calls]
    assert done == sorted(done) and calls[-1][0] == calls[-1][1] and len(calls) > 10
    assert len({t for _, t in calls[1:]}) == 1   # one total from the first step on


def test_command_line_progress_into_a_log(tmp_path: Path, phantom) -> None:
    """stderr is a pipe here: progress is a line (percent, time), not a redrawn bar."""
    exe = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert exe, "the console script 'haarvol' is not installed beside this Python"
    result = subprocess.run([exe, "export", phantom.url, "--level", "0", "--vdb",
                             str(tmp_path), "--progress"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "export: 100% (" in result.stderr and "\r" not in result.stderr
    assert (tmp_path / "phantom_0003.vdb").is_file()


@pytest.mark.parametrize("argv,message", [
    (["--level", "0"], "nothing to export"),
    (["--level", "9", "--vdb", "{tmp}"], "level 9 is outside 0..2"),
    (["--all-levels", "--usd", "{tmp}/s.txt"], "must be a .usda, .usd or .usdc"),
    (["--all-levels", "--tiff", "{tmp}/s.png"], "ends in .tif or .tiff"),
    (["--level", "0", "--slices", "{tmp}"], "PNG slices cannot hold int16 exactly"),
    (["--level", "0", "--vdb", "{tmp}", "--roi", "100:200,0:5,0:5"], "does not intersect"),
    (["--level", "0", "--vdb", "{tmp}", "--name", "a/b"], "path separator"),
    (["--level", "0", "--usd", "{tmp}/s.usda", "--meters-per-unit", "0"], "must be a positive number"),
    (["--level", "0", "--vdb", "{tmp}", "--tolerance", "-1"], "tolerance must be a finite number >= 0"),
])
def test_bad_arguments_exit_2_with_a_clear_message(tmp_path: Path, phantom, capsys, argv, message) -> None:
    argv = [a.replace("{tmp}", str(tmp_path / "out")) for a in argv]
    assert main([phantom.url, *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("haarvol export: error: ") and message in err, err
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.*"))  # nothing written


@pytest.mark.parametrize("argv,message", [
    (["--level", "0", "--all-levels", "--vdb", "x"], "not allowed with argument"),
    (["--vdb", "x"], "one of the arguments --level --all-levels is required"),
    (["--level", "0", "--vdb", "x", "--roi", "1:2,3"], "expected z0:z1,y0:y1,x0:x1"),
    (["--level", "0", "--vdb", "x", "--window", "3"], "window '3': expected 2 numbers"),
    (["--level", "0", "--vdb", "x", "--slice-axis", "w"], "invalid choice: 'w'"),
])
def test_argparse_refuses_malformed_options(capsys, argv, message) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["store.zarr", *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_a_missing_store_is_named(tmp_path: Path, capsys) -> None:
    assert main([str(tmp_path / "gone.zarr"), "--level", "0", "--vdb", str(tmp_path)]) == 2
    assert "gone.zarr/zarr.json: missing" in capsys.readouterr().err


def test_api_errors() -> None:
    with pytest.raises(InvalidInputError, match="one of level=L or all_levels"):
        export("x", level=0, all_levels=True, vdb="d")
    with pytest.raises(InvalidInputError, match="window"):
        export("x", level=0, vdb="d", window=(1, 0))
    with pytest.raises(FormatError):
        export("/nonexistent/x.zarr", level=0, vdb="d")
    assert parse_roi("0:2,3:4,5:60") == ((0, 2), (3, 4), (5, 60))
    with pytest.raises(InvalidInputError, match="start < stop"):
        parse_roi("2:2,0:1,0:1")
    assert issubclass(LevelError, Exception)

"""``haarvol render``: one level, a contact sheet, presets and argument errors."""

from __future__ import annotations

import re

import numpy as np
import pytest

from haarvol.cli import main

from .conftest import SAMPLE_VOLS

pytestmark = pytest.mark.gpu  # these need a GL context; they skip only when none can be made


def _png(path):
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGB"))


def test_render_one_level_of_a_file(gl, tmp_path, capsys) -> None:
    out = tmp_path / "l1.png"
    assert main(["render", str(SAMPLE_VOLS), "--level", "1", "--size", "48x40", "--planes", "32",
                 "--azimuth", "90", "--elevation", "10", "-o", str(out)]) == 0
    pixels = _png(out)
    assert pixels.shape == (40, 48, 3) and pixels.max() > 100
    assert "level 1 91x109x91" in capsys.readouterr().out


def test_render_all_levels_of_a_store_writes_an_annotated_sheet(gl, colin27_store, tmp_path, capsys) -> None:
    out = tmp_path / "sheet.png"
    assert main(["render", str(colin27_store), "--all-levels", "--method", "stacks2d", "--size", "40x40",
                 "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    rows = re.findall(r"^\| (\d) \| (\d+)x(\d+)x(\d+) \| ([\d,]+) \|", printed, flags=re.M)
    assert [int(r[0]) for r in rows] == [3, 2, 1, 0]
    assert printed.splitlines()[-2].rstrip().endswith("| 0 | 0 | inf | 1.0000 |")
    assert _png(out).shape[1] == 8 + 4 * (40 + 8)


def test_render_the_ct_phantom_with_a_window(gl, tmp_path) -> None:
    out = tmp_path / "ct.png"
    assert main(["render", "phantom:24", "--preset", "ct", "--window", "2000", "--center", "500", "--perspective",
                 "--size", "32", "-o", str(out)]) == 0
    assert _png(out).shape == (32, 32, 3)


@pytest.mark.parametrize("args, message", [
    (["--window", "400"], "--window and --center go together"),
    (["-o", "out.jpg"], "must be a .png"),
    (["--level", "9"], "outside"),
])
def test_argument_errors(gl, tmp_path, capsys, args, message) -> None:
    argv = ["render", "phantom:16", "--size", "16x16", *args]
    if "-o" not in args:
        argv += ["-o", str(tmp_path / "x.png")]
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_a_window_without_a_preset_applies_to_the_automatic_one(gl, tmp_path) -> None:
    """The help says the preset defaults to one chosen per volume: --window/--center
    replace that preset's window (CT for the phantom's negative values)."""
    auto, ct, default = tmp_path / "auto.png", tmp_path / "ct.png", tmp_path / "default.png"
    common = ["phantom:16", "--size", "16x16"]
    assert main(["render", *common, "--window", "400", "--center", "40", "-o", str(auto)]) == 0
    assert main(["render", *common, "--preset", "ct", "--window", "400", "--center", "40", "-o", str(ct)]) == 0
    assert main(["render", *common, "-o", str(default)]) == 0
    assert np.array_equal(_png(auto), _png(ct))
    assert not np.array_equal(_png(auto), _png(default))  # the window did change the picture


def test_level_and_all_levels_exclude_each_other(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["render", "phantom:16", "--level", "1", "--all-levels", "-o", "x.png"])
    assert "not allowed with argument" in capsys.readouterr().err

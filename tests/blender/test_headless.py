"""samples/stream_to_blend.py, run as `python samples/stream_to_blend.py -- ...` (the way
`blender -b --python samples/stream_to_blend.py -- ...` runs it)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from haarvol.scene.sources import inspect_source

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "samples" / "stream_to_blend.py"


def run_script(tmp_path: Path, *arguments: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender-user"), TMPDIR=str(tmp_path))
    return subprocess.run([sys.executable, str(SCRIPT), "--", *arguments], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=300)


def test_a_volume_file_streams_renders_every_level_and_saves(tmp_path: Path, aniso, bpy_case) -> None:
    result = run_script(tmp_path, aniso.source, "--target", "both", "--all-levels", "--preset", "ct",
                        "--render", str(tmp_path / "out" / "level_####.png"), "--save", str(tmp_path / "scene.blend"),
                        "--size", "32", "--samples", "4")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    levels = inspect_source(aniso.source).levels        # the encoder's default for the file
    assert levels >= 1 and f"{levels} levels" in result.stdout
    for target in ("volume", "planes"):
        means = []
        for level in range(levels, -1, -1):
            image = np.asarray(Image.open(tmp_path / "out" / f"level_{level:04d}_{target}.png"), np.float64)
            assert image.shape[:2] == (32, 32)
            means.append(image.mean())
        assert min(means) > 2.0, means                   # something was rendered at every level
        assert "level 0: in the scene" in result.stdout
    assert (tmp_path / "scene.blend").is_file()
    cache = tmp_path / "scene_haarvol_cache"
    assert any((cache / "stores").iterdir())           # the .nii was encoded into the cache beside the .blend
    out = bpy_case("open_blend", blend=str(tmp_path / "scene.blend"))
    targets = sorted(r["target"] for r in out["roots"].values())
    assert targets == ["PLANES", "VOLUME"] and out["camera"]
    for root in out["roots"].values():
        assert root["level"] == 0
        if root["target"] == "VOLUME":
            assert root["grids_loaded"] and all(root["grids_loaded"])
        else:
            assert root["children"] == 3 and root["images_on_disk"] and all(root["images_on_disk"])


def test_a_store_to_one_level_with_one_render(tmp_path: Path, aniso) -> None:
    result = run_script(tmp_path, aniso.url, "--level", "1", "--render", str(tmp_path / "one_##.png"),
                        "--size", "24", "--samples", "2")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert sorted(p.name for p in tmp_path.glob("one_*.png")) == ["one_01.png"]
    assert "level 1: in the scene" in result.stdout and "level 0:" not in result.stdout


def test_a_plane_stack_renders_with_the_plane_targets_samples(tmp_path: Path, aniso, bpy_case) -> None:
    """Without --samples the render takes the samples of the scene's targets, decided once
    the roots are there (the script used to set them before: the volume's 8 for planes)."""
    result = run_script(tmp_path, aniso.url, "--target", "planes", "--level", "1", "--render",
                        str(tmp_path / "planes.png"), "--size", "16")
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    table = bpy_case("render_defaults", store=aniso.url)["table"]
    wanted = table["PLANES"]
    assert table["VOLUME"] != wanted and f"s, {wanted} samples, mean" in result.stdout, result.stdout


@pytest.mark.parametrize("arguments,message", [((), "the following arguments are required"),
                                               (("x", "--level", "1", "--all-levels"), "not allowed with")])
def test_bad_arguments_exit_with_a_message(tmp_path: Path, arguments, message) -> None:
    result = run_script(tmp_path, *arguments)
    assert result.returncode == 2 and message in result.stderr


def test_the_script_defaults_to_512_pixels_as_the_addon_and_says_the_materials_are_emissive(
        tmp_path: Path, bpy_case, aniso) -> None:
    spec = importlib.util.spec_from_file_location("stream_to_blend", SCRIPT)
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    arguments = script.parse(["x"])
    addon = bpy_case("render_defaults", store=aniso.url)
    assert addon["size"] == [512, 512, 100] and addon["lights"] == []
    # samples by target: plane stacks only anti-alias (fewer); a volume root beside them sets the scene's
    assert addon["table"]["PLANES"] < addon["table"]["VOLUME"]
    assert addon["samples"] == {"none": addon["table"]["VOLUME"], "PLANES": addon["table"]["PLANES"],
                                "VOLUME": addon["table"]["VOLUME"]}
    assert (arguments.size, arguments.samples) == (512, None)   # None: the add-on's default for the scene
    result = run_script(tmp_path, "--help")
    assert result.returncode == 0 and "The materials are emissive" in result.stdout
    words = " ".join(result.stdout.split())      # argparse wraps the help text
    assert "(default 512)" in words and "(default: 8 with a volume object, 4 with plane stacks only" in words


def test_a_missing_source_fails_with_its_name(tmp_path: Path) -> None:
    result = run_script(tmp_path, str(tmp_path / "nothing.nii"))
    assert result.returncode == 1
    assert "nothing.nii: no such file" in result.stderr and "Traceback" not in result.stderr


def test_long_work_reports_its_progress_on_stderr(bpy_case, aniso) -> None:
    out = bpy_case("progress_lines", source=aniso.source, _console=True)
    lines = [line for line in out["_stderr"].splitlines() if line.startswith("HaarVol")]
    name = out["name"]
    encoding = [line for line in lines if line.startswith(f"HaarVol {name}: encoding into the cache: ")]
    assert encoding and encoding[-1].split(": ")[2].startswith("100%"), lines
    shown = [int(line.split(": level ")[1].split(" ")[0]) for line in lines if f"HaarVol {name}: level " in line]
    assert shown == list(range(out["levels"], -1, -1)), lines                 # each level as it reaches the scene
    assert any(line.startswith(f"HaarVol {name}: done at level 0 (") for line in lines), lines
    assert lines[-2].startswith("HaarVol render: render started")
    assert lines[-1].startswith("HaarVol render: render done")

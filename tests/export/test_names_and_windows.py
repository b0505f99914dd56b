"""One naming scheme and one window for every output of ``haarvol export`` (issue 15):
each file holds the level its name (or, for a ``.vdb``, its documented frame number) says,
a window reaches every output that shows display values and no output that keeps data
values, and the errors name flags that exist."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
from pxr import Usd

import haarvol
from haarvol.cli import main as haarvol_main
from haarvol.cli.export import add_export
from haarvol.errors import InvalidInputError
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import read_vdb
from haarvol.io.exports.pyvista import to_pyvista
from haarvol.io.sources.slices import MANIFEST, open_slices
from haarvol.io.sources.tiff import open_tiff_stack

# hand-computed display values of the window -1000:1000 (w = (v + 1000) / 2000, 8 bits
# floor(255 w + 0.5)): below and above the window clip, the middle rounds half up
KNOWN = {-2000: (0.0, 0), -1000: (0.0, 0), -500: (0.25, 64), 0: (0.5, 128), 500: (0.75, 191), 1000: (1.0, 255),
         3000: (1.0, 255)}
WINDOW = (-1000.0, 1000.0)


@pytest.fixture(scope="module")
def known(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A 4x5x6 int16 store of the KNOWN values, 1 level."""
    folder = tmp_path_factory.mktemp("known")
    values = np.array(sorted(KNOWN), np.int16)
    data = values[np.arange(4 * 5 * 6) % len(values)].reshape(4, 5, 6)
    np.save(folder / "known.npy", data)
    haarvol.encode(folder / "known.npy", folder / "known.zarr", levels=1)
    return str(folder / "known.zarr")


def _expected(level: np.ndarray, column: int) -> np.ndarray:
    """KNOWN's fraction (column 0) or 8-bit value (column 1) of every voxel."""
    table = {v: KNOWN[v][column] for v in KNOWN}
    return np.vectorize(table.__getitem__)(level).astype(np.float32 if column == 0 else np.uint8)


def _png_slice(path: Path) -> np.ndarray:
    """One PNG read by OpenImageIO alone, as it is stored."""
    image = oiio.ImageInput.open(str(path))
    try:
        return np.asarray(image.read_image(0, 0, 0, -1, image.spec().format)).reshape(
            image.spec().height, image.spec().width)
    finally:
        image.close()


def test_every_output_names_and_holds_its_level(tmp_path: Path, phantom, capsys) -> None:
    assert haarvol_main(["export", phantom.url, "--all-levels", "--vdb", str(tmp_path / "vdb"), "--usd",
                         str(tmp_path / "ct.usda"), "--tiff", str(tmp_path / "ct.tif"), "--slices",
                         str(tmp_path / "sl"), "--slice-format", "tif", "--no-progress"]) == 0
    out = capsys.readouterr().out
    store = haarvol.open(phantom.url)
    rows = {int(r.split("|")[1]): r.split("|")[2:6] for r in out.splitlines() if re.match(r"\| \d+ \|", r)}
    assert sorted(rows) == [0, 1, 2]
    stage = Usd.Stage.Open(str(tmp_path / "ct.usda"))
    asset = stage.GetPrimAtPath("/ct/density")
    lod = stage.GetPrimAtPath("/ct").GetVariantSets().GetVariantSet("lod")
    for k in range(phantom.levels + 1):
        shape = store.level_shape(k)
        frame = phantom.levels - k + 1        # the documented mapping: the coarsest level is frame 1
        vdb, tiff, folder = tmp_path / "vdb" / f"ct_{frame:04d}.vdb", tmp_path / f"ct_level{k}.tif", \
            tmp_path / "sl" / f"level{k}"
        # the table's row of level k names exactly its files and frame
        files, shown_frame, shown_shape = rows[k][1].strip(), rows[k][2].strip(), rows[k][0].strip()
        assert files == f"{vdb}, {tiff}, {folder}" and shown_frame == str(frame)
        assert shown_shape == "x".join(map(str, shape))
        grid = read_vdb(vdb)["density"]
        assert grid.data.shape == shape and grid.metadata["haarvol_level"] == k
        stack = open_tiff_stack(tiff)
        assert stack.shape == shape
        stack.close()
        sliced = open_slices(folder)
        assert sliced.shape == shape and json.loads((folder / MANIFEST).read_text())["metadata"]["level"] == k
        # the stage's variant level<k> and its frame point at that same file
        lod.SetVariantSelection(f"level{k}")
        assert Path(asset.GetAttribute("filePath").Get().resolvedPath) == vdb.resolve()
        lod.SetVariantSelection("progressive")
        assert Path(asset.GetAttribute("filePath").Get(Usd.TimeCode(frame)).resolvedPath) == vdb.resolve()


def test_a_window_reaches_every_display_output(tmp_path: Path, known) -> None:
    report = export(known, level=0, vdb=tmp_path, tiff=tmp_path / "k.tif", slices=tmp_path / "png",
                    window=WINDOW, name="k")
    level = haarvol.open(known).read(0)
    (item,) = report.levels
    assert item.window == WINDOW and item.level == 0
    grid = read_vdb(item.vdb.path)["density"]
    assert grid.data.tobytes() == _expected(level, 0).tobytes()
    stack = open_tiff_stack(tmp_path / "k.tif")
    assert stack.dtype == np.uint8 and np.array_equal(stack.read_box((0, 0, 0), level.shape), _expected(level, 1))
    stack.close()
    for z, path in enumerate(item.slices.files):     # PNG slices: 8-bit pixels, read independently
        assert np.array_equal(_png_slice(path), _expected(level, 1)[z]), path
    assert json.loads((tmp_path / "png" / MANIFEST).read_text())["metadata"]["window"] == list(WINDOW)
    exr = export(known, level=0, slices=tmp_path / "exr", slice_format="exr", window=WINDOW).levels[0]
    back = open_slices(tmp_path / "exr")
    assert back.dtype == np.float32 and exr.window == WINDOW
    assert back.read_box((0, 0, 0), level.shape).tobytes() == _expected(level, 0).tobytes()


def test_without_a_window_every_output_keeps_the_values(tmp_path: Path, known, capsys) -> None:
    assert haarvol_main(["export", known, "--level", "0", "--vdb", str(tmp_path), "--tiff", str(tmp_path / "k.tif"),
                         "--slices", str(tmp_path / "sl"), "--slice-format", "tif", "--no-progress"]) == 0
    assert "| none (values) |" in capsys.readouterr().out
    store = haarvol.open(known)
    level = store.read(0)
    grid = read_vdb(tmp_path / "known_0002.vdb")["density"]
    assert "haarvol_window" not in grid.metadata
    assert grid.data.tobytes() == level.astype(np.float32).tobytes()
    stack = open_tiff_stack(tmp_path / "k.tif")
    assert stack.dtype == np.int16 and stack.read_box((0, 0, 0), level.shape).tobytes() == level.tobytes()
    stack.close()
    assert open_slices(tmp_path / "sl").read_box((0, 0, 0), level.shape).tobytes() == level.tobytes()
    # pyvista keeps data values: it has no window to apply
    (result,) = [r for r in store.refine(store.request(0)) if r.level == 0]
    assert np.asarray(to_pyvista(result).point_data["density"]).tobytes() == level.tobytes()


def test_the_stage_holds_no_values_so_a_window_changes_only_its_grids(tmp_path: Path, known) -> None:
    export(known, level=0, usd=tmp_path / "raw" / "k.usda")
    export(known, level=0, usd=tmp_path / "shown" / "k.usda", window=WINDOW)
    assert (tmp_path / "raw" / "k.usda").read_text() == (tmp_path / "shown" / "k.usda").read_text()
    raw, shown = (read_vdb(tmp_path / d / "k_0002.vdb")["density"] for d in ("raw", "shown"))
    assert raw.data.max() == 3000.0 and shown.data.max() == 1.0


def _options() -> set[str]:
    import argparse

    parser = argparse.ArgumentParser(prog="haarvol")
    return set(add_export(parser.add_subparsers())._option_string_actions)


@pytest.mark.parametrize("argv,message", [
    (["--level", "0", "--slices", "{tmp}"], "PNG slices cannot hold int16 exactly"),
    (["--level", "0", "--slices", "{tmp}", "--slice-format", "exr"], "EXR slices cannot hold int16 exactly"),
])
def test_errors_name_flags_that_exist(tmp_path: Path, known, capsys, argv, message) -> None:
    argv = [a.replace("{tmp}", str(tmp_path / "out")) for a in argv]
    assert haarvol_main(["export", known, *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "--window LOW:HIGH" in err and "--slice-format tif" in err, err
    named = set(re.findall(r"--[a-z][a-z-]*", err))
    assert named and named <= _options(), named - _options()
    assert not (tmp_path / "out").exists()
    # and the flag named does what the message says: the same export with it is written
    assert haarvol_main(["export", known, *argv, "--window=-1000:1000", "--no-progress"]) == 0


def test_a_tiff_that_cannot_hold_the_values_names_the_window(tmp_path: Path) -> None:
    data = np.arange(4 * 5 * 6, dtype=np.int64).reshape(4, 5, 6) - 60
    np.save(tmp_path / "wide.npy", data)
    haarvol.encode(tmp_path / "wide.npy", tmp_path / "wide.zarr", levels=1)
    with pytest.raises(InvalidInputError, match=r"cannot hold this store's int64 levels; give --window LOW:HIGH"):
        export(tmp_path / "wide.zarr", level=0, tiff=tmp_path / "w.tif")
    export(tmp_path / "wide.zarr", level=0, tiff=tmp_path / "w.tif", window=(-64, 64))
    stack = open_tiff_stack(tmp_path / "w.tif")
    assert stack.dtype == np.uint8
    # w = (v + 64) / 128 has 7 bits: 255 w + 0.5 is exact in any float, so float64 is the reference
    assert np.array_equal(stack.read_box((0, 0, 0), data.shape),
                          np.floor((data + 64) / 128 * 255 + 0.5).astype(np.uint8))
    stack.close()

"""One cache per source, shared: every scene that reads a volume file streams from one
store, named by the file's content (real bpy, a process per case)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from haarvol.io.sources.writers import create_writer
from haarvol.scene.sources import cached_store_path, content_key
from haarvol.volume.phantom import shepp_logan


def test_the_content_key_follows_the_bytes_not_the_path(tmp_path: Path) -> None:
    import shutil

    first = tmp_path / "a.npy"
    np.save(first, np.arange(1000, dtype=np.int16))
    (tmp_path / "b").mkdir()
    copy = Path(shutil.copy2(first, tmp_path / "b" / "a.npy"))
    assert content_key(first) == content_key(copy)
    assert cached_store_path(str(first), "c") == cached_store_path(str(copy), "c")
    data = np.arange(1000, dtype=np.int16)
    data[500] = -1
    np.save(copy, data)
    assert content_key(first) != content_key(copy)


def test_two_scenes_in_different_folders_share_one_store(bpy_case, tmp_path: Path) -> None:
    scan = tmp_path / "scan.nii"
    data = shepp_logan((16, 18, 20))
    with create_writer(scan, data.shape, data.dtype) as writer:
        writer.write_box((0, 0, 0), data)
    out = bpy_case("shared_cache", source=str(scan))
    a, b = out["scenes"]
    assert a["store"] == b["store"] and a["stamp"] == b["stamp"]      # encoded once, for both
    assert a["levels_in"] != b["levels_in"]                           # each scene's level files its own
    assert "blender-user" in a["store"]                               # the user's folder, not beside a .blend


def test_superseded_level_files_go_and_a_moved_project_still_refines(bpy_case, aniso) -> None:
    out = bpy_case("project_paths", store=aniso.url)
    files = out["files"]
    assert len(files["preview"]) == 1 and len(files["level 1"]) == 1          # the preview's file went
    assert files["preview"] != files["level 1"]
    # the saved .blend shows level 1: its file stays when level 0 replaces it unsaved
    assert len(files["level 0, unsaved"]) == 2 and set(files["level 1"]) < set(files["level 0, unsaved"])
    assert out["saved"] == {"haarvol_source": "//scan.zarr", "haarvol_store": "//scan.zarr",
                            "haarvol_cache": "//scene_haarvol_cache"}
    assert out["reopened_level"] == 1 and out["reopened_grid"] == [True]
    assert out["refined"] == ["FINISHED"] and out["level_after"] == 0
    assert "/moved/scene_haarvol_cache/levels/" in out["file_after"]
    assert out["max_abs"] == 0.0

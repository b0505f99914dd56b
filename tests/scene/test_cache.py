"""The cache folder without Blender (haarvol.scene.cache): where it is, where it moves
on the first save, and which entries clearing it deletes."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from haarvol.scene.cache import cache_folder, cache_on_save, remove_entries, temporary_cache, unused_entries


def test_the_cache_folder_is_the_chosen_one_else_beside_the_blend_else_temporary(tmp_path: Path) -> None:
    blend = str(tmp_path / "scans" / "head.blend")
    assert cache_folder(blend, str(tmp_path / "mine")) == str(tmp_path / "mine")
    assert cache_folder(blend) == str(tmp_path / "scans" / "head_haarvol_cache")
    assert cache_folder("") == temporary_cache() == os.path.join(tempfile.gettempdir(), "haarvol_cache")


def test_only_the_temporary_cache_moves_on_save(tmp_path: Path) -> None:
    blend = str(tmp_path / "head.blend")
    assert cache_on_save(temporary_cache(), blend) == str(tmp_path / "head_haarvol_cache")
    assert cache_on_save(temporary_cache() + os.sep, blend, str(tmp_path / "mine")) == str(tmp_path / "mine")
    assert cache_on_save(str(tmp_path / "elsewhere"), blend) is None     # a cache the user chose stays
    assert cache_on_save(temporary_cache(), "") is None                  # not saved to a file
    assert cache_on_save("", blend) is None                              # no cache yet


def make_cache(folder: Path) -> dict[str, int]:
    """Level files and an encoded store; the bytes of each entry."""
    (folder / "levels").mkdir(parents=True)
    (folder / "stores" / "a.zarr" / "levels" / "0").mkdir(parents=True)
    sizes = {}
    for name, size in (("v_0001.vdb", 100), ("v_0002.vdb", 50), ("p_L1.exr", 7)):
        (folder / "levels" / name).write_bytes(b"x" * size)
        sizes[str(folder / "levels" / name)] = size
    (folder / "stores" / "a.zarr" / "zarr.json").write_bytes(b"{}")
    (folder / "stores" / "a.zarr" / "levels" / "0" / "c").write_bytes(b"y" * 30)
    sizes[str(folder / "stores" / "a.zarr")] = 32
    (folder / "notes.txt").write_text("not a cache entry")
    return sizes


def test_the_entries_in_use_stay_and_the_others_go(tmp_path: Path) -> None:
    sizes = make_cache(tmp_path)
    in_use = {str(tmp_path / "levels" / "v_0002.vdb"), str(tmp_path / "stores" / "a.zarr")}
    unused = unused_entries(str(tmp_path), in_use)
    assert unused == [str(tmp_path / "levels" / "p_L1.exr"), str(tmp_path / "levels" / "v_0001.vdb")]
    assert remove_entries(unused) == (2, sizes[unused[0]] + sizes[unused[1]])
    assert sorted(p.name for p in (tmp_path / "levels").iterdir()) == ["v_0002.vdb"]
    everything = unused_entries(str(tmp_path), set())
    assert everything == [str(tmp_path / "levels" / "v_0002.vdb"), str(tmp_path / "stores" / "a.zarr")]
    assert remove_entries(everything) == (2, 50 + 32)
    assert not any((tmp_path / "stores").iterdir()) and (tmp_path / "notes.txt").is_file()


def test_a_missing_cache_has_no_entries(tmp_path: Path) -> None:
    assert unused_entries(str(tmp_path / "none"), set()) == []
    assert remove_entries([]) == (0, 0)

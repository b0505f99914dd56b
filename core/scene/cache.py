"""The add-on's cache folder: where it is, where it moves when an unsaved scene is
saved, and which of its entries the open scene no longer uses.

A cache folder holds ``levels/`` (the level files a scene shows: ``.vdb``, ``.exr``) and
``stores/`` (volume files encoded into stores). The add-on says which paths its scene
uses; what to delete is decided here.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Set

PARTS = ("levels", "stores")


def temporary_cache() -> str:
    """The cache of a scene that was never saved: ``haarvol_cache`` in the temporary folder."""
    return os.path.join(tempfile.gettempdir(), "haarvol_cache")


def cache_folder(blend_path: str, chosen: str = "") -> str:
    """The cache folder of a scene saved at ``blend_path`` (empty: unsaved): ``chosen``
    (the preferences' folder) when set, else ``NAME_haarvol_cache`` beside the .blend,
    else the temporary one."""
    if chosen:
        return chosen
    if blend_path:
        stem = os.path.splitext(os.path.basename(blend_path))[0]
        return os.path.join(os.path.dirname(os.path.abspath(blend_path)), f"{stem}_haarvol_cache")
    return temporary_cache()


def cache_on_save(current: str, blend_path: str, chosen: str = "") -> str | None:
    """Where a cache at ``current`` moves when the scene is saved to ``blend_path``: the
    temporary cache of an unsaved scene moves to :func:`cache_folder`; any other stays
    (None)."""
    if not blend_path or not current or os.path.abspath(current) != os.path.abspath(temporary_cache()):
        return None
    return cache_folder(blend_path, chosen)


def unused_entries(folder: str, in_use: Set[str]) -> list[str]:
    """The entries (level files, store folders) of the cache at ``folder`` whose absolute
    paths are not in ``in_use``, in order; none for a folder that does not exist."""
    out = []
    for part in PARTS:
        base = os.path.join(folder, part)
        if not os.path.isdir(base):
            continue
        for name in sorted(os.listdir(base)):
            path = os.path.abspath(os.path.join(base, name))
            if path not in in_use:
                out.append(path)
    return out


def entry_bytes(path: str) -> int:
    """The bytes of a file, or of every file below a folder."""
    if os.path.isdir(path):
        return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)
    return os.path.getsize(path)


def remove_entries(paths: Iterable[str]) -> tuple[int, int]:
    """Delete files and folders; returns (entries, bytes) removed."""
    removed = size = 0
    for path in paths:
        size += entry_bytes(path)
        if os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
        else:
            os.remove(path)
        removed += 1
    return removed, size

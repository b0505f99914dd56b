"""The add-on's cache folder: where it is, where it moves when an unsaved scene is
saved, which of its entries the open scene no longer uses, and how paths are kept
relative to the .blend (Blender's ``//`` prefix) so that a moved project folder still works.

A cache folder holds ``levels/`` (the level files a scene shows: ``.vdb``, ``.exr``) and
``stores/`` (volume files encoded into stores). The add-on says which paths its scene
uses; what to delete is decided here.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Set

from haarvol.errors import InvalidInputError

PARTS = ("levels", "stores")
BLEND_PREFIX = "//"          # Blender's mark of a path relative to the .blend's folder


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


def blend_relative(path: str, blend_path: str) -> str:
    """``path`` as ``//...`` relative to the folder of the .blend at ``blend_path`` when
    it lies below that folder, else absolute (an unsaved scene, another drive, a URL is
    returned as it is)."""
    if not path or "://" in path or path.startswith(BLEND_PREFIX):
        return path
    path = os.path.abspath(path)
    if not blend_path:
        return path
    base = os.path.dirname(os.path.abspath(blend_path))
    try:
        below = os.path.commonpath([base, path]) == base
    except ValueError:  # another drive
        return path
    return BLEND_PREFIX + os.path.relpath(path, base) if below else path


def blend_absolute(path: str, blend_path: str) -> str:
    """The absolute path of ``path`` (``//...``: relative to the .blend at ``blend_path``);
    a URL as it is."""
    if not path or "://" in path:
        return path
    if path.startswith(BLEND_PREFIX):
        if not blend_path:
            raise InvalidInputError(f"{path}: a path relative to the .blend, but the scene was never saved")
        return os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(blend_path)), path[2:]))
    return os.path.abspath(path)


def superseded(shown_before: Set[str], in_use: Set[str], written: Set[str]) -> list[str]:
    """The level files to delete once a level replaced the one before: those shown before
    that no open scene uses now, among the files this process wrote and no saved .blend
    holds (``written``: a file that existed, or a saved scene's, may be another .blend's)."""
    return sorted((set(shown_before) & set(written)) - set(in_use))


def removal_lines(entries: list[tuple[str, int]], shown: int = 8) -> list[str]:
    """What Clear Cache will remove, from (path, bytes) entries, as lines: the total, then
    up to ``shown`` entries (``levels/NAME  size``, largest first), then how many more."""
    total = sum(size for _, size in entries)
    lines = [f"{len(entries)} cache entries, {total / 1e6:.1f} MB"]
    for path, size in sorted(entries, key=lambda e: (-e[1], e[0]))[:shown]:
        part = os.path.basename(os.path.dirname(path))
        lines.append(f"{part}/{os.path.basename(path)}  {size / 1e6:.2f} MB")
    if len(entries) > shown:
        lines.append(f"... and {len(entries) - shown} more")
    return lines

"""The cache folders in Blender: the shared one volume files are encoded into, the one a
scene's level files go to, which files its roots use, deleting superseded level files,
clearing the rest (and saying what first), moving an unsaved scene's cache beside the
.blend on its first save, and keeping the roots' paths relative to the .blend as it is
saved. The decisions are :mod:`haarvol.scene.cache`'s."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any

import bpy

from haarvol.scene.cache import cache_folder, cache_on_save, entry_bytes, remove_entries, superseded, unused_entries

from . import props
from .state import STATE
from .targets.objects import level_dir


def chosen_cache(context: Any = None) -> str:
    """The preferences' cache folder (absolute), or empty."""
    prefs = props.addon_prefs(context)
    chosen = getattr(prefs, "cache_dir", "") if prefs is not None else ""
    return str(bpy.path.abspath(chosen)) if chosen else ""


def shared_cache(context: Any = None) -> str:
    """Where volume files are encoded into stores, shared by every scene (a store is named
    by its source's content, :func:`haarvol.scene.sources.cached_store_path`): the
    preferences' cache folder, else ``haarvol_cache`` in Blender's user data folder."""
    return chosen_cache(context) or str(bpy.utils.user_resource("DATAFILES", path="haarvol_cache", create=True))


def cache_root(context: Any = None) -> str:
    """The cache folder: the preferences' choice, else beside the saved .blend, else the
    temporary folder (an unsaved scene)."""
    return cache_folder(bpy.data.filepath, chosen_cache(context))


def all_roots() -> list[Any]:
    return [o for o in bpy.data.objects if props.is_root(o)]


def folders(context: Any = None) -> set[str]:
    """Every cache folder in use: the current one, the shared one and each root's."""
    roots = {props.get_path(o, "cache") for o in all_roots() if props.get(o, "cache")}
    return {cache_root(context), shared_cache(context)} | roots


def files_in_use() -> set[str]:
    """The files the open scene's roots read: their targets' level files, their local stores."""
    used: set[str] = set()
    for root in all_roots():
        target = props.find_target(root)
        if target is not None:
            used |= target.files_in_use(root)
        store = props.get_path(root, "store")
        if store and "://" not in store:
            used.add(store)
    return used


def remove_superseded(shown_before: set[str]) -> list[str]:
    """A level replaced the one that showed ``shown_before``: delete those of its files
    that this process wrote, no saved .blend holds and no root of the open file uses;
    the paths deleted."""
    gone = superseded(shown_before, files_in_use(), STATE.written)
    for path in gone:
        if os.path.isfile(path):
            os.remove(path)
        STATE.written.discard(path)
    return gone


def to_clear(cache_folders: Iterable[str], keep_in_use: bool = True) -> list[tuple[str, int]]:
    """The level files and encoded stores in ``cache_folders`` that Clear Cache deletes
    (those the open file uses stay, unless ``keep_in_use`` is False), with their bytes."""
    used = files_in_use() if keep_in_use else set()
    return [(path, entry_bytes(path)) for folder in sorted(set(cache_folders)) for path in unused_entries(folder, used)]


def clear(entries: list[tuple[str, int]]) -> tuple[int, int]:
    """Delete what :func:`to_clear` found; returns (entries, bytes) removed."""
    return remove_entries(path for path, _ in entries)


def before_save(blend: str) -> None:
    """A .blend is about to be saved at ``blend``: a root whose cache is the temporary one
    takes a cache beside it (or the preferences' one), each root's target puts the files
    it shows in its levels folder, and the root's paths become relative to ``blend``
    where they lie below its folder."""
    chosen = chosen_cache()
    for root in all_roots():
        try:
            moved = cache_on_save(props.get_path(root, "cache"), blend, chosen)
            if moved is not None:
                props.put(root, "cache", moved)
            target = props.find_target(root)
            if target is not None:
                target.save_files(root, level_dir(root))
        except (OSError, RuntimeError) as exc:
            print(f"HaarVol: could not save the level files of {root.name}: {exc}", file=sys.stderr)
        props.rebase_paths(root, bpy.data.filepath, blend)


def after_save(blend: str) -> None:
    """A .blend was saved at ``blend``: the files it shows belong to it now (never deleted
    as superseded), and the roots' paths are relative to the open file again (``blend``
    differs from it after Save Copy)."""
    for root in all_roots():
        props.rebase_paths(root, blend, bpy.data.filepath)
    STATE.written -= files_in_use()

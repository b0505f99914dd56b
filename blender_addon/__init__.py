"""HaarVol for Blender: open a haarvol store (or any volume file haarvol reads), see a
coarse preview at once and watch it refine level by level, as a volume object or as
stacks of textured planes. See docs/BLENDER.md in the haarvol repository.

Everything that is not a call into Blender lives in :mod:`haarvol.scene` (tested
without Blender); this package is the Blender side: settings (:mod:`.props`), the
panel (:mod:`.panel`), operators (:mod:`.operators`), the timer-driven streaming
(:mod:`.session`) and the two targets (:mod:`.targets`).
"""

from __future__ import annotations

import os
import tempfile

import bpy
from bpy.app.handlers import persistent

from . import operators, panel, props, session
from .targets import children, planes

_MODULES = (props, operators, panel)


def _relocate(root, folder: str) -> None:
    """Copy the level files a root shows into ``folder`` and point the scene at them
    (a scene saved for the first time takes its cache beside the .blend)."""
    import shutil

    levels = os.path.join(folder, "levels")
    os.makedirs(levels, exist_ok=True)
    for obj in children(root, "volume"):
        old = bpy.path.abspath(obj.data.filepath)
        new = os.path.join(levels, os.path.basename(old))
        if os.path.isfile(old) and not os.path.exists(new):
            shutil.copy2(old, new)
        if os.path.exists(new):
            obj.data.filepath = new
    props.put(root, "cache", folder)


@persistent
def _save_pre(filepath="", *_args) -> None:
    target = filepath or bpy.data.filepath
    for root in [o for o in bpy.data.objects if props.is_root(o)]:
        try:
            cache = props.get(root, "cache")
            temporary = os.path.join(tempfile.gettempdir(), "haarvol_cache")
            if target and cache and os.path.abspath(cache) == os.path.abspath(temporary):
                prefs = props.addon_prefs()
                chosen = getattr(prefs, "cache_dir", "") if prefs is not None else ""
                stem = os.path.splitext(os.path.basename(target))[0]
                _relocate(root, bpy.path.abspath(chosen) if chosen else
                          os.path.join(os.path.dirname(os.path.abspath(target)), f"{stem}_haarvol_cache"))
            if props.get(root, "target") == planes.KIND:
                planes.save_images(root)
        except (OSError, RuntimeError) as exc:
            print(f"HaarVol: could not save the level files of {root.name}: {exc}")


@persistent
def _load_pre(*_args) -> None:
    # before the open file's objects are freed: no session may touch them, or an object
    # of the same name in the file being opened, again
    session.clear()


@persistent
def _render_pre(scene, *_args) -> None:
    forward = planes.camera_forward(scene)
    if forward is None:
        return
    for root in [o for o in scene.objects if props.is_root(o)]:
        if props.get(root, "target") == planes.KIND:
            planes.set_facing(root, forward)


_HANDLERS = ((bpy.app.handlers.save_pre, _save_pre), (bpy.app.handlers.load_pre, _load_pre),
             (bpy.app.handlers.render_pre, _render_pre), (bpy.app.handlers.frame_change_pre, _render_pre))


def register() -> None:
    for module in _MODULES:
        module.register()
    for handlers, function in _HANDLERS:
        if function not in handlers:
            handlers.append(function)


def unregister() -> None:
    session.clear()
    for handlers, function in _HANDLERS:
        while function in handlers:
            handlers.remove(function)
    for module in reversed(_MODULES):
        module.unregister()

"""HaarVol for Blender. Takes a haarvol store, URL or volume file (the panel, operators, scripts);
gives it in the scene as child objects of a root, a preview at once refined level by level."""

from __future__ import annotations

from typing import Any

import bpy
from bpy.app.handlers import persistent

from . import cache, follow, operators, panel, props, session, vdb_worker, views
from .renders import RENDERS
from .targets.planes import PlanesTarget
from .targets.registry import REGISTRY
from .targets.volume import VolumeTarget

TARGETS = (VolumeTarget, PlanesTarget)      # the targets the add-on ships, registered while it is enabled
_MODULES = (props, operators, panel, follow)


@persistent
def _save_pre(filepath: str = "", *_args: Any) -> None:
    cache.before_save(filepath or bpy.data.filepath)


@persistent
def _save_post(filepath: str = "", *_args: Any) -> None:
    cache.after_save(filepath or bpy.data.filepath)


@persistent
def _load_pre(*_args: Any) -> None:
    # before the open file's objects are freed: no session may touch them, or an object
    # of the same name in the file being opened, again
    session.clear()


@persistent
def _render_pre(scene: Any, *_args: Any) -> None:
    views.face_camera(scene)


@persistent
def _render_init(*_args: Any) -> None:
    RENDERS.start()


@persistent
def _render_stats(stats: str, *_args: Any) -> None:
    RENDERS.stats(stats)


@persistent
def _render_complete(*_args: Any) -> None:
    RENDERS.end("done")


@persistent
def _render_cancel(*_args: Any) -> None:
    RENDERS.end("cancelled")


_HANDLERS = ((bpy.app.handlers.save_pre, _save_pre), (bpy.app.handlers.save_post, _save_post),
             (bpy.app.handlers.load_pre, _load_pre),
             (bpy.app.handlers.render_pre, _render_pre), (bpy.app.handlers.frame_change_pre, _render_pre),
             (bpy.app.handlers.render_init, _render_init), (bpy.app.handlers.render_stats, _render_stats),
             (bpy.app.handlers.render_complete, _render_complete), (bpy.app.handlers.render_cancel, _render_cancel))


def register() -> None:
    for target in TARGETS:
        if REGISTRY.find(target.kind) is None:
            REGISTRY.register(target)
    for module in _MODULES:
        module.register()
    for handlers, function in _HANDLERS:
        if function not in handlers:
            handlers.append(function)


def unregister() -> None:
    session.clear()
    vdb_worker.stop()
    for handlers, function in _HANDLERS:
        while function in handlers:
            handlers.remove(function)
    for module in reversed(_MODULES):
        module.unregister()
    for target in reversed(TARGETS):
        REGISTRY.unregister(target)

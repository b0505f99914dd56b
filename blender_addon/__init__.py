"""HaarVol for Blender. Takes a haarvol store, URL or volume file (the panel, operators, scripts);
gives it in the scene as child objects of a root, a preview at once refined level by level."""

from __future__ import annotations

from typing import Any

import bpy
from bpy.app.handlers import persistent

from . import cache, follow, operators, panel, props, session, views
from .targets.planes import PlanesTarget
from .targets.registry import REGISTRY
from .targets.volume import VolumeTarget

TARGETS = (VolumeTarget, PlanesTarget)      # the targets the add-on ships, registered while it is enabled
_MODULES = (props, operators, panel, follow)


@persistent
def _save_pre(filepath: str = "", *_args: Any) -> None:
    cache.before_save(filepath or bpy.data.filepath)


@persistent
def _load_pre(*_args: Any) -> None:
    # before the open file's objects are freed: no session may touch them, or an object
    # of the same name in the file being opened, again
    session.clear()


@persistent
def _render_pre(scene: Any, *_args: Any) -> None:
    views.face_camera(scene)


_HANDLERS = ((bpy.app.handlers.save_pre, _save_pre), (bpy.app.handlers.load_pre, _load_pre),
             (bpy.app.handlers.render_pre, _render_pre), (bpy.app.handlers.frame_change_pre, _render_pre))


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
    for handlers, function in _HANDLERS:
        while function in handlers:
            handlers.remove(function)
    for module in reversed(_MODULES):
        module.unregister()
    for target in reversed(TARGETS):
        REGISTRY.unregister(target)

"""Following the view in the UI: a persistent timer lets every root's target react to
the active 3D view (plane stacks face it), and refines roots in automatic mode when
the view comes closer."""

from __future__ import annotations

from typing import Any

import bpy

from haarvol.errors import HaarvolError
from haarvol.scene.levels import GoalKind
from haarvol.scene.views import ViewParams

from . import props, session
from .views import face, view_level, view_params

INTERVAL = 0.25      # seconds between looks at the view


def auto_refine(context: Any, root: Any, view: ViewParams, *, use_timer: bool = True) -> session.Session | None:
    """Start refining ``root`` if ``view`` resolves a finer level than the one shown
    (never coarsening, within the budget); returns the session or None."""
    current = session.get(root.name)
    if current is not None and current.running:
        return None
    if props.get(root, "levels") is None or int(props.get(root, "level", -1)) < 0:
        return None
    if view_level(root, view) >= int(props.get(root, "level")):
        return None
    return session.start(root, session.Goal(GoalKind.AUTO, view=view), budget=props.memory_budget(context),
                         use_timer=use_timer)


def watch_views() -> float:
    """The persistent timer (UI only): each root's target reacts to the active view, and
    roots in automatic mode refine when the view comes closer."""
    context = bpy.context
    try:
        roots = props.roots(context.scene)
        if roots:
            view = view_params(context, False)
            for root in roots:
                face(root, view.forward)
                if props.get(root, "auto"):
                    auto_refine(context, root, view)
    except (HaarvolError, ValueError, AttributeError, ReferenceError):
        pass
    return INTERVAL


def register() -> None:
    if not bpy.app.timers.is_registered(watch_views):
        bpy.app.timers.register(watch_views, first_interval=1.0, persistent=True)


def unregister() -> None:
    if bpy.app.timers.is_registered(watch_views):
        bpy.app.timers.unregister(watch_views)

"""Views in Blender: the 3D view or camera that decides the automatic level and that
targets react to (plane stacks face it). The arithmetic is :mod:`haarvol.scene.views`'s."""

from __future__ import annotations

from typing import Any

import numpy as np

from haarvol.errors import HaarvolError
from haarvol.scene.frames import level_box_xyz
from haarvol.scene.views import ViewParams, level_for_view, view_from_camera, view_from_viewport

from . import props
from .targets.objects import frame_to_world


def _view_3d(context: Any) -> Any:
    """The active 3D view area, else the first one of the context's screen (or of any
    window: a timer runs without a window), else None."""
    area = getattr(context, "area", None)
    if area is not None and area.type == "VIEW_3D":
        return area
    screens = [context.screen] if getattr(context, "screen", None) is not None else []
    wm = getattr(context, "window_manager", None)
    if not screens and wm is not None:
        screens = [w.screen for w in wm.windows if w.screen is not None]
    for screen in screens:
        area = next((a for a in screen.areas if a.type == "VIEW_3D"), None)
        if area is not None:
            return area
    return None


def view_params(context: Any, use_camera: bool) -> ViewParams:
    """The view that decides the automatic level: the active (or first) 3D view, unless
    ``use_camera`` or none is open; then the scene camera and render resolution."""
    area = None if use_camera else _view_3d(context)
    if area is not None:
        space = area.spaces.active
        region = next((r for r in area.regions if r.type == "WINDOW"), None)
        r3d = space.region_3d
        if region is not None and r3d is not None and r3d.view_perspective != "CAMERA":
            return view_from_viewport(r3d.view_matrix, perspective=r3d.is_perspective,
                                      lens_mm=space.lens, view_distance=r3d.view_distance,
                                      width=region.width, height=region.height)
    scene = context.scene
    camera = scene.camera
    if camera is None or camera.type != "CAMERA":
        raise HaarvolError("automatic level: no 3D view is open and the scene has no camera")
    render = scene.render
    return view_from_camera(camera.matrix_world, orthographic=camera.data.type == "ORTHO",
                            angle=camera.data.angle, ortho_scale=camera.data.ortho_scale,
                            resolution_x=render.resolution_x, resolution_y=render.resolution_y,
                            percentage=render.resolution_percentage)


def view_level(root: Any, view: ViewParams) -> int:
    """The level ``view`` resolves for the root's region (no budget)."""
    roi = props.get(root, "roi")
    lo, hi = roi[0::2], roi[1::2]
    low, high = level_box_xyz([b - a for a, b in zip(lo, hi)], props.get(root, "spacing"), 0, lo)
    return level_for_view(view, frame_to_world(root), props.get(root, "spacing"), int(props.get(root, "levels")),
                          low.tolist(), high.tolist())


def camera_forward(scene: Any) -> Any:
    """The scene camera's view direction (world xyz), or None without a camera."""
    camera = scene.camera
    if camera is None:
        return None
    return -np.array(camera.matrix_world)[:3, 2]


def face(root: Any, forward_world: Any) -> None:
    """The root's target reacts to a view looking along ``forward_world``."""
    target = props.find_target(root)
    if target is not None:
        target.face_view(root, forward_world)


def face_camera(scene: Any) -> None:
    """Every root of ``scene`` reacts to the scene camera (before a render)."""
    forward = camera_forward(scene)
    if forward is not None:
        for root in props.roots(scene):
            face(root, forward)


"""Operators: thin. Each checks its input, starts a session (or acts at once) and
reports errors with ``self.report``; the work is in :mod:`.session` and the targets.

``mode``: ``AUTO`` runs through the timer in the UI and waits (runs to the end at once)
in background mode (``blender -b``, the ``bpy`` module); ``WAIT`` and ``TIMER`` force
one or the other. Started from the UI, a small modal operator watches the sessions:
Esc cancels them, and their errors are reported through it.
"""

import os
import shutil

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, StringProperty
from haarvol.errors import HaarvolError
from haarvol.scene.frames import level_box_xyz
from haarvol.scene.sources import inspect_source
from haarvol.scene.views import level_for_view, view_from_camera, view_from_viewport

from . import props, session
from .targets import children, frame_to_world, planes, remove_object, volume

MODES = [("AUTO", "Auto", "The timer in the UI; at once in background mode"),
         ("WAIT", "Wait", "Run to the end before returning"),
         ("TIMER", "Timer", "Return at once; a timer (or the caller, with session.timer_tick) drives the work")]

_info: dict[str, object] = {}


def inspect_cached(source: str, refresh: bool = False, compute: bool = True):
    """The :class:`haarvol.scene.sources.SourceInfo` of a source (or the error text), cached;
    ``compute=False`` (the panel's draw) only looks in the cache: no file or network
    access while Blender draws."""
    source = bpy.path.abspath(source) if source and "://" not in source else source
    if not source:
        return None
    if not compute and source not in _info:
        return "not inspected yet: press Inspect Source"
    if refresh or source not in _info:
        try:
            _info[source] = inspect_source(source)
        except (HaarvolError, OSError, ValueError) as exc:
            _info[source] = str(exc)
    return _info[source]


def _source_path(text: str) -> str:
    text = text.strip()
    if not text:
        raise HaarvolError("no source: choose a store folder, a URL or a volume file")
    if "://" in text or text.startswith("phantom:"):
        return text
    path = bpy.path.abspath(text)
    if not os.path.exists(path):
        raise HaarvolError(f"{path}: no such file or folder")
    return os.path.normpath(path)


def view_params(context, use_camera: bool):
    """The view that decides the automatic level: the active (or first) 3D view, unless
    ``use_camera`` or none is open; then the scene camera and render resolution."""
    if not use_camera:
        area = context.area if getattr(context, "area", None) and context.area.type == "VIEW_3D" else None
        screens = [context.screen] if getattr(context, "screen", None) is not None else []
        wm = getattr(context, "window_manager", None)
        if not screens and wm is not None:      # a timer runs without a window: look through them all
            screens = [w.screen for w in wm.windows if w.screen is not None]
        for screen in screens:
            if area is None:
                area = next((a for a in screen.areas if a.type == "VIEW_3D"), None)
        if area is not None:
            space = area.spaces.active
            region = next((r for r in area.regions if r.type == "WINDOW"), None)
            r3d = space.region_3d
            if region is not None and r3d is not None and r3d.view_perspective != "CAMERA":
                return view_from_viewport(np.array(r3d.view_matrix), perspective=r3d.is_perspective,
                                          lens_mm=space.lens, view_distance=r3d.view_distance,
                                          width=region.width, height=region.height)
    scene = context.scene
    camera = scene.camera
    if camera is None or camera.type != "CAMERA":
        raise HaarvolError("automatic level: no 3D view is open and the scene has no camera")
    render = scene.render
    return view_from_camera(np.array(camera.matrix_world), orthographic=camera.data.type == "ORTHO",
                            angle=camera.data.angle, ortho_scale=camera.data.ortho_scale,
                            resolution_x=render.resolution_x, resolution_y=render.resolution_y,
                            percentage=render.resolution_percentage)


def view_level(root, view) -> int:
    """The level ``view`` resolves for the root's region (no budget)."""
    roi = props.get(root, "roi")
    lo, hi = roi[0::2], roi[1::2]
    low, high = level_box_xyz([b - a for a, b in zip(lo, hi)], props.get(root, "spacing"), 0, lo)
    return level_for_view(view, np.array(frame_to_world(root)), props.get(root, "spacing"),
                          int(props.get(root, "levels")), low, high)


def _budget(context) -> int:
    return int(context.scene.haarvol.memory_budget_mib) * props.MIB


class _Streaming:
    mode: EnumProperty(name="Mode", items=MODES, default="AUTO", options={"SKIP_SAVE"})

    def _wait(self) -> bool:
        return self.mode == "WAIT" or (self.mode == "AUTO" and bpy.app.background)

    def _go(self, context, root, goal: session.Goal, roi_object: str | None = None):
        run = session.start(root, goal, budget=_budget(context), roi_object=roi_object,
                            use_timer=not self._wait())
        if self._wait():
            session.run(run)
            if run.state == "failed":
                self.report({"ERROR"}, run.error)
                return {"CANCELLED"}
            if run.warning:
                self.report({"WARNING"}, run.warning)
            return {"FINISHED"}
        if run.warning:
            self.report({"WARNING"}, run.warning)
        return {"FINISHED"}

    def invoke(self, context, event):
        result = self.execute(context)
        if "FINISHED" in result and not self._wait() and context.window is not None:
            bpy.ops.haarvol.watch("INVOKE_DEFAULT")
        return result


def _root_or_report(op, context):
    root = props.active_root(context)
    if root is None:
        op.report({"ERROR"}, "no HaarVol volume in the scene: Load Preview first")
    return root


class HAARVOL_OT_load_preview(_Streaming, bpy.types.Operator):
    """Open the source and show its coarsest level at once (encoding a volume file into the cache first)"""

    bl_idname = "haarvol.load_preview"
    bl_label = "Load Preview"
    # no UNDO: the streaming goes on changing the scene after the operator returns
    bl_options = {"REGISTER"}

    source: StringProperty(name="Source", default="", options={"SKIP_SAVE"},
                           description="Overrides the panel's source")
    cache_dir: StringProperty(name="Cache folder", default="", subtype="DIR_PATH", options={"SKIP_SAVE"},
                              description="Overrides the cache folder (preferences, beside the .blend, temporary)")
    new_object: BoolProperty(name="New object", default=False, options={"SKIP_SAVE"},
                             description="Load into a new object even if the active one shows this source")

    def execute(self, context):
        settings = context.scene.haarvol
        try:
            source = _source_path(self.source or settings.source)
            root = props.active_root(context)
            if root is None or root[props.ROOT] != source or self.new_object:
                root = bpy.data.objects.new(os.path.basename(source.rstrip("/\\")).split(".")[0] or "HaarVol", None)
                root.empty_display_type = "PLAIN_AXES"
                context.scene.collection.objects.link(root)
                root[props.ROOT] = source
                props.put(root, "level", -1)
                root["haarvol_size"] = float(settings.size)
            if props.get(root, "target") not in (None, settings.target):
                for child in children(root):
                    remove_object(child)
                props.put(root, "level", -1)
            props.put(root, "target", settings.target)
            props.put(root, "stacks", settings.stacks)
            props.put(root, "axis", settings.axis)
            props.put(root, "planes", int(settings.planes))
            props.put(root, "max_axis", int(settings.max_grid_axis))
            if props.get(root, "preset") != settings.preset:
                props.put(root, "preset", settings.preset)
                if "haarvol_window" in root.keys():
                    del root["haarvol_window"]
            props.put(root, "auto", settings.level_mode == "AUTO")
            if self.cache_dir:
                props.put(root, "cache", bpy.path.abspath(self.cache_dir))
            elif not props.get(root, "cache"):
                props.put(root, "cache", props.cache_root(context))
            for obj in context.scene.objects:
                obj.select_set(False)
            root.select_set(True)
            context.view_layer.objects.active = root
            roi_object = settings.roi_object.name if settings.roi_object is not None else None
            return self._go(context, root, session.Goal("preview"), roi_object)
        except (HaarvolError, OSError, ValueError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}


class HAARVOL_OT_refine_one(_Streaming, bpy.types.Operator):
    """Refine the active HaarVol volume by one level"""

    bl_idname = "haarvol.refine_one"
    bl_label = "Refine One Level"

    def execute(self, context):
        root = _root_or_report(self, context)
        if root is None:
            return {"CANCELLED"}
        if int(props.get(root, "level", -1)) == 0:
            self.report({"INFO"}, "already at full resolution")
            return {"FINISHED"}
        return self._go(context, root, session.Goal("one"))


class HAARVOL_OT_refine_to_target(_Streaming, bpy.types.Operator):
    """Refine the active HaarVol volume to the target level, or to what the view resolves in automatic mode"""

    bl_idname = "haarvol.refine_to_target"
    bl_label = "Refine to Target"

    def execute(self, context):
        root = _root_or_report(self, context)
        if root is None:
            return {"CANCELLED"}
        settings = context.scene.haarvol
        try:
            if settings.level_mode == "AUTO":
                props.put(root, "auto", True)
                goal = session.Goal("auto", view=view_params(context, settings.use_camera))
            else:
                props.put(root, "auto", False)
                goal = session.Goal("level", int(settings.target_level))
        except (HaarvolError, ValueError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return self._go(context, root, goal)


class HAARVOL_OT_cancel(bpy.types.Operator):
    """Stop the streaming; the scene keeps the last level loaded"""

    bl_idname = "haarvol.cancel"
    bl_label = "Cancel"

    def execute(self, context):
        count = session.cancel_all()
        self.report({"INFO"}, f"cancelled {count} stream(s)" if count else "nothing was streaming")
        return {"FINISHED"}


class HAARVOL_OT_inspect(bpy.types.Operator):
    """Read the source's header or store metadata again"""

    bl_idname = "haarvol.inspect"
    bl_label = "Inspect Source"

    def execute(self, context):
        info = inspect_cached(context.scene.haarvol.source, refresh=True)
        if isinstance(info, str):
            self.report({"ERROR"}, info)
            return {"CANCELLED"}
        return {"FINISHED"}


class HAARVOL_OT_show_facing(bpy.types.Operator):
    """Show the plane stack that faces the scene camera (or the active view)"""

    bl_idname = "haarvol.show_facing"
    bl_label = "Face the Camera"

    use_camera: BoolProperty(name="Scene camera", default=True)

    def execute(self, context):
        try:
            view = view_params(context, self.use_camera)
        except HaarvolError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        for root in [o for o in context.scene.objects if props.is_root(o)]:
            planes.set_facing(root, view.forward)
        return {"FINISHED"}


def cache_files_in_use() -> set[str]:
    used = set()
    for obj in bpy.data.objects:
        if props.is_root(obj):
            used |= volume.files_in_use(obj) | planes.files_in_use(obj)
            store = props.get(obj, "store")
            if store and "://" not in store:
                used.add(os.path.abspath(store))
    return used


def clear_cache(folder: str, keep_in_use: bool = True) -> tuple[int, int]:
    """Delete level files and encoded stores under ``folder`` (those the open scene uses
    stay, unless ``keep_in_use`` is False); returns (files, bytes) removed."""
    used = cache_files_in_use() if keep_in_use else set()
    removed = size = 0
    for sub in ("levels", "stores"):
        base = os.path.join(folder, sub)
        if not os.path.isdir(base):
            continue
        for name in sorted(os.listdir(base)):
            path = os.path.abspath(os.path.join(base, name))
            if path in used:
                continue
            if os.path.isdir(path):
                size += sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(path) for f in fs)
                shutil.rmtree(path, ignore_errors=True)
            else:
                size += os.path.getsize(path)
                os.remove(path)
            removed += 1
    return removed, size


class HAARVOL_OT_clear_cache(bpy.types.Operator):
    """Delete cached level files and encoded stores that the open scene does not use"""

    bl_idname = "haarvol.clear_cache"
    bl_label = "Clear Cache"

    keep_in_use: BoolProperty(name="Keep files in use", default=True)

    def execute(self, context):
        if session.running():
            self.report({"ERROR"}, "cancel the streaming first")
            return {"CANCELLED"}
        folders = {props.cache_root(context)} | {props.get(o, "cache") for o in bpy.data.objects
                                                  if props.is_root(o) and props.get(o, "cache")}
        removed = size = 0
        try:
            for folder in folders:
                r, s = clear_cache(folder, self.keep_in_use)
                removed, size = removed + r, size + s
        except OSError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"removed {removed} cache entries, {size / 1e6:.1f} MB")
        return {"FINISHED"}


class HAARVOL_OT_watch(bpy.types.Operator):
    """Watch the streaming: Esc cancels it, errors are reported (started by the streaming buttons)"""

    bl_idname = "haarvol.watch"
    bl_label = "Watch HaarVol Streaming"
    bl_options = {"INTERNAL"}

    _timer = None

    def invoke(self, context, event):
        self._watched = [s.root_name for s in session.running()]
        if not self._watched:
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None

    def modal(self, context, event):
        if event.type == "ESC" and event.value == "PRESS":
            count = session.cancel_all()
            self.report({"WARNING"}, f"HaarVol: cancelled {count} stream(s)")
            self._finish(context)
            return {"CANCELLED"}
        if event.type == "TIMER":
            runs = [session.get(name) for name in self._watched]
            if not any(r is not None and r.running for r in runs):
                for r in runs:
                    if r is not None and r.state == "failed":
                        self.report({"ERROR"}, f"HaarVol: {r.error}")
                    elif r is not None and r.warning:
                        self.report({"WARNING"}, f"HaarVol: {r.warning}")
                self._finish(context)
                return {"FINISHED"}
        return {"PASS_THROUGH"}


# --- automatic mode: follow the view --------------------------------------------------


def auto_refine(context, root, view, *, use_timer: bool = True):
    """Start refining ``root`` if ``view`` resolves a finer level than the one shown
    (never coarsening, within the budget); returns the session or None."""
    current = session.get(root.name)
    if current is not None and current.running:
        return None
    if props.get(root, "levels") is None or int(props.get(root, "level", -1)) < 0:
        return None
    if view_level(root, view) >= int(props.get(root, "level")):
        return None
    return session.start(root, session.Goal("auto", view=view), budget=_budget(context), use_timer=use_timer)


def watch_views() -> float:
    """A persistent timer (UI only): plane stacks face the active view, and roots in
    automatic mode refine when the view comes closer."""
    context = bpy.context
    try:
        scene = context.scene
        roots = [o for o in scene.objects if props.is_root(o)] if scene is not None else []
        if roots:
            view = view_params(context, False)
            for root in roots:
                if props.get(root, "target") == planes.KIND:
                    planes.set_facing(root, view.forward)
                if props.get(root, "auto"):
                    auto_refine(context, root, view)
    except (HaarvolError, ValueError, AttributeError, ReferenceError):
        pass
    return 0.25


CLASSES = (HAARVOL_OT_load_preview, HAARVOL_OT_refine_one, HAARVOL_OT_refine_to_target, HAARVOL_OT_cancel,
           HAARVOL_OT_inspect, HAARVOL_OT_show_facing, HAARVOL_OT_clear_cache, HAARVOL_OT_watch)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    if not bpy.app.timers.is_registered(watch_views):
        bpy.app.timers.register(watch_views, first_interval=1.0, persistent=True)


def unregister() -> None:
    if bpy.app.timers.is_registered(watch_views):
        bpy.app.timers.unregister(watch_views)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

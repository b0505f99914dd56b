"""Operators: thin. Each checks its input, starts a session (or acts at once) and
reports errors with ``self.report``; the work is in :mod:`.session`, the targets,
:mod:`.cache` and :mod:`.views`.

``mode``: ``AUTO`` runs through the timer in the UI and waits (runs to the end at once)
in background mode (``blender -b``, the ``bpy`` module); ``WAIT`` and ``TIMER`` force
one or the other. Started from the UI, a small modal operator watches the sessions:
Esc cancels them, and their errors are reported through it.
"""

import enum
import os
from typing import TYPE_CHECKING, Any

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from haarvol.errors import HaarvolError
from haarvol.scene.cache import removal_lines
from haarvol.scene.levels import GoalKind

from . import cache, props, session
from .state import STATE
from .targets.objects import children, remove_object, remove_root
from .targets.registry import target_for
from .views import face, view_params


class RunMode(enum.StrEnum):
    AUTO = "AUTO"
    WAIT = "WAIT"
    TIMER = "TIMER"


MODES = [(RunMode.AUTO.value, "Auto", "The timer in the UI; at once in background mode"),
         (RunMode.WAIT.value, "Wait", "Run to the end before returning"),
         (RunMode.TIMER.value, "Timer", "Return at once; a timer (or the caller, with session.timer_tick) drives "
                                        "the work")]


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


def _error(op: Any, message: str) -> set[str]:
    """Report ``message`` as the operator's error; what the operator returns then."""
    op.report({"ERROR"}, message)
    return {"CANCELLED"}


class _Streaming:
    mode: EnumProperty(name="Mode", items=MODES, default=RunMode.AUTO.value,  # type: ignore[valid-type]
                       options={"SKIP_SAVE"})

    def _wait(self) -> bool:
        return self.mode == RunMode.WAIT or (self.mode == RunMode.AUTO and bpy.app.background)

    def _go(self, context: Any, root: Any, goal: session.Goal, roi_object: str | None = None,
            created: bool = False) -> set[str]:
        run = session.start(root, goal, budget=props.memory_budget(context), roi_object=roi_object,
                            use_timer=not self._wait(), created=created)
        if self._wait():
            session.run(run)
            if run.state is session.SessionState.FAILED:
                return _error(self, run.error)
        if run.warning:
            self.report({"WARNING"}, run.warning)
        return {"FINISHED"}

    def invoke(self, context: Any, event: Any) -> set[str]:
        result: set[str] = self.execute(context)
        if "FINISHED" in result and not self._wait() and context.window is not None:
            bpy.ops.haarvol.watch("INVOKE_DEFAULT")
        return result

    if TYPE_CHECKING:   # from bpy.types.Operator, which the streaming operators derive from too
        def execute(self, context: Any) -> set[str]: ...

        def report(self, kind: set[str], message: str) -> None: ...


def _root_or_report(op: Any, context: Any) -> Any:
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

    source: StringProperty(name="Source", default="", options={"SKIP_SAVE"},  # type: ignore[valid-type]
                           description="Overrides the panel's source")
    cache_dir: StringProperty(  # type: ignore[valid-type]
        name="Cache folder", default="", subtype="DIR_PATH", options={"SKIP_SAVE"},
        description="Overrides the cache folder (preferences, beside the .blend, temporary)")
    new_object: BoolProperty(  # type: ignore[valid-type]
        name="New object", default=False, options={"SKIP_SAVE"},
        description="Load into a new object even if the active one shows this source")

    def execute(self, context: Any) -> set[str]:
        settings = context.scene.haarvol
        created = None
        try:
            source = _source_path(self.source or settings.source)
            target = target_for(settings.target)
            root = props.active_root(context)
            if root is None or props.get_path(root, "source") != source or self.new_object:
                root = bpy.data.objects.new(os.path.basename(source.rstrip("/\\")).split(".")[0] or "HaarVol", None)
                root.empty_display_type = "PLAIN_AXES"
                context.scene.collection.objects.link(root)
                created = root.name
                props.put_path(root, "source", source)
                props.put(root, "level", -1)
                props.put(root, "size", float(settings.size))
            if props.get(root, "target") not in (None, target.kind):
                for child in children(root):
                    remove_object(child)
                props.put(root, "level", -1)
            props.put_settings(root, target, settings)
            props.put(root, "max_axis", int(settings.max_grid_axis))
            if props.get(root, "preset") != settings.preset:
                props.put(root, "preset", settings.preset)
                for key in ("window", "table", "transfer"):  # resolved again from the next level loaded
                    props.drop(root, key)
            props.put(root, "auto", settings.level_mode == props.LevelMode.AUTO)
            if self.cache_dir:
                props.put_path(root, "cache", bpy.path.abspath(self.cache_dir))
                props.put_path(root, "store_cache", bpy.path.abspath(self.cache_dir))
            elif not props.get(root, "cache"):
                props.put_path(root, "cache", cache.cache_root(context))
            for obj in context.scene.objects:
                obj.select_set(False)
            root.select_set(True)
            context.view_layer.objects.active = root
            roi_object = settings.roi_object.name if settings.roi_object is not None else None
            return self._go(context, root, session.Goal(GoalKind.PREVIEW), roi_object, created is not None)
        except (HaarvolError, OSError, ValueError) as exc:
            made = bpy.data.objects.get(created) if created is not None else None
            if made is not None:
                remove_root(made)   # a failed load leaves nothing behind
            return _error(self, str(exc))


class HAARVOL_OT_refine_one(_Streaming, bpy.types.Operator):
    """Refine the active HaarVol volume by one level"""

    bl_idname = "haarvol.refine_one"
    bl_label = "Refine One Level"

    def execute(self, context: Any) -> set[str]:
        root = _root_or_report(self, context)
        if root is None:
            return {"CANCELLED"}
        if int(props.get(root, "level", -1)) == 0:
            self.report({"INFO"}, "already at full resolution")
            return {"FINISHED"}
        return self._go(context, root, session.Goal(GoalKind.ONE))


class HAARVOL_OT_refine_to_target(_Streaming, bpy.types.Operator):
    """Refine the active HaarVol volume to the target level, or to what the view resolves in automatic mode"""

    bl_idname = "haarvol.refine_to_target"
    bl_label = "Refine to Target"

    def execute(self, context: Any) -> set[str]:
        root = _root_or_report(self, context)
        if root is None:
            return {"CANCELLED"}
        settings = context.scene.haarvol
        automatic = settings.level_mode == props.LevelMode.AUTO
        props.put(root, "auto", automatic)
        try:
            if automatic:
                goal = session.Goal(GoalKind.AUTO, view=view_params(context, settings.use_camera))
            else:
                goal = session.Goal(GoalKind.LEVEL, int(settings.target_level))
        except (HaarvolError, ValueError) as exc:
            return _error(self, str(exc))
        return self._go(context, root, goal)


class HAARVOL_OT_cancel(bpy.types.Operator):
    """Stop the streaming; the scene keeps the last level loaded"""

    bl_idname = "haarvol.cancel"
    bl_label = "Cancel"

    def execute(self, context: Any) -> set[str]:
        count = session.cancel_all()
        self.report({"INFO"}, f"cancelled {count} stream(s)" if count else "nothing was streaming")
        return {"FINISHED"}


class HAARVOL_OT_inspect(bpy.types.Operator):
    """Read the source's header or store metadata again"""

    bl_idname = "haarvol.inspect"
    bl_label = "Inspect Source"

    def execute(self, context: Any) -> set[str]:
        info = STATE.inspect(context.scene.haarvol.source, refresh=True)
        if isinstance(info, str):
            return _error(self, info)
        return {"FINISHED"}


class HAARVOL_OT_show_facing(bpy.types.Operator):
    """Turn the HaarVol volumes to the scene camera (or the active view): plane stacks show the stack facing it"""

    bl_idname = "haarvol.show_facing"
    bl_label = "Face the Camera"

    use_camera: BoolProperty(name="Scene camera", default=True)  # type: ignore[valid-type]

    def execute(self, context: Any) -> set[str]:
        try:
            view = view_params(context, self.use_camera)
        except HaarvolError as exc:
            return _error(self, str(exc))
        for root in props.roots(context.scene):
            face(root, view.forward)
        return {"FINISHED"}


class HAARVOL_OT_clear_cache(bpy.types.Operator):
    """Delete cached level files and encoded stores that the open scene does not use (a dialog lists them first)"""

    bl_idname = "haarvol.clear_cache"
    bl_label = "Clear Cache"

    keep_in_use: BoolProperty(name="Keep files in use", default=True)  # type: ignore[valid-type]

    def invoke(self, context: Any, event: Any) -> set[str]:
        self._lines = removal_lines(cache.to_clear(cache.folders(context), self.keep_in_use))
        result: set[str] = context.window_manager.invoke_props_dialog(self, width=480, title="Clear HaarVol Cache",
                                                                      confirm_text="Delete")
        return result

    def draw(self, context: Any) -> None:
        self.layout.prop(self, "keep_in_use")
        column = self.layout.column(align=True)
        for line in getattr(self, "_lines", []):
            column.label(text=line)

    def execute(self, context: Any) -> set[str]:
        if session.running():
            return _error(self, "cancel the streaming first")
        try:
            entries = cache.to_clear(cache.folders(context), self.keep_in_use)
            cache.clear(entries)
        except OSError as exc:
            return _error(self, str(exc))
        self.report({"INFO"}, "removed " + "; ".join(removal_lines(entries)))
        return {"FINISHED"}


class HAARVOL_OT_watch(bpy.types.Operator):
    """Watch the streaming: Esc cancels it, errors are reported (started by the streaming buttons)"""

    bl_idname = "haarvol.watch"
    bl_label = "Watch HaarVol Streaming"
    bl_options = {"INTERNAL"}

    _timer = None

    def invoke(self, context: Any, event: Any) -> set[str]:
        self._watched = [s.root_name for s in session.running()]
        if not self._watched:
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.1, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context: Any) -> None:
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None

    def modal(self, context: Any, event: Any) -> set[str]:
        if event.type == "ESC" and event.value == "PRESS":
            count = session.cancel_all()
            self.report({"WARNING"}, f"HaarVol: cancelled {count} stream(s)")
            self._finish(context)
            return {"CANCELLED"}
        if event.type == "TIMER":
            runs = [r for r in (session.get(name) for name in self._watched) if r is not None]
            if not any(r.running for r in runs):
                for r in runs:
                    if r.state is session.SessionState.FAILED:
                        self.report({"ERROR"}, f"HaarVol: {r.error}")
                    elif r.warning:
                        self.report({"WARNING"}, f"HaarVol: {r.warning}")
                self._finish(context)
                return {"FINISHED"}
        return {"PASS_THROUGH"}


CLASSES = (HAARVOL_OT_load_preview, HAARVOL_OT_refine_one, HAARVOL_OT_refine_to_target, HAARVOL_OT_cancel,
           HAARVOL_OT_inspect, HAARVOL_OT_show_facing, HAARVOL_OT_clear_cache, HAARVOL_OT_watch)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

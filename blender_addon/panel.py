"""The sidebar panel (3D Viewport > Sidebar > HaarVol) and the status-bar progress."""

from __future__ import annotations

from typing import Any

import bpy

from haarvol.scene.limits import BLENDER_MEMORY_LIMIT
from haarvol.scene.sources import SourceInfo

from . import props, session
from .renders import RENDERS
from .state import NOT_INSPECTED, STATE
from .targets.registry import REGISTRY
from .targets.shading import ramp_node


def _progress(layout: Any, run: session.Session) -> None:
    text = run.status()
    if hasattr(layout, "progress"):
        layout.progress(factor=float(run.progress), type="BAR", text=text)
    else:
        layout.label(text=text)


class HAARVOL_PT_main(bpy.types.Panel):
    bl_label = "HaarVol"
    bl_idname = "HAARVOL_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "HaarVol"

    def draw(self, context: Any) -> None:
        layout = self.layout
        settings = context.scene.haarvol
        layout.prop(settings, "source")
        info = STATE.inspect(settings.source, compute=False)
        box = layout.box()
        if info is None:
            box.label(text="Choose a store, a URL or a volume file", icon="INFO")
        elif isinstance(info, str):
            box.label(text=info, icon="INFO" if info == NOT_INSPECTED else "ERROR")
        else:
            assert isinstance(info, SourceInfo)
            for i, line in enumerate(info.lines()):
                box.label(text=line, icon="VOLUME_DATA" if i == 0 else "NONE")
        box.operator("haarvol.inspect", icon="FILE_REFRESH")

        col = layout.column(align=True)
        col.prop(settings, "target")
        target = REGISTRY.find(settings.target)
        if target is not None:
            target.draw_settings(col, settings)
        col.prop(settings, "size")

        col = layout.column(align=True)
        col.prop(settings, "level_mode")
        if settings.level_mode == props.LevelMode.TARGET:
            col.prop(settings, "target_level")
        else:
            col.prop(settings, "use_camera")
        col.prop(settings, "roi_object")
        col.prop(settings, "memory_budget_mib")
        if settings.memory_budget_mib * props.MIB > BLENDER_MEMORY_LIMIT:
            col.label(text="Over 4 GiB: Blender may stop responding outside Cycles", icon="ERROR")
        col.prop(settings, "max_grid_axis")

        layout.prop(settings, "preset")
        # the materials emit the ramp's colour and absorb by its opacity: a lamp changes nothing
        layout.label(text="Emissive: needs no lights, lamps and world light change nothing", icon="LIGHT")
        root = props.active_root(context)
        if root is not None and props.get(root, "transfer"):
            layout.label(text=f"Shown with {props.get(root, 'transfer')}")
        if settings.preset == props.Preset.CUSTOM and root is not None and ramp_node(root) is not None:
            layout.template_color_ramp(ramp_node(root), "color_ramp", expand=True)

        col = layout.column(align=True)
        col.operator("haarvol.load_preview", icon="IMPORT")
        row = col.row(align=True)
        row.operator("haarvol.refine_one", icon="TRIA_DOWN")
        row.operator("haarvol.refine_to_target", icon="TRIA_DOWN_BAR")
        col.operator("haarvol.cancel", icon="CANCEL")

        if root is not None:
            box = layout.box()
            level = int(props.get(root, "level", -1))
            levels = props.get(root, "levels")
            shown = level if level >= 0 else "-"
            box.label(text=f"{root.name}: level {shown} of {levels if levels is not None else '?'}"
                           f" ({props.get(root, 'target', '')})")
            run = session.get(root.name)
            if run is not None:
                _progress(box, run)
                if run.warning:
                    box.label(text=run.warning, icon="INFO")
            error = props.get(root, "error")
            if error:
                box.label(text=str(error), icon="ERROR")
            root_target = props.find_target(root)
            if root_target is not None:
                root_target.draw_root(box, root)
        if RENDERS.status:
            layout.label(text=f"Rendering: {RENDERS.status}", icon="RENDER_STILL")
        layout.operator("haarvol.clear_cache", icon="TRASH")


def draw_status(self: Any, context: Any) -> None:
    """Appended to the status bar: the progress of every stream running."""
    for run in session.running():
        row = self.layout.row()
        row.label(text=f"HaarVol {run.root_name}:")
        _progress(row, run)


CLASSES = (HAARVOL_PT_main,)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.STATUSBAR_HT_header.append(draw_status)


def unregister() -> None:
    bpy.types.STATUSBAR_HT_header.remove(draw_status)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

"""Settings (the panel's, per scene), add-on preferences, and the state a loaded volume
keeps in its root object's custom properties (saved with the .blend)."""

import os
import tempfile

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty
from haarvol.scene.limits import MAX_GRID_AXIS, default_memory_budget

MIB = 1 << 20
ADDON_ID = __package__  # "blender_addon" from a checkout, "bl_ext.<repo>.haarvol" installed

# the root object's custom properties: everything needed to reopen a .blend and go on
ROOT = "haarvol_source"           # marks a root: the path or URL the user opened
KEYS = {
    "store": "haarvol_store",          # the store read (the source, or its encoded copy in the cache)
    "level": "haarvol_level",          # level shown now (-1: none yet)
    "levels": "haarvol_levels",
    "shape": "haarvol_shape",          # (z, y, x) full resolution
    "spacing": "haarvol_spacing",      # (dz, dy, dx)
    "roi": "haarvol_roi",              # (z0, z1, y0, y1, x0, x1) full-resolution voxels
    "preset": "haarvol_preset",        # MRI, CT or CUSTOM
    "window": "haarvol_window",        # (low, high) data values the ramp spans
    "target": "haarvol_target",        # VOLUME or PLANES
    "stacks": "haarvol_stacks",        # THREE or ONE
    "axis": "haarvol_axis",            # Z, Y or X (ONE)
    "planes": "haarvol_planes",        # planes per stack, 0 = one per slice
    "cache": "haarvol_cache",          # the cache folder the level files went to
    "max_axis": "haarvol_max_grid_axis",
    "dtype": "haarvol_dtype",
    "centre": "haarvol_centre",        # frame point (x, y, z) at the root's origin: the volume's centre
    "auto": "haarvol_auto",            # refined in automatic mode: the view decides the level
}

TARGETS = [("VOLUME", "Volume object", "An OpenVDB volume object with a Principled Volume material"),
           ("PLANES", "Plane stack", "Axis-aligned planes textured with the slices (the thesis' 2-D texture stacks)")]
STACKS = [("THREE", "Three stacks", "One stack per axis; the one facing the view is shown"),
          ("ONE", "One axis", "A single stack along one axis")]
AXES = [("Z", "Z", "Planes across z (axial for most scans)"), ("Y", "Y", "Planes across y"), ("X", "X", "Planes across x")]
PRESETS = [("MRI", "MRI", "Window from the data; background clear, tissue warm"),
           ("CT", "CT", "Hounsfield window -1000..2000: air clear, bone white"),
           ("CUSTOM", "Custom ramp", "Edit the colour ramp below (colour, and opacity per voxel in alpha)")]
LEVEL_MODES = [("TARGET", "Target level", "Refine to the level set here"),
               ("AUTO", "Automatic", "The level the view resolves: the active 3D view, or the scene camera "
                                     "for final renders; within the region and the memory budget")]


def is_root(obj) -> bool:
    return obj is not None and ROOT in obj.keys()


def root_of(obj):
    """The root a (child) object belongs to, or None."""
    while obj is not None:
        if is_root(obj):
            return obj
        obj = obj.parent
    return None


def active_root(context):
    root = root_of(getattr(context, "active_object", None))
    if root is not None:
        return root
    scene = getattr(context, "scene", None)
    if scene is not None:
        roots = [o for o in scene.objects if is_root(o)]
        if roots:
            return roots[-1]
    return None


def get(root, key, default=None):
    value = root.get(KEYS[key], default)
    if hasattr(value, "to_list"):
        return value.to_list()
    if hasattr(value, "to_dict"):
        return value.to_dict()
    return value


def put(root, key, value) -> None:
    root[KEYS[key]] = value


def addon_prefs(context=None):
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return getattr(addon, "preferences", None)


def cache_root(context=None) -> str:
    """The cache folder: the preferences' choice, else beside the saved .blend, else the
    temporary folder (an unsaved scene)."""
    prefs = addon_prefs(context)
    chosen = getattr(prefs, "cache_dir", "") if prefs is not None else ""
    if chosen:
        return bpy.path.abspath(chosen)
    if bpy.data.filepath:
        stem = os.path.splitext(os.path.basename(bpy.data.filepath))[0]
        return os.path.join(os.path.dirname(bpy.data.filepath), f"{stem}_haarvol_cache")
    return os.path.join(tempfile.gettempdir(), "haarvol_cache")


def _on_source(self, context) -> None:
    from . import operators

    operators.inspect_cached(self.source, refresh=True)


class HAARVOL_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    cache_dir: StringProperty(
        name="Cache folder", subtype="DIR_PATH", default="",
        description="Where level files and encoded stores go; empty: beside the .blend "
                    "(NAME_haarvol_cache), or the temporary folder while the scene is unsaved")

    def draw(self, context):
        self.layout.prop(self, "cache_dir")


class HAARVOL_Settings(bpy.types.PropertyGroup):
    source: StringProperty(
        name="Source", subtype="FILE_PATH", default="", update=_on_source,
        description="A haarvol store (folder or URL) or any volume file haarvol reads (.vols, .nii, DICOM, "
                    "TIFF, .npy...), encoded once into the cache")
    target: EnumProperty(name="Target", items=TARGETS, default="VOLUME")
    stacks: EnumProperty(name="Stacks", items=STACKS, default="THREE")
    axis: EnumProperty(name="Axis", items=AXES, default="Z")
    planes: IntProperty(name="Planes", default=0, min=0, soft_max=1024,
                        description="Planes per stack; 0: one per slice of the level (at most 512)")
    level_mode: EnumProperty(name="Level", items=LEVEL_MODES, default="TARGET")
    target_level: IntProperty(name="Target level", default=0, min=0, max=31,
                              description="The level Refine to Target stops at (0: full resolution)")
    use_camera: BoolProperty(name="Scene camera", default=False,
                             description="Automatic mode: the scene camera and render resolution (final renders) "
                                         "instead of the active 3D view")
    roi_object: PointerProperty(name="Region", type=bpy.types.Object,
                                description="Load only the part inside this object's bounding box")
    memory_budget_mib: IntProperty(
        name="Memory budget (MiB)", default=max(16, default_memory_budget() // MIB), min=16,
        description="Largest level loaded into the scene: float32 voxels of the grids, or the plane textures. "
                    "The default (an eighth of the RAM, at most 4 GiB) stays inside Blender's limits")
    preset: EnumProperty(name="Transfer function", items=PRESETS, default="MRI")
    size: FloatProperty(name="Size", default=2.0, min=0.0, unit="LENGTH",
                        description="Longest side of the volume in the scene; 0: the spacing's units")
    max_grid_axis: IntProperty(name="Max grid axis", default=MAX_GRID_AXIS, min=8, max=1 << 16,
                               description="Longer level axes are split into bricks that line up exactly")


CLASSES = (HAARVOL_AddonPreferences, HAARVOL_Settings)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.haarvol = PointerProperty(type=HAARVOL_Settings)


def unregister() -> None:
    del bpy.types.Scene.haarvol
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

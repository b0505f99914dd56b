"""Settings (the panel's, per scene), add-on preferences, and the state a loaded volume
keeps in its root object's custom properties (saved with the .blend).

The Target list comes from the target registry, and each registered target's own
settings (:attr:`.targets.base.Target.properties`) are added to the panel's settings
while it is registered.
"""

import enum
from typing import Any

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty

from haarvol.errors import InvalidInputError
from haarvol.scene.cache import blend_absolute, blend_relative
from haarvol.scene.limits import MAX_GRID_AXIS, default_memory_budget

from .state import STATE
from .targets.base import Target, TargetKind
from .targets.registry import REGISTRY

MIB = 1 << 20
ADDON_ID = __package__  # "blender_addon" from a checkout, "bl_ext.<repo>.haarvol" installed

# the root object's custom properties: everything needed to reopen a .blend and go on
ROOT = "haarvol_source"           # marks a root: the path or URL the user opened
KEYS = {
    "source": ROOT,
    "store": "haarvol_store",          # the store read (the source, or its encoded copy in the cache)
    "level": "haarvol_level",          # level shown now (-1: none yet)
    "levels": "haarvol_levels",
    "shape": "haarvol_shape",          # (z, y, x) full resolution
    "spacing": "haarvol_spacing",      # (dz, dy, dx)
    "roi": "haarvol_roi",              # (z0, z1, y0, y1, x0, x1) full-resolution voxels
    "preset": "haarvol_preset",        # a Preset: AUTO, MRI, CT or CUSTOM
    "window": "haarvol_window",        # (low, high) data values the ramp spans
    "table": "haarvol_table",          # the preset ("ct", "mri") whose table the ramp holds (AUTO chooses)
    "transfer": "haarvol_transfer",    # the resolved function's name: what AUTO chose, and why
    "target": "haarvol_target",        # the target's kind (VOLUME, PLANES, or a registered one)
    "cache": "haarvol_cache",          # the cache folder the level files went to
    "store_cache": "haarvol_store_cache",  # a volume file is encoded here (none: the shared cache)
    "max_axis": "haarvol_max_grid_axis",
    "dtype": "haarvol_dtype",
    "centre": "haarvol_centre",        # frame point (x, y, z) at the root's origin: the volume's centre
    "auto": "haarvol_auto",            # refined in automatic mode: the view decides the level
    "size": "haarvol_size",            # longest side in the scene asked for on Load Preview
    "error": "haarvol_error",          # the last stream's error (the panel shows it)
}
SETTING = "haarvol_{}"                 # a target's own setting NAME on the root
# paths saved as ``//...`` where they lie below the .blend's folder: a moved project still works
PATH_KEYS = ("source", "store", "cache", "store_cache")


class LevelMode(enum.StrEnum):
    TARGET = "TARGET"
    AUTO = "AUTO"


class Preset(enum.StrEnum):
    """The Transfer function list (and a root's ``preset``): a preset of
    :mod:`haarvol.render.transfer` by its name in capitals, or the user's own ramp."""

    AUTO = "AUTO"            # the store's recorded modality and values choose (auto_transfer)
    MRI = "MRI"
    CT = "CT"
    CUSTOM = "CUSTOM"        # the ramp as the user edited it, over the MRI preset's window


PRESETS = [(Preset.AUTO.value, "Automatic", "From the modality and values the store recorded: CT's Hounsfield "
                                            "window for CT, MRI over the 0.5th..99.5th percentiles for MR, over the "
                                            "1st..99.5th when unknown"),
           (Preset.MRI.value, "MRI", "Window from the data; background clear, tissue warm"),
           (Preset.CT.value, "CT", "Hounsfield window -1000..2000: air clear, bone white"),
           (Preset.CUSTOM.value, "Custom ramp", "Edit the colour ramp below (colour, and opacity per voxel in alpha)")]
LEVEL_MODES = [(LevelMode.TARGET.value, "Target level", "Refine to the level set here"),
               (LevelMode.AUTO.value, "Automatic", "The level the view resolves: the active 3D view, or the scene "
                                                   "camera for final renders; within the region and the memory budget")]


def is_root(obj: Any) -> bool:
    return obj is not None and ROOT in obj.keys()


def roots(scene: Any) -> list[Any]:
    """The roots in ``scene`` (none without a scene)."""
    return [o for o in scene.objects if is_root(o)] if scene is not None else []


def root_of(obj: Any) -> Any:
    """The root a (child) object belongs to, or None."""
    while obj is not None:
        if is_root(obj):
            return obj
        obj = obj.parent
    return None


def active_root(context: Any) -> Any:
    """The root of the active object, else the scene's last root, else None."""
    root = root_of(getattr(context, "active_object", None))
    if root is not None:
        return root
    found = roots(getattr(context, "scene", None))
    return found[-1] if found else None


def get(root: Any, key: str, default: Any = None) -> Any:
    value = root.get(KEYS[key], default)
    if hasattr(value, "to_list"):
        return value.to_list()
    if hasattr(value, "to_dict"):
        return value.to_dict()
    return value


def put(root: Any, key: str, value: Any) -> None:
    root[KEYS[key]] = value


def drop(root: Any, key: str) -> None:
    if KEYS[key] in root.keys():
        del root[KEYS[key]]


def blend_path(path: str) -> str:
    """``path`` relative to the open .blend (``//...``) when it lies below its folder, else absolute."""
    return blend_relative(path, bpy.data.filepath)


def put_path(root: Any, key: str, path: str) -> None:
    """Store a path (one of ``PATH_KEYS``) as :func:`blend_path` gives it."""
    put(root, key, blend_path(path))


def get_path(root: Any, key: str) -> str:
    """A stored path, absolute (a URL as it is); empty when not set."""
    value = get(root, key)
    return blend_absolute(str(value), bpy.data.filepath) if value else ""


def rebase_paths(root: Any, old_blend: str, new_blend: str) -> None:
    """Make the root's stored paths, relative to ``old_blend``, relative to ``new_blend``
    (the .blend is saved elsewhere)."""
    for key in PATH_KEYS:
        value = get(root, key)
        if value:
            put(root, key, blend_relative(blend_absolute(str(value), old_blend), new_blend))


def preset_of(root: Any) -> Preset:
    """The root's transfer function preset (roots from before presets were stored: MRI)."""
    value = str(get(root, "preset", Preset.MRI))
    try:
        return Preset(value)
    except ValueError:
        raise InvalidInputError(f"{root.name}: {KEYS['preset']} is {value!r}, expected one of "
                                f"{[p.value for p in Preset]}") from None


def setting(root: Any, name: str, default: Any = None) -> Any:
    """A target's own setting ``name`` as Load Preview stored it on the root."""
    return root.get(SETTING.format(name), default)


def put_settings(root: Any, target: Target, settings: Any) -> None:
    """Store the target's settings from the panel on the root (and which target it is)."""
    put(root, "target", target.kind)
    for name in target.properties:
        root[SETTING.format(name)] = getattr(settings, name)


def target_of(root: Any) -> Target:
    """The target showing ``root`` (roots from before targets had a name show a volume)."""
    return REGISTRY.get(str(get(root, "target", TargetKind.VOLUME)))


def find_target(root: Any) -> Target | None:
    """The target showing ``root``, or None when its kind is not registered."""
    return REGISTRY.find(str(get(root, "target", TargetKind.VOLUME)))


def memory_budget(context: Any) -> int:
    """The panel's memory budget in bytes."""
    return int(context.scene.haarvol.memory_budget_mib) * MIB


def addon_prefs(context: Any = None) -> Any:
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_ID)
    return getattr(addon, "preferences", None)


def target_items(self: Any, context: Any) -> list[tuple[str, str, str, int]]:
    """The Target list: the registered targets."""
    return REGISTRY.enum_items()


def _on_source(self: Any, context: Any) -> None:
    STATE.inspect(self.source, refresh=True)


class HAARVOL_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID

    cache_dir: StringProperty(  # type: ignore[valid-type]
        name="Cache folder", subtype="DIR_PATH", default="",
        description="Where level files and encoded stores go; empty: beside the .blend "
                    "(NAME_haarvol_cache), or the temporary folder while the scene is unsaved")

    def draw(self, context: Any) -> None:
        self.layout.prop(self, "cache_dir")


class HAARVOL_Settings(bpy.types.PropertyGroup):
    source: StringProperty(  # type: ignore[valid-type]
        name="Source", subtype="FILE_PATH", default="", update=_on_source,
        description="A haarvol store (folder or URL) or any volume file haarvol reads (.vols, .nii, DICOM, "
                    "TIFF, .npy...), encoded once into the cache")
    target: EnumProperty(name="Target", items=target_items, default=0)  # type: ignore[valid-type]
    level_mode: EnumProperty(name="Level", items=LEVEL_MODES, default=LevelMode.TARGET.value)  # type: ignore[valid-type]
    target_level: IntProperty(  # type: ignore[valid-type]
        name="Target level", default=0, min=0, max=31,
        description="The level Refine to Target stops at (0: full resolution)")
    use_camera: BoolProperty(  # type: ignore[valid-type]
        name="Scene camera", default=False,
        description="Automatic mode: the scene camera and render resolution (final renders) "
                    "instead of the active 3D view")
    roi_object: PointerProperty(  # type: ignore[valid-type]
        name="Region", type=bpy.types.Object, description="Load only the part inside this object's bounding box")
    memory_budget_mib: IntProperty(  # type: ignore[valid-type]
        name="Memory budget (MiB)", default=max(16, default_memory_budget() // MIB), min=16,
        description="Largest level loaded into the scene: float32 voxels of the grids, or the plane textures. "
                    "The default (an eighth of the RAM, at most 4 GiB) stays inside Blender's limits")
    preset: EnumProperty(name="Transfer function", items=PRESETS, default=Preset.AUTO.value)  # type: ignore[valid-type]
    size: FloatProperty(  # type: ignore[valid-type]
        name="Size", default=2.0, min=0.0, unit="LENGTH",
        description="Longest side of the volume in the scene, turned as the patient lies (superior up); "
                    "0: at its world position, 1 mm = 0.001 m")
    max_grid_axis: IntProperty(  # type: ignore[valid-type]
        name="Max grid axis", default=MAX_GRID_AXIS, min=8, max=1 << 16,
        description="Longer level axes are split into bricks that line up exactly")


def _target_settings(targets: list[Target] | None = None) -> None:
    """Make the settings hold exactly the settings of ``targets`` (the registered ones)."""
    own = set(HAARVOL_Settings.__annotations__) | {"rna_type", "name"}
    targets = REGISTRY.targets() if targets is None else targets
    wanted = {name: prop for target in targets for name, prop in target.properties.items()}
    clash = sorted(own & set(wanted))
    if clash:
        raise InvalidInputError(f"target settings {clash}: the panel has settings of these names already")
    present = set(HAARVOL_Settings.bl_rna.properties.keys()) - own
    for name in sorted(present - set(wanted)):
        delattr(HAARVOL_Settings, name)
    for name in sorted(set(wanted) - present):
        setattr(HAARVOL_Settings, name, wanted[name])


CLASSES = (HAARVOL_AddonPreferences, HAARVOL_Settings)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    _target_settings()
    REGISTRY.add_listener(_target_settings)
    bpy.types.Scene.haarvol = PointerProperty(type=HAARVOL_Settings)


def unregister() -> None:
    del bpy.types.Scene.haarvol
    REGISTRY.remove_listener(_target_settings)
    _target_settings([])
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)

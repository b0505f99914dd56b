"""The plane target: the thesis' 2-D texture stacks, one mesh of quads per axis.

Each plane is a quad through the centres of one slice of the level, textured with that
slice; a stack's slices share texture atlases (:func:`haarvol.scene.stacks.atlas_pages`, one
image per page, padded so linear filtering never bleeds), so a level is a few images
updated in place (``pixels.foreach_set``) rather than hundreds. The images hold the raw
values (float, Non-Color); the material applies the transfer function: the colour
ramp's opacity per voxel, corrected for the plane spacing
(``1 - (1 - alpha) ** (step / unit)``), mixes a Transparent BSDF with an Emission of the
ramp's colour: the over operator of the thesis' compositing.

With three stacks (one per axis), the one facing the view most is shown and the others
hidden (:func:`set_facing`, from the active 3D view or the scene camera), as the thesis
switches stacks. Cycles' ``transparent_max_bounces`` is raised to the plane count + 8,
and ``min_transparent_bounces`` with it (else Cycles ends paths through the stack at
random: noise and a darker stack at few samples).

Generated images are not saved with a .blend: before a save their pixels are written
to the cache as OpenEXR (float, exact) under names used once (:func:`save_images`).
"""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty

from haarvol.scene.limits import MAX_PLANES, planes_bytes, transparent_bounces
from haarvol.scene.names import region_key
from haarvol.scene.shading import plane_opacity_exponent
from haarvol.scene.stacks import AtlasPage, StackLayout, atlas_pages, atlas_pixels, facing_axis, stack_layout
from haarvol.stream.refine import HaarStore
from haarvol.stream.requests import LevelResult

from .. import props
from .base import LevelPlan, Target, TargetKind
from .objects import attach, children, frame_to_world, level_dir, remove_object
from .shading import math_node, named_node, new_material, opacity_unit, tf_group, tf_node, transfer_function

PART = "planes"
AXIS_KEY = "haarvol_axis"      # on each stack's object: the axis its planes cross
AXIS_NAMES = {0: "Z", 1: "Y", 2: "X"}
AXIS_OF = {name: axis for axis, name in AXIS_NAMES.items()}


class Stacks(enum.StrEnum):
    """The Stacks setting: which stacks a root shows."""

    THREE = "THREE"          # one per axis, the one facing the view shown
    ONE = "ONE"              # one, across the axis setting


STACKS = [(Stacks.THREE.value, "Three stacks", "One stack per axis; the one facing the view is shown"),
          (Stacks.ONE.value, "One axis", "A single stack along one axis")]
AXES = [(AXIS_NAMES[0], "Z", "Planes across z (axial for most scans)"), (AXIS_NAMES[1], "Y", "Planes across y"),
        (AXIS_NAMES[2], "X", "Planes across x")]


def stack_axes(root: Any) -> tuple[int, ...]:
    """The axes (0 z, 1 y, 2 x) the root's stacks cross."""
    if props.setting(root, "stacks", Stacks.THREE) == Stacks.ONE:
        return (AXIS_OF[str(props.setting(root, "axis", AXIS_NAMES[0]))],)
    return (0, 1, 2)


@dataclass
class StackPending:
    axis: int
    layout: StackLayout
    pages: list[AtlasPage]
    pixels: list[np.ndarray] = field(default_factory=list)


@dataclass
class Pending:
    level: int
    stacks: list[StackPending] = field(default_factory=list)


def material(root: Any, tf: Any, axis: int, page: int, image: Any, exponent: float) -> Any:
    name = f"HaarVol Planes.{root.name}.{AXIS_NAMES[axis]}.p{page:02d}"
    group = tf_group(root, tf)
    mat = bpy.data.materials.get(name)
    if mat is None or mat.node_tree is None or "Exponent" not in mat.node_tree.nodes:
        mat = new_material(name)
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        out = nodes.new("ShaderNodeOutputMaterial")
        out.location = (900, 0)
        tex = named_node(nodes, "ShaderNodeTexImage", "Slices", (-700, 0))
        tex.interpolation = "Linear"
        tex.extension = "EXTEND"
        split = nodes.new("ShaderNodeSeparateColor")
        split.location = (-450, 0)
        transfer = tf_node(nodes, group, (-250, 0))
        exponent_node = named_node(nodes, "ShaderNodeValue", "Exponent", (-50, -250))
        clear = math_node(nodes, "SUBTRACT", 1.0, location=(0, -50))          # 1 - alpha
        power = math_node(nodes, "POWER", location=(200, -50))                # (1 - alpha) ** (step / unit)
        opacity = math_node(nodes, "SUBTRACT", 1.0, location=(400, -50))      # the plane's opacity
        opacity.name = opacity.label = "Plane opacity"
        transparent = nodes.new("ShaderNodeBsdfTransparent")
        transparent.location = (400, 150)
        emission = nodes.new("ShaderNodeEmission")
        emission.inputs["Strength"].default_value = 1.0
        emission.location = (400, 300)
        mix = nodes.new("ShaderNodeMixShader")
        mix.location = (650, 100)
        links.new(tex.outputs["Color"], split.inputs["Color"])
        links.new(split.outputs["Red"], transfer.inputs["Value"])
        links.new(transfer.outputs["Alpha"], clear.inputs[1])
        links.new(clear.outputs[0], power.inputs[0])
        links.new(exponent_node.outputs[0], power.inputs[1])
        links.new(power.outputs[0], opacity.inputs[1])
        links.new(opacity.outputs[0], mix.inputs["Fac"])
        links.new(transparent.outputs[0], mix.inputs[1])
        links.new(transfer.outputs["Color"], emission.inputs["Color"])
        links.new(emission.outputs[0], mix.inputs[2])
        links.new(mix.outputs[0], out.inputs["Surface"])
        if hasattr(mat, "surface_render_method"):
            mat.surface_render_method = "DITHERED"   # EEVEE: order-independent, right for a stack
        mat.use_backface_culling = False
    mat.node_tree.nodes["Slices"].image = image
    mat.node_tree.nodes["Exponent"].outputs[0].default_value = exponent
    return mat


def plane_count(root: Any, n: int) -> int | None:
    """Planes per stack across ``n`` slices: the root's setting, else one per slice (at most
    :data:`MAX_PLANES`); None: every slice."""
    wanted = int(props.setting(root, "planes", 0) or 0)
    if wanted <= 0:
        return None if n <= MAX_PLANES else MAX_PLANES
    return wanted


def plan(root: Any, store: HaarStore, result: LevelResult) -> LevelPlan:
    """The atlas pixels of each stack (numpy), then one commit per stack and the level's bookkeeping."""
    tf = transfer_function(root, result.data, store.meta)
    pending = Pending(result.level)
    data = result.data if result.data.ndim == 3 else result.data[..., 0]
    level_plan = LevelPlan()
    for axis in stack_axes(root):
        def build(axis: int = axis) -> None:
            layout = stack_layout(axis, data.shape, store.spacing, result.level, result.lo,
                                  plane_count(root, data.shape[axis]))
            tile_w, tile_h = data.shape[layout.u_axis], data.shape[layout.v_axis]
            pages = atlas_pages(len(layout.indices), tile_w, tile_h)
            stack = StackPending(axis, layout, pages, [atlas_pixels(data, layout, page) for page in pages])
            pending.stacks.append(stack)

        level_plan.prepare.append(build)
    # one commit per stack (each a few hundred ms for a large level), then the level's bookkeeping
    for axis in stack_axes(root):
        level_plan.commit.append(partial(commit_stack, root, pending, tf, axis))
    level_plan.commit.append(lambda: finish_level(root, pending))
    return level_plan


def _image(name: str, width: int, height: int) -> Any:
    image = bpy.data.images.get(name)
    if image is None:
        image = bpy.data.images.new(name, width, height, alpha=True, float_buffer=True)
        image.colorspace_settings.name = "Non-Color"
    elif tuple(image.size) != (width, height):
        image.scale(width, height)
    return image


def _mesh_data(stack: StackPending) -> tuple[np.ndarray, list[tuple[int, int, int, int]], np.ndarray, np.ndarray]:
    layout = stack.layout
    n = len(layout.indices)
    verts = np.zeros((n, 4, 3))
    uvs = np.zeros((n, 4, 2))
    material_index = np.zeros(n, np.int32)
    u0, u1 = layout.u_range
    v0, v1 = layout.v_range
    ia, iu, iv = 2 - layout.axis, 2 - layout.u_axis, 2 - layout.v_axis   # zyx axis -> xyz index
    for p, page in enumerate(stack.pages):
        for slot, plane in enumerate(page.tiles):
            a0, b0, a1, b1 = page.uv(slot)
            for c, (u, v, tu, tv) in enumerate(((u0, v0, a0, b0), (u1, v0, a1, b0), (u1, v1, a1, b1),
                                                (u0, v1, a0, b1))):
                verts[plane, c, ia] = layout.positions[plane]
                verts[plane, c, iu] = u
                verts[plane, c, iv] = v
                uvs[plane, c] = (tu, tv)
            material_index[plane] = p
    faces = [(4 * i, 4 * i + 1, 4 * i + 2, 4 * i + 3) for i in range(n)]
    return verts.reshape(-1, 3), faces, uvs.reshape(-1, 2), material_index


def commit_stack(root: Any, pending: Pending, tf: Any, axis: int) -> None:
    """Show the level on the stack along ``axis``: its images in place, its quads."""
    existing = {str(o[AXIS_KEY]): o for o in children(root, PART)}
    for stack in [s for s in pending.stacks if s.axis == axis]:
        name = AXIS_NAMES[stack.axis]
        exponent = plane_opacity_exponent(stack.layout.step, opacity_unit(root))
        materials = []
        for p, (page, pixels) in enumerate(zip(stack.pages, stack.pixels)):
            image = _image(f"{root.name}.planes.{name}.p{p:02d}", page.width, page.height)
            image.pixels.foreach_set(pixels.ravel())
            image.update()
            image["haarvol_level"] = int(pending.level)
            image["haarvol_saved"] = ""          # these pixels are not on disk yet
            materials.append(material(root, tf, stack.axis, p, image, exponent))
        obj = existing.get(name)
        if obj is None:
            mesh = bpy.data.meshes.new(f"{root.name}.planes.{name}")
            obj = bpy.data.objects.new(f"{root.name}.planes.{name}", mesh)
            attach(root, obj, PART)
            obj[AXIS_KEY] = name
        mesh = obj.data
        verts, faces, uvs, material_index = _mesh_data(stack)
        mesh.clear_geometry()
        mesh.from_pydata(verts.tolist(), [], faces)
        uv = mesh.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", uvs.astype(np.float32).ravel())
        mesh.materials.clear()
        for mat in materials:
            mesh.materials.append(mat)
        mesh.polygons.foreach_set("material_index", material_index)
        mesh.update()
        obj["haarvol_planes_step"] = float(stack.layout.step)
        obj["haarvol_planes"] = len(stack.layout.indices)
        obj["haarvol_level"] = int(pending.level)
        # images of pages no longer used by this stack
        for extra in range(len(stack.pages), 64):
            image = bpy.data.images.get(f"{root.name}.planes.{name}.p{extra:02d}")
            if image is None:
                break
            bpy.data.images.remove(image)
        stack.pixels = []  # in the images now


def finish_level(root: Any, pending: Pending) -> None:
    """Remove stacks along axes no longer shown, raise Cycles' bounces, face the view."""
    axes = {s.axis for s in pending.stacks}
    for obj in children(root, PART):
        if AXIS_OF.get(str(obj.get(AXIS_KEY, "")), -1) not in axes:
            remove_object(obj)
    most = max((int(o.get("haarvol_planes", 0)) for o in children(root, PART)), default=0)
    for scene in bpy.data.scenes:
        if root.name in scene.objects and hasattr(scene, "cycles"):
            scene.cycles.transparent_max_bounces = transparent_bounces(most, scene.cycles.transparent_max_bounces)
            # below this many transparent bounces Cycles never ends a path at random: a stack is
            # composited exactly instead of with noise (measured: 20 planes came out 15% dark)
            scene.cycles.min_transparent_bounces = max(scene.cycles.min_transparent_bounces,
                                                       scene.cycles.transparent_max_bounces)
    facing = root.get("haarvol_facing")
    set_facing(root, axis=int(facing) if facing is not None else None)


def stack_objects(root: Any) -> dict[int, Any]:
    return {AXIS_OF[str(o[AXIS_KEY])]: o for o in children(root, PART)}


def set_facing(root: Any, forward_world: Any = None, axis: int | None = None) -> int:
    """Show the stack that faces a view looking along ``forward_world`` (or ``axis``),
    hide the others; returns the axis shown. A root hidden from renders keeps all its
    stacks hidden from renders."""
    stacks = stack_objects(root)
    if not stacks:
        return -1
    if forward_world is not None:
        m = np.array(frame_to_world(root))[:3, :3]
        axis = facing_axis(np.linalg.solve(m, np.asarray(forward_world, np.float64)).tolist())
    if axis is None or axis not in stacks:
        axis = 0 if 0 in stacks else next(iter(stacks))
    for a, obj in stacks.items():
        hidden = len(stacks) > 1 and a != axis
        if obj.hide_render != (hidden or root.hide_render):
            obj.hide_render = hidden or root.hide_render
        if obj.hide_viewport != hidden:
            obj.hide_viewport = hidden
    root["haarvol_facing"] = int(axis)
    return int(axis)


def save_images(root: Any, folder: str | None = None) -> list[str]:
    """Write every plane image whose pixels are not on disk yet to the cache (OpenEXR,
    one float32 channel, ZIP: exact, a tenth of RGBA's size; a new name per level and
    region) and point the image at that file, so a saved .blend shows the level again."""
    written: list[str] = []
    folder = folder or level_dir(root)
    os.makedirs(folder, exist_ok=True)
    roi = props.get(root, "roi") or []
    key = region_key(props.get_path(root, "store"), roi[0::2], roi[1::2], props.setting(root, "planes", 0))
    images = []
    for obj in children(root, PART):
        for slot in obj.material_slots:
            mat = slot.material
            if mat is None or mat.node_tree is None or "Slices" not in mat.node_tree.nodes:
                continue
            image = mat.node_tree.nodes["Slices"].image
            if image is not None and not image.get("haarvol_saved") and image not in images:
                images.append(image)
    if not images:
        return written
    settings_scene = bpy.data.scenes.new(".haarvol exr settings")   # save_render takes a scene's file settings
    try:
        settings = settings_scene.render.image_settings
        settings.file_format = "OPEN_EXR"
        settings.color_mode = "BW"
        settings.color_depth = "32"
        settings.exr_codec = "ZIP"
        for image in images:
            level = int(image.get("haarvol_level", -1))
            path = os.path.join(folder, f"{image.name.replace('.', '_')}_{key}_L{level}.exr")
            image.save_render(path, scene=settings_scene)
            image.filepath_raw = path
            image.source = "FILE"                # read back from the file from now on
            image.colorspace_settings.name = "Non-Color"
            image["haarvol_saved"] = path
            written.append(path)
    finally:
        bpy.data.scenes.remove(settings_scene)
    return written


def files_in_use(root: Any) -> set[str]:
    out = set()
    for obj in children(root, PART):
        for slot in obj.material_slots:
            mat = slot.material
            if mat is not None and mat.node_tree is not None and "Slices" in mat.node_tree.nodes:
                image = mat.node_tree.nodes["Slices"].image
                if image is not None and image.filepath:
                    out.add(os.path.abspath(bpy.path.abspath(image.filepath)))
    return out


class PlanesTarget(Target):
    """Each level as stacks of textured planes, the stack facing the view shown."""

    kind = TargetKind.PLANES
    label = "Plane stack"
    description = "Axis-aligned planes textured with the slices (the thesis' 2-D texture stacks)"
    properties = {
        "stacks": EnumProperty(name="Stacks", items=STACKS, default=Stacks.THREE.value),
        "axis": EnumProperty(name="Axis", items=AXES, default=AXIS_NAMES[0]),
        "planes": IntProperty(name="Planes", default=0, min=0, soft_max=1024,
                              description=f"Planes per stack; 0: one per slice of the level (at most {MAX_PLANES})"),
    }

    def level_bytes(self, root: Any, block_shape: tuple[int, int, int]) -> int:
        return planes_bytes(block_shape, stack_axes(root))

    def plan(self, root: Any, store: HaarStore, result: LevelResult) -> LevelPlan:
        return plan(root, store, result)

    def files_in_use(self, root: Any) -> set[str]:
        return files_in_use(root)

    def face_view(self, root: Any, forward_world: Any) -> None:
        set_facing(root, forward_world)

    def save_files(self, root: Any, folder: str) -> None:
        save_images(root, folder)

    def draw_settings(self, layout: Any, settings: Any) -> None:
        layout.prop(settings, "stacks")
        if settings.stacks == Stacks.ONE:
            layout.prop(settings, "axis", expand=True)
        layout.prop(settings, "planes")

    def draw_root(self, layout: Any, root: Any) -> None:
        layout.operator("haarvol.show_facing")

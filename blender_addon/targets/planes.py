"""The plane target: the thesis' 2-D texture stacks, one mesh of quads per axis.

Each plane is a quad through the centres of one slice of the level, textured with that
slice; a stack's slices share texture atlases (:func:`haarvol.scene.stacks.atlas_pages`, one
image per page, padded so linear filtering never bleeds), so a level is a few images
rather than hundreds. A level is packed in a worker thread, then staged off to the side
in bounded units (per page: a new image, then its ``pixels.foreach_set``, pages being at
most :data:`PAGE_SIDE` pixels a side whatever the level's size; its material; per stack
a mesh), and then swapped in at once: the stacks' objects get the new
meshes, the materials the new images, and the old ones go (the old and new level are
both in memory for that while). The images hold the raw
values (float, Non-Color): the plane in R, its neighbours in G and B, so that with the
Jitter setting each render sample is read at a random depth within the plane's slab
(:func:`material`: the bands of a few planes become noise that converges); the
material applies the transfer function: the colour ramp's opacity per voxel, corrected
for the plane spacing (``1 - (1 - alpha) ** (step / unit)``), mixes a Transparent BSDF
with an Emission of the ramp's colour: the over operator of the thesis' compositing.

With three stacks (one per axis), the one facing the view most is shown and the others
hidden (:func:`set_facing`, from the active 3D view or the scene camera), as the thesis
switches stacks. Cycles' ``transparent_max_bounces`` is raised to the plane count + 8,
and ``min_transparent_bounces`` with it (else Cycles ends paths through the stack at
random: noise and a darker stack at few samples).

Generated images are not saved with a .blend: before a save their pixels are written
to the cache as OpenEXR (float, exact) under names used once (:func:`save_images`).
"""

from __future__ import annotations

import contextlib
import enum
import os
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, IntProperty

from haarvol.scene.limits import (
    MAX_PLANES,
    MAX_TEXTURE_SIDE,
    MIN_PLANES,
    default_planes,
    planes_bytes,
    transparent_bounces,
)
from haarvol.scene.names import region_key
from haarvol.scene.shading import plane_opacity_exponent
from haarvol.scene.stacks import AtlasPage, StackLayout, atlas_pages, atlas_pixels, facing_axis, stack_layout
from haarvol.stream.refine import HaarStore
from haarvol.stream.requests import LevelResult

from .. import props
from .base import LevelPlan, Step, Target, TargetKind
from .objects import attach, children, frame_to_world, level_dir, remove_object
from .shading import math_node, named_node, new_material, opacity_unit, tf_group, tf_node, transfer_function

PART = "planes"
AXIS_KEY = "haarvol_axis"      # on each stack's object: the axis its planes cross
AXIS_NAMES = {0: "Z", 1: "Y", 2: "X"}
AXIS_OF = {name: axis for axis, name in AXIS_NAMES.items()}
# the largest side of an atlas page: a page is made in one stage unit and filled in the next,
# each about 15-40 ns a pixel here (images.new fills the buffer, foreach_set copies it in), so
# 1024^2 (1 M pixels, 16 MB) keeps a unit well inside the ~50 ms slice; a slice larger than that
# gets a page of its own
PAGE_SIDE = 1024
STAGED = ".staged"             # the name suffix of images and meshes not swapped in yet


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
    pixels: list[np.ndarray | None] = field(default_factory=list)   # per page, until staged
    images: list[Any] = field(default_factory=list)                  # staged, one per page
    materials: list[Any] = field(default_factory=list)               # one per page
    mesh: Any = None                                                 # staged
    swapped: bool = False


@dataclass
class Pending:
    level: int
    stacks: list[StackPending] = field(default_factory=list)
    group: Any = None                                                # the transfer function's node group
    made: list[Any] = field(default_factory=list)                    # materials staging made


def material(root: Any, group: Any, axis: int, page: int) -> tuple[Any, bool]:
    """The material of a stack's page (made if missing or of the other kind than the root's
    Jitter setting asks for: then True), running the transfer function ``group``; its
    image, exponent and tile constants are set by :func:`show_page`.

    With jitter each shading sample moves along its ray by a random depth offset within
    the plane's slab, ``s * step`` with ``s`` uniform in [-0.5, 0.5) (white noise of the
    window coordinate: new for every Cycles and EEVEE sample, so a render converges to the
    slabs' average rather than showing the planes): the texture is read where the ray is
    at that depth (the tile coordinate shifted by ``s * step`` times the ray's lateral
    over its depth direction, clamped to the tile) and the plane's value mixed with the
    next plane's (G) or the previous one's (B) by ``|s|``, as the moderngl renderer's
    jitter does. The opacity correction is that of the plane spacing either way."""
    jitter = bool(props.setting(root, "jitter", False))
    name = f"HaarVol Planes.{root.name}.{AXIS_NAMES[axis]}.p{page:02d}"
    mat = bpy.data.materials.get(name)
    made = (mat is None or mat.node_tree is None or "Exponent" not in mat.node_tree.nodes
            or ("Jitter" in mat.node_tree.nodes) != jitter)
    if made:
        mat = new_material(name)
        build_material(mat.node_tree, group, axis, jitter)
        if hasattr(mat, "surface_render_method"):
            mat.surface_render_method = "DITHERED"   # EEVEE: order-independent, right for a stack
        mat.use_backface_culling = False
    return mat, made


def build_material(tree: Any, group: Any, axis: int, jitter: bool) -> None:
    """The node tree of :func:`material`: the slices' texture, with ``jitter`` read at a
    random depth (:func:`jitter_nodes`), classified and composited."""
    nodes, links = tree.nodes, tree.links
    tex = named_node(nodes, "ShaderNodeTexImage", "Slices", (700, -150))
    tex.interpolation = "Cubic"   # linear steps showed as terraces at coarse levels
    tex.extension = "EXTEND"
    split = nodes.new("ShaderNodeSeparateColor")
    split.location = (950, -150)
    links.new(tex.outputs["Color"], split.inputs["Color"])
    value = jitter_nodes(tree, axis, tex, split) if jitter else split.outputs["Red"]
    # classification and the over operator, opacity corrected for the plane spacing
    transfer = tf_node(nodes, group, (1550, -150))
    links.new(value, transfer.inputs["Value"])
    clear = math_node(nodes, "SUBTRACT", 1.0, location=(1750, -300))         # 1 - alpha
    links.new(transfer.outputs["Alpha"], clear.inputs[1])
    power = math_node(nodes, "POWER", location=(1950, -300))                 # (1 - alpha) ** (step / unit)
    links.new(clear.outputs[0], power.inputs[0])
    links.new(named_node(nodes, "ShaderNodeValue", "Exponent", (1750, -450)).outputs[0], power.inputs[1])
    opacity = math_node(nodes, "SUBTRACT", 1.0, location=(2150, -300))       # the plane's opacity
    opacity.name = opacity.label = "Plane opacity"
    links.new(power.outputs[0], opacity.inputs[1])
    transparent = nodes.new("ShaderNodeBsdfTransparent")
    transparent.location = (2150, -100)
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    emission.location = (2150, 100)
    links.new(transfer.outputs["Color"], emission.inputs["Color"])
    mix = nodes.new("ShaderNodeMixShader")
    mix.location = (2350, 0)
    links.new(opacity.outputs[0], mix.inputs["Fac"])
    links.new(transparent.outputs[0], mix.inputs[1])
    links.new(emission.outputs[0], mix.inputs[2])
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (2550, 0)
    links.new(mix.outputs[0], out.inputs["Surface"])


def jitter_nodes(tree: Any, axis: int, tex: Any, split: Any) -> Any:
    """The nodes that make ``tex`` read at the sample's jittered depth (see :func:`material`;
    the constants ``Jitter`` (the offset's scale, 1: a whole slab), ``Step``, ``UV per unit``,
    ``Tiles per UV``, ``UV per tile``, ``Tile lo`` and ``Tile span`` are set by
    :func:`show_page`); returns the socket of the value at that depth."""
    nodes, links = tree.nodes, tree.links
    ia, iu, iv = 2 - axis, *(2 - a for a in {0: (2, 1), 1: (2, 0), 2: (1, 0)}[axis])   # xyz indices

    def vector(operation: str, name: str | None, location: tuple[float, float]) -> Any:
        node = nodes.new("ShaderNodeVectorMath") if name is None else named_node(nodes, "ShaderNodeVectorMath",
                                                                                  name, location)
        node.operation = operation
        node.location = location
        return node

    # s: the sample's depth offset in plane spacings, in [-0.5, 0.5), times Jitter
    coords = nodes.new("ShaderNodeTexCoord")
    coords.location = (-1900, 300)
    noise = nodes.new("ShaderNodeTexWhiteNoise")
    noise.noise_dimensions = "2D"
    noise.location = (-1700, 300)
    links.new(coords.outputs["Window"], noise.inputs["Vector"])
    centred = math_node(nodes, "SUBTRACT", b=0.5, location=(-1500, 300))
    links.new(noise.outputs["Value"], centred.inputs[0])
    offset = math_node(nodes, "MULTIPLY", location=(-1300, 300))
    links.new(centred.outputs[0], offset.inputs[0])
    scale = named_node(nodes, "ShaderNodeValue", "Jitter", (-1500, 150))
    scale.outputs[0].default_value = 1.0
    links.new(scale.outputs[0], offset.inputs[1])
    # the ray's lateral shift over a depth of s * step (object space is the frame):
    # incoming * (s * step / incoming[axis]), whose sign cancels
    geometry = nodes.new("ShaderNodeNewGeometry")
    geometry.location = (-1900, 0)
    to_object = nodes.new("ShaderNodeVectorTransform")
    to_object.vector_type, to_object.convert_from, to_object.convert_to = "VECTOR", "WORLD", "OBJECT"
    to_object.location = (-1700, 0)
    links.new(geometry.outputs["Incoming"], to_object.inputs["Vector"])
    incoming = nodes.new("ShaderNodeSeparateXYZ")
    incoming.location = (-1500, 0)
    links.new(to_object.outputs["Vector"], incoming.inputs["Vector"])
    depth = math_node(nodes, "MULTIPLY", location=(-1300, 100))
    links.new(offset.outputs[0], depth.inputs[0])
    links.new(named_node(nodes, "ShaderNodeValue", "Step", (-1500, -150)).outputs[0], depth.inputs[1])
    along = math_node(nodes, "DIVIDE", location=(-1100, 50))           # Blender's DIVIDE gives 0 over 0
    links.new(depth.outputs[0], along.inputs[0])
    links.new(incoming.outputs["XYZ"[ia]], along.inputs[1])
    shift = vector("SCALE", None, (-900, 0))
    links.new(to_object.outputs["Vector"], shift.inputs[0])
    links.new(along.outputs[0], shift.inputs["Scale"])
    lateral = nodes.new("ShaderNodeSeparateXYZ")
    lateral.location = (-700, 0)
    links.new(shift.outputs["Vector"], lateral.inputs["Vector"])
    shift_uv = nodes.new("ShaderNodeCombineXYZ")
    shift_uv.location = (-500, 0)
    links.new(lateral.outputs["XYZ"[iu]], shift_uv.inputs["X"])
    links.new(lateral.outputs["XYZ"[iv]], shift_uv.inputs["Y"])
    scaled = vector("MULTIPLY", "UV per unit", (-300, 0))             # frame units -> page UV
    links.new(shift_uv.outputs["Vector"], scaled.inputs[0])
    # the shifted coordinate, clamped to the texel centres of the face's own tile
    uv = nodes.new("ShaderNodeUVMap")
    uv.uv_map = "UVMap"
    uv.location = (-500, -300)
    moved = vector("ADD", None, (-100, -100))
    links.new(uv.outputs["UV"], moved.inputs[0])
    links.new(scaled.outputs["Vector"], moved.inputs[1])
    tile = vector("MULTIPLY", "Tiles per UV", (-300, -400))
    links.new(uv.outputs["UV"], tile.inputs[0])
    cell = vector("FLOOR", None, (-100, -400))
    links.new(tile.outputs["Vector"], cell.inputs[0])
    origin = vector("MULTIPLY", "UV per tile", (100, -400))
    links.new(cell.outputs["Vector"], origin.inputs[0])
    lo = vector("ADD", "Tile lo", (300, -400))
    links.new(origin.outputs["Vector"], lo.inputs[0])
    hi = vector("ADD", "Tile span", (500, -450))
    links.new(lo.outputs["Vector"], hi.inputs[0])
    above = vector("MAXIMUM", None, (300, -150))
    links.new(moved.outputs["Vector"], above.inputs[0])
    links.new(lo.outputs["Vector"], above.inputs[1])
    inside = vector("MINIMUM", None, (500, -150))
    links.new(above.outputs["Vector"], inside.inputs[0])
    links.new(hi.outputs["Vector"], inside.inputs[1])
    links.new(inside.outputs["Vector"], tex.inputs["Vector"])
    # between this plane (R) and the next (G, s > 0) or the previous one (B, s < 0), by |s|
    forward = math_node(nodes, "MAXIMUM", b=0.0, location=(-1100, 300))
    links.new(offset.outputs[0], forward.inputs[0])
    backward = math_node(nodes, "MULTIPLY_ADD", b=-1.0, location=(-1100, 450))
    backward.inputs[2].default_value = 0.0
    links.new(offset.outputs[0], backward.inputs[0])
    behind = math_node(nodes, "MAXIMUM", b=0.0, location=(-900, 450))
    links.new(backward.outputs[0], behind.inputs[0])
    blended = split.outputs["Red"]
    for channel, weight in (("Green", forward), ("Blue", behind)):
        towards = math_node(nodes, "SUBTRACT", location=(1150, -150))
        links.new(split.outputs[channel], towards.inputs[0])
        links.new(split.outputs["Red"], towards.inputs[1])
        mixed = math_node(nodes, "MULTIPLY_ADD", location=(1350, -150))
        links.new(towards.outputs[0], mixed.inputs[0])
        links.new(weight.outputs[0], mixed.inputs[1])
        links.new(blended, mixed.inputs[2])
        blended = mixed.outputs[0]
    return blended


def show_page(mat: Any, image: Any, page: AtlasPage, layout: StackLayout, exponent: float) -> None:
    """Point a page's material at its image, the stack's plane spacing and, with jitter,
    the page's tile layout."""
    nodes = mat.node_tree.nodes
    nodes["Slices"].image = image
    nodes["Exponent"].outputs[0].default_value = exponent
    if "Jitter" not in nodes:
        return
    nodes["Step"].outputs[0].default_value = layout.step
    pw, ph = page.tile_w + 2, page.tile_h + 2
    (u0, u1), (v0, v1) = layout.u_range, layout.v_range
    constants = {"UV per unit": (page.tile_w / page.width / (u1 - u0), page.tile_h / page.height / (v1 - v0)),
                 "Tiles per UV": (page.width / pw, page.height / ph),
                 "UV per tile": (pw / page.width, ph / page.height),
                 "Tile lo": (1.5 / page.width, 1.5 / page.height),           # the first texel's centre
                 "Tile span": ((page.tile_w - 1) / page.width, (page.tile_h - 1) / page.height)}
    for name, (u, v) in constants.items():
        nodes[name].inputs[1].default_value = (u, v, 0.0)


def plane_count(root: Any, n: int) -> int | None:
    """Planes per stack across ``n`` slices: the root's setting, else
    :func:`~haarvol.scene.limits.default_planes`; None: every slice."""
    wanted = int(props.setting(root, "planes", 0) or 0)
    return default_planes(n) if wanted <= 0 else wanted


def page_side(tile_w: int, tile_h: int) -> int:
    """The page side for slices of ``tile_w x tile_h``: :data:`PAGE_SIDE`, or one padded
    slice when that is larger (never above the GPU limit: :func:`atlas_pages` says so)."""
    return min(MAX_TEXTURE_SIDE, max(PAGE_SIDE, tile_w + 2, tile_h + 2))


def stack_pages(layout: StackLayout, shape: tuple[int, ...]) -> list[AtlasPage]:
    """The atlas pages of a stack through a level block of ``shape`` (z, y, x)."""
    tile_w, tile_h = shape[layout.u_axis], shape[layout.v_axis]
    return atlas_pages(len(layout.indices), tile_w, tile_h, page_side(tile_w, tile_h))


def plan(root: Any, store: HaarStore, result: LevelResult) -> LevelPlan:
    """Per stack: its atlas pixels (numpy, prepare); per page, stage units that make its
    image, fill it and ready its material, then one for the stack's mesh; then one swap
    per stack and the level's bookkeeping."""
    tf = transfer_function(root, result.data, store.meta)
    pending = Pending(result.level)
    data = result.data if result.data.ndim == 3 else result.data[..., 0]
    level_plan = LevelPlan(discard=[lambda: discard(pending)])

    def stage_group() -> None:      # once a level: it sets the ramp, which every material re-reads
        pending.group = tf_group(root, tf)

    level_plan.stage.append(stage_group)
    for axis in stack_axes(root):
        layout = stack_layout(axis, data.shape, store.spacing, result.level, result.lo,
                              plane_count(root, data.shape[axis]))
        stack = StackPending(axis, layout, stack_pages(layout, data.shape))
        pending.stacks.append(stack)

        def build(stack: StackPending = stack) -> None:
            stack.pixels = [atlas_pixels(data, stack.layout, page) for page in stack.pages]

        level_plan.prepare.append(Step(build, sum(page.width * page.height for page in stack.pages)))
        for p, page in enumerate(stack.pages):
            pixels = page.width * page.height
            level_plan.stage.append(Step(partial(stage_image, root, stack, p), pixels))
            level_plan.stage.append(Step(partial(fill_image, pending, stack, p), pixels))
            level_plan.stage.append(partial(stage_material, root, pending, stack, p))
        level_plan.stage.append(Step(partial(stage_mesh, root, stack), 4 * len(layout.indices)))
        level_plan.commit.append(partial(commit_stack, root, pending, axis))
    level_plan.commit.append(lambda: finish_level(root, pending))
    return level_plan


def stage_image(root: Any, stack: StackPending, p: int) -> None:
    """Page ``p`` of a stack as a new image that nothing shows yet (its pixels: :func:`fill_image`)."""
    if len(stack.images) != p:
        raise RuntimeError(f"page {p} of stack {AXIS_NAMES[stack.axis]} staged out of order")
    page = stack.pages[p]
    image = bpy.data.images.new(f"{root.name}.planes.{AXIS_NAMES[stack.axis]}.p{p:02d}{STAGED}", page.width,
                                page.height, alpha=True, float_buffer=True)
    stack.images.append(image)       # first: a discard removes it whatever fails below
    image.colorspace_settings.name = "Non-Color"


def fill_image(pending: Pending, stack: StackPending, p: int) -> None:
    """The packed pixels of page ``p`` into its staged image."""
    pixels, image = stack.pixels[p], stack.images[p]
    if pixels is None:
        raise RuntimeError(f"page {p} of stack {AXIS_NAMES[stack.axis]} was filled already")
    image.pixels.foreach_set(pixels.ravel())
    image.update()
    image["haarvol_level"] = int(pending.level)
    image["haarvol_saved"] = ""          # these pixels are not on disk yet
    stack.pixels[p] = None               # in the image now


def stage_material(root: Any, pending: Pending, stack: StackPending, p: int) -> None:
    """The material of page ``p`` (made now if this is a page index no level had; the
    shown level's materials are only re-pointed by the swap)."""
    mat, made = material(root, pending.group, stack.axis, p)
    if made:
        pending.made.append(mat)
    stack.materials.append(mat)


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


def stage_mesh(root: Any, stack: StackPending) -> None:
    """The stack's quads as a new mesh that no object uses yet (its materials come with the swap)."""
    mesh = bpy.data.meshes.new(f"{root.name}.planes.{AXIS_NAMES[stack.axis]}{STAGED}")
    stack.mesh = mesh
    verts, faces, uvs, material_index = _mesh_data(stack)
    mesh.from_pydata(verts.tolist(), [], faces)
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", uvs.astype(np.float32).ravel())
    mesh.polygons.foreach_set("material_index", material_index)
    for mat in stack.materials:
        mesh.materials.append(mat)
    mesh.update()


def commit_stack(root: Any, pending: Pending, axis: int) -> None:
    """Swap the staged level in on the stack along ``axis``: the object gets the new mesh,
    the materials the new images; the old mesh and images go. Pointers and names only."""
    existing = {str(o[AXIS_KEY]): o for o in children(root, PART)}
    for stack in [s for s in pending.stacks if s.axis == axis]:
        name = AXIS_NAMES[stack.axis]
        base = f"{root.name}.planes.{name}"
        if stack.mesh is None or len(stack.images) != len(stack.pages):
            raise RuntimeError(f"stack {name} of level {pending.level} was not staged whole")
        exponent = plane_opacity_exponent(stack.layout.step, opacity_unit(root))
        mesh = stack.mesh
        for p, (image, mat) in enumerate(zip(stack.images, stack.materials)):
            old = bpy.data.images.get(f"{base}.p{p:02d}")
            show_page(mat, image, stack.pages[p], stack.layout, exponent)
            if old is not None and old != image:
                bpy.data.images.remove(old)
            image.name = f"{base}.p{p:02d}"
        obj = existing.get(name)
        if obj is None:
            obj = bpy.data.objects.new(base, mesh)
            attach(root, obj, PART)
            obj[AXIS_KEY] = name
        else:
            old_mesh = obj.data
            obj.data = mesh
            if old_mesh is not None and old_mesh != mesh and old_mesh.users == 0:
                bpy.data.meshes.remove(old_mesh)
        mesh.name = base
        stack.swapped = True
        obj["haarvol_planes_step"] = float(stack.layout.step)
        obj["haarvol_planes"] = len(stack.layout.indices)
        obj["haarvol_level"] = int(pending.level)
        # images of pages no longer used by this stack
        for extra in range(len(stack.pages), 1000):
            image = bpy.data.images.get(f"{base}.p{extra:02d}")
            if image is None:
                break
            bpy.data.images.remove(image)


def discard(pending: Pending) -> None:
    """Remove what was staged for stacks never swapped in (the level was abandoned)."""
    for stack in pending.stacks:
        stack.pixels = []
        if stack.swapped:
            continue
        for image in stack.images:
            with contextlib.suppress(ReferenceError):       # gone with a file loaded meanwhile
                bpy.data.images.remove(image)
        if stack.mesh is not None:
            with contextlib.suppress(ReferenceError):
                bpy.data.meshes.remove(stack.mesh)
        stack.images, stack.mesh = [], None
    if not any(stack.swapped for stack in pending.stacks):
        for mat in pending.made:            # materials of page indices no level had before
            with contextlib.suppress(ReferenceError):
                bpy.data.materials.remove(mat)
    pending.made = []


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
    float32 RGB, ZIP: exact; the plane and its two neighbours, alpha is always 1; a new
    name per level and region) and point the image at that file, so a saved .blend shows
    the level again."""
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
        settings.color_mode = "RGB"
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
                              description=f"Planes per stack; 0: one per slice of the level, at least {MIN_PLANES} "
                                          f"(between slices, interpolated) and at most {MAX_PLANES}"),
        "jitter": BoolProperty(name="Jitter", default=False,
                               description="Read every render sample at a random depth within its plane's slab: "
                                           "the bands of a few planes become noise that more samples remove "
                                           "(about twice the render time)"),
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
        layout.prop(settings, "jitter")

    def draw_root(self, layout: Any, root: Any) -> None:
        layout.operator("haarvol.show_facing")

"""The volume target: each level as OpenVDB files (one per brick) on volume objects.

A level is written with :func:`haarvol.io.exports.openvdb.write_vdb` as ``max(value - air,
0)`` in float32, ``air`` being the largest value the transfer function shows as nothing
(:func:`haarvol.scene.shading.grid_air`; an integer for integer data, so the grid holds the
store's level exactly above it): air is the inactive background 0, and a CT shows no box
of water where voxels were pruned. Written under a
name no other content ever gets (:func:`haarvol.scene.names.level_file_stem` + the level's
sequence number), then the volume objects' file paths are switched to the new files:
Blender never reloads a file rewritten in place. A level longer than the grid limit on
an axis is split into bricks (:func:`haarvol.scene.limits.split_bricks`), one volume object
each, all with the same transform, so they line up exactly.

The writer is Blender's openvdb module where it has one (4.4 and later), else haarvol's
numpy writer (:mod:`haarvol.io.exports.vdb_file`: the same voxels, no tiles, no Blosc),
so the 4.2 LTS streams volumes too. Off the main thread (the UI's export thread) each
brick is written by the worker process of :mod:`..vdb_worker`, since openvdb holds the
GIL while it writes; scripts and ``mode='WAIT'`` write here. Each brick's file is then staged as a new volume
datablock that no object uses yet (its grids' metadata loaded: one unit per brick), and
the commit swaps them onto the volume objects at once.

The material is a Principled Volume driven by the grid through the transfer function:
the grid value plus ``air`` (the node ``Air``) is the data value; a grid value of 0 (the
background) gets no density whatever the ramp says. Emission and absorption only (no
scattering colour), extinction
``sigma = -ln(1 - alpha) / unit`` per frame unit (Cycles measures a volume object's
density in object space) where ``alpha`` is the ramp's opacity per full-resolution
voxel, and emission ``sigma * colour``, the continuous form of the thesis'
compositing, so that a Cycles render is the same picture as the plane stacks.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import threading
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import bpy
import numpy as np

from haarvol.io.exports.openvdb import level_file_name, optional_openvdb, sequence_number
from haarvol.scene.limits import GRID_VOXEL_BYTES, split_bricks
from haarvol.scene.names import level_file_stem, region_key
from haarvol.scene.shading import grid_air
from haarvol.stream.refine import HaarStore
from haarvol.stream.requests import LevelResult

from .. import props, vdb_worker
from .base import LevelPlan, Step, Target, TargetKind
from .objects import attach, children, level_dir, remove_object
from .shading import math_node, named_node, new_material, opacity_unit, tf_group, tf_node, transfer_function

PART = "volume"
STAGED = ".staged"             # the name suffix of volume datablocks not swapped in yet


@dataclass
class Pending:
    level: int
    air: float
    paths: list[str] = field(default_factory=list)
    boxes: list[tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    volumes: list[Any] = field(default_factory=list)      # staged, one per brick
    material: Any = None                                  # staged: its transfer function set
    swapped: bool = False
    writers: list[int] = field(default_factory=list)      # the process id of each write


def material(root: Any, tf: Any, air: float) -> Any:
    """``HaarVol Volume.<root>``: Attribute density + Air -> TF -> Principled Volume, no
    density where the grid is 0 (air)."""
    name = f"HaarVol Volume.{root.name}"
    group = tf_group(root, tf)
    mat = bpy.data.materials.get(name)
    if mat is not None and mat.node_tree is not None and "Air" in mat.node_tree.nodes:
        mat.node_tree.nodes["Unit"].outputs[0].default_value = opacity_unit(root)
        mat.node_tree.nodes["Air"].outputs[0].default_value = air
        return mat
    mat = new_material(name)
    # tricubic sampling: a coarse level's linear terraces showed as rings on a smooth surface
    # (a CT phantom's skin at level 3, 768 px); the render time barely changes
    mat.cycles.volume_interpolation = "CUBIC"
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (900, 0)
    attribute = nodes.new("ShaderNodeAttribute")
    attribute.attribute_name = "density"
    attribute.location = (-600, 0)
    air_node = named_node(nodes, "ShaderNodeValue", "Air", (-600, -200))
    air_node.outputs[0].default_value = air
    value = math_node(nodes, "ADD", location=(-450, 0))                          # the data value
    solid = math_node(nodes, "GREATER_THAN", b=0.0, location=(400, -250))     # 0: the background, air
    transfer = tf_node(nodes, group, (-300, 0))
    unit = named_node(nodes, "ShaderNodeValue", "Unit", (-200, -250))
    # Cycles integrates a volume object's density along the ray in object space (measured:
    # scaling the object does not change its look), so the unit is in frame units
    unit.outputs[0].default_value = opacity_unit(root)
    clear = math_node(nodes, "SUBTRACT", 1.0, location=(-200, -50))              # 1 - alpha
    floor = math_node(nodes, "MAXIMUM", b=1e-4, location=(0, -50))              # alpha < 1
    log = math_node(nodes, "LOGARITHM", b=2.718281828459045, location=(200, -50))  # ln(1 - alpha) <= 0
    per_unit = math_node(nodes, "DIVIDE", location=(400, -50))
    negate = math_node(nodes, "MULTIPLY", b=-1.0, location=(600, -50))         # -ln(1 - alpha) / unit
    sigma = math_node(nodes, "MULTIPLY", location=(650, -150))                 # none in air
    sigma.name = sigma.label = "Extinction"
    links.new(attribute.outputs["Fac"], value.inputs[0])
    links.new(air_node.outputs[0], value.inputs[1])
    links.new(value.outputs[0], transfer.inputs["Value"])
    links.new(attribute.outputs["Fac"], solid.inputs[0])
    links.new(transfer.outputs["Alpha"], clear.inputs[1])
    links.new(clear.outputs[0], floor.inputs[0])
    links.new(floor.outputs[0], log.inputs[0])
    links.new(log.outputs[0], per_unit.inputs[0])
    links.new(unit.outputs[0], per_unit.inputs[1])
    links.new(per_unit.outputs[0], negate.inputs[0])
    links.new(negate.outputs[0], sigma.inputs[0])
    links.new(solid.outputs[0], sigma.inputs[1])
    shader = nodes.new("ShaderNodeVolumePrincipled")
    shader.location = (700, 200)
    shader.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)            # no scattering
    shader.inputs["Absorption Color"].default_value = (0.0, 0.0, 0.0, 1.0)  # extinction = density
    shader.inputs["Density Attribute"].default_value = ""
    links.new(sigma.outputs[0], shader.inputs["Density"])
    links.new(sigma.outputs[0], shader.inputs["Emission Strength"])
    links.new(transfer.outputs["Color"], shader.inputs["Emission Color"])
    links.new(shader.outputs["Volume"], out.inputs["Volume"])
    return mat


def store_identity(store: HaarStore) -> str:
    """What changes when a store at the same place is encoded again (its metadata holds
    every level's stored bytes and errors), so stale level files are never reused."""
    return json.dumps(store.meta.to_attrs(), sort_keys=True, default=str)


def plan(root: Any, store: HaarStore, result: LevelResult) -> LevelPlan:
    """One file write per brick, one stage unit per brick, then the swap. Files of this
    level, region and air written before are reused as they are."""
    tf = transfer_function(root, result.data, store.meta)
    values = store.meta.values
    minimum = values.minimum if values is not None and values.minimum is not None else float(result.data.min())
    air = grid_air(tf, result.data.dtype, minimum)
    expose_openvdb()  # here, on the main thread: finding Blender's bundled module calls bpy
    lo = tuple(int(v) for v in result.lo)
    hi = tuple(a + n for a, n in zip(lo, result.data.shape[:3]))
    max_axis = int(props.get(root, "max_axis", 2048))
    bricks = split_bricks(lo, hi, max_axis)
    roi = props.get(root, "roi")
    key = region_key(store.url, roi[0::2], roi[1::2], max_axis, store_identity(store), f"air {air!r}")
    folder = level_dir(root)
    number = sequence_number(store.levels, result.level)
    pending = Pending(result.level, air)
    level_plan = LevelPlan(commit=[lambda: commit_level(root, pending)], discard=[lambda: discard(pending)])

    def stage_material() -> None:    # the ramp and the material's nodes: tens of ms, not in the swap
        shown = bpy.data.materials.get(f"HaarVol Volume.{root.name}")
        nodes = shown.node_tree.nodes if shown is not None and shown.node_tree is not None else {}
        # the shown level keeps its own air until the swap
        pending.material = material(root, tf, nodes["Air"].outputs[0].default_value if "Air" in nodes else air)

    level_plan.stage.append(stage_material)
    for b, (blo, bhi) in enumerate(bricks):
        path = os.path.join(folder, level_file_name(level_file_stem(root.name, key, b, len(bricks)), number))
        pending.paths.append(path)
        pending.boxes.append((blo, bhi))
        voxels = int(np.prod([b_ - a for a, b_ in zip(blo, bhi)]))
        level_plan.stage.append(Step(partial(stage_brick, root, pending, b), voxels))
        if os.path.exists(path):
            continue
        block = tuple(slice(a - o, b_ - o) for a, b_, o in zip(blo, bhi, lo))

        def write(path: str = path, block: tuple[slice, ...] = block, blo: tuple[int, ...] = blo) -> None:
            if threading.current_thread() is threading.main_thread():
                writer = vdb_worker.write_here
            else:   # the UI's export thread: openvdb would hold the GIL, and so the UI, for the whole write
                writer = vdb_worker.write
            pending.writers.append(writer(path, result.data[block], air, spacing=store.spacing, level=result.level,
                                          lo=blo, source=store.url, levels=store.levels))

        level_plan.prepare.append(Step(write, voxels))
        level_plan.files.append(os.path.abspath(path))
    return level_plan


def expose_openvdb() -> None:
    """Make the openvdb module importable if this Blender has one (the writer process gets
    this process's ``sys.path``); without it (the ``bpy`` wheels before 4.4, the 4.2 LTS,
    bundle none) the files are written by :mod:`haarvol.io.exports.vdb_file`, numpy alone."""
    optional_openvdb()


def brick_name(root: Any, b: int, bricks: int) -> str:
    return f"{root.name}.volume" + (f".b{b:03d}" if bricks > 1 else "")


def stage_brick(root: Any, pending: Pending, b: int) -> None:
    """Brick ``b``'s file as a new volume datablock that no object uses yet."""
    path = pending.paths[b]
    vol = bpy.data.volumes.new(brick_name(root, b, len(pending.paths)) + STAGED)
    pending.volumes.append(vol)      # first: a discard removes it whatever fails below
    vol.filepath = props.blend_path(path)       # a new file: Blender loads it afresh
    if not vol.grids.load():
        raise RuntimeError(f"Blender could not load {path}: {vol.grids.error_message}")


def discard(pending: Pending) -> None:
    """Remove the volumes staged for a level never swapped in."""
    if not pending.swapped:
        for vol in pending.volumes:
            with contextlib.suppress(ReferenceError):       # gone with a file loaded meanwhile
                bpy.data.volumes.remove(vol)
    pending.volumes = []


def commit_level(root: Any, pending: Pending) -> None:
    """Swap the staged volumes (one per brick) onto the root's volume objects; the old
    volume datablocks go. Pointers and names only."""
    if len(pending.volumes) != len(pending.paths):
        raise RuntimeError(f"level {pending.level}: {len(pending.volumes)} of {len(pending.paths)} bricks staged")
    mat = pending.material
    mat.node_tree.nodes["Air"].outputs[0].default_value = pending.air
    objects = children(root, PART)
    for extra in objects[len(pending.paths):]:
        remove_object(extra)
    objects = objects[:len(pending.paths)]
    pending.swapped = True
    for b, vol in enumerate(pending.volumes):
        name = brick_name(root, b, len(pending.paths))
        vol.materials.append(mat)
        if b < len(objects):
            obj = objects[b]
            old = obj.data
            obj.data = vol
            if old is not None and old != vol and old.users == 0:
                bpy.data.volumes.remove(old)
        else:
            obj = bpy.data.objects.new(name, vol)
            attach(root, obj, PART)
        vol.name = name
        obj["haarvol_brick"] = [int(v) for v in pending.boxes[b][0] + pending.boxes[b][1]]
        obj["haarvol_air"] = pending.air       # its grid holds max(value - air, 0)


def grid_file(obj: Any) -> str:
    return os.path.abspath(bpy.path.abspath(obj.data.filepath))


class VolumeTarget(Target):
    """Each level as OpenVDB files on volume objects."""

    kind = TargetKind.VOLUME
    label = "Volume object"
    description = "An OpenVDB volume object with a Principled Volume material"

    def level_bytes(self, root: Any, block_shape: tuple[int, int, int]) -> int:
        z, y, x = block_shape
        return GRID_VOXEL_BYTES * z * y * x

    def plan(self, root: Any, store: HaarStore, result: LevelResult) -> LevelPlan:
        return plan(root, store, result)

    def files_in_use(self, root: Any) -> set[str]:
        return {grid_file(o) for o in children(root, PART) if o.data is not None and o.data.filepath}

    def save_files(self, root: Any, folder: str) -> None:
        """Copy level files shown from elsewhere (an unsaved scene's temporary cache) into
        ``folder`` and point the volumes at the copies."""
        for obj in children(root, PART):
            old = grid_file(obj)
            new = os.path.join(folder, os.path.basename(old))
            if old == os.path.abspath(new):
                continue
            if os.path.isfile(old) and not os.path.exists(new):
                shutil.copy2(old, new)
            if os.path.exists(new):
                obj.data.filepath = new

"""What a loaded volume becomes in the scene (a volume object, or plane stacks), and
what both share: the root's frame, the transfer function as a node group, level files.

Every target is a set of child objects of the root (an Empty holding the custom
properties). Children sit at ``-centre`` in the root's space, so the root's origin is the
volume's centre and the children's object space is haarvol's frame (see
:mod:`haarvol.scene`): moving, rotating or scaling the root moves the whole volume.

A target's ``plan(result)`` returns the work of showing one level as a list of units
(callables): the session runs them inside its time slices; the last one commits the
level to the scene in one go, so that a cancelled or failed level leaves the previous
one in place.
"""

from __future__ import annotations

import os

import bpy
import numpy as np
from haarvol.render.transfer import TransferFunction
from haarvol.render.transfer import preset as tf_preset
from haarvol.scene.shading import ramp_points
from mathutils import Matrix, Vector

from .. import props

PART = "haarvol_part"


class Unit:
    """One piece of showing a level. ``kind``: "export" (files, textures: no Blender
    data touched, so it may run in a worker thread while the timer polls it) or "load"
    (changes the scene: main thread; once the first load unit of a level has run, the
    level's remaining load units always run, so a cancel never leaves half a level)."""

    def __init__(self, fn, kind: str) -> None:
        self.fn, self.kind = fn, kind
        self.thread = None
        self.error: BaseException | None = None
        self.started: float | None = None
        self.seconds = 0.0

    def __call__(self, threads: bool = False) -> bool:
        """Run (or poll) the unit; True once it is done."""
        import threading
        import time

        if self.kind != "export" or not threads:
            began = time.perf_counter()
            self.fn()
            self.seconds = time.perf_counter() - began
            return True
        if self.thread is None:
            self.started = time.perf_counter()

            def work():
                try:
                    self.fn()
                except BaseException as exc:  # noqa: BLE001 - raised again on the main thread
                    self.error = exc
                self.seconds = time.perf_counter() - self.started

            self.thread = threading.Thread(target=work, name="haarvol-export", daemon=True)
            self.thread.start()
        self.thread.join(0.005)
        if self.thread.is_alive():
            return False
        if self.error is not None:
            raise self.error
        return True   # custom property naming a child's role: "volume", "planes"


def children(root, part: str | None = None) -> list:
    out = [o for o in root.children if PART in o.keys()]
    if part is not None:
        out = [o for o in out if str(o[PART]).startswith(part)]
    return sorted(out, key=lambda o: o.name)


def centre(root) -> Vector:
    return Vector(props.get(root, "centre", [0.0, 0.0, 0.0]))


def frame_to_world(root) -> Matrix:
    """The matrix from haarvol's frame (x, y, z in spacing units) to world space."""
    return root.matrix_world @ Matrix.Translation(-centre(root))


def attach(root, obj, part: str) -> None:
    """Link ``obj`` beside the root and parent it, placed in the root's frame."""
    for collection in root.users_collection:
        if obj.name not in collection.objects:
            collection.objects.link(obj)
    if not obj.users_collection:
        bpy.context.scene.collection.objects.link(obj)
    obj.parent = root
    obj.matrix_parent_inverse = Matrix.Identity(4)
    obj.location = -centre(root)
    obj[PART] = part


def remove_object(obj) -> None:
    data = obj.data
    bpy.data.objects.remove(obj, do_unlink=True)
    if data is not None and data.users == 0:
        if isinstance(data, bpy.types.Volume):
            bpy.data.volumes.remove(data)
        elif isinstance(data, bpy.types.Mesh):
            bpy.data.meshes.remove(data)


def level_dir(root) -> str:
    folder = os.path.join(props.get(root, "cache"), "levels")
    os.makedirs(folder, exist_ok=True)
    return folder


def blend_path(path: str) -> str:
    """``path`` relative to the .blend (``//...``) when it lies beside it, else absolute."""
    if bpy.data.filepath:
        base = os.path.dirname(os.path.abspath(bpy.data.filepath))
        try:
            if os.path.commonpath([base, os.path.abspath(path)]) == base:
                return bpy.path.relpath(path)
        except ValueError:  # another drive
            pass
    return os.path.abspath(path)


# --- transfer function ------------------------------------------------------------------


def transfer_function(root, data: np.ndarray | None = None) -> TransferFunction:
    """The root's transfer function, its window fixed once (from the first level loaded)
    so that every level is shown the same way."""
    name = str(props.get(root, "preset", "MRI")).lower()
    tf = tf_preset("mri" if name == "custom" else name)
    window = props.get(root, "window")
    if window:
        return tf.with_range(float(window[0]), float(window[1]))
    if data is None:
        raise ValueError("no window yet and no data to take it from")
    tf = tf.resolved(data)
    props.put(root, "window", [float(tf.low), float(tf.high)])
    return tf


def srgb_to_linear(c: float) -> float:
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def tf_group(root, tf: TransferFunction):
    """The node group ``HaarVol TF.<root>``: data value in, (colour, opacity per unit) out.
    A Map Range over the window, then a colour ramp from the preset (a custom ramp is
    left as the user edited it). Colours are the preset's display colours in linear
    light, so an opaque region shows the preset's colour under the Standard view."""
    name = f"HaarVol TF.{root.name}"
    group = bpy.data.node_groups.get(name)
    fresh = group is None
    if fresh:
        group = bpy.data.node_groups.new(name, "ShaderNodeTree")
        group.interface.new_socket(name="Value", in_out="INPUT", socket_type="NodeSocketFloat")
        group.interface.new_socket(name="Color", in_out="OUTPUT", socket_type="NodeSocketColor")
        group.interface.new_socket(name="Alpha", in_out="OUTPUT", socket_type="NodeSocketFloat")
        nodes, links = group.nodes, group.links
        gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
        window = nodes.new("ShaderNodeMapRange")
        window.name = window.label = "Window"
        window.clamp = True
        ramp = nodes.new("ShaderNodeValToRGB")
        ramp.name = ramp.label = "Ramp"
        gin.location, window.location, ramp.location, gout.location = (-500, 0), (-300, 0), (-80, 0), (250, 0)
        links.new(gin.outputs["Value"], window.inputs["Value"])
        links.new(window.outputs["Result"], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], gout.inputs["Color"])
        links.new(ramp.outputs["Alpha"], gout.inputs["Alpha"])
    window = group.nodes["Window"]
    window.inputs["From Min"].default_value = float(tf.low)
    window.inputs["From Max"].default_value = float(tf.high)
    window.inputs["To Min"].default_value = 0.0
    window.inputs["To Max"].default_value = 1.0
    if fresh or str(props.get(root, "preset", "MRI")) != "CUSTOM":
        set_ramp(group.nodes["Ramp"].color_ramp, ramp_points(tf.table))
    return group


def set_ramp(color_ramp, points) -> None:
    color_ramp.interpolation = "LINEAR"
    elements = color_ramp.elements
    while len(elements) > len(points):
        elements.remove(elements[-1])
    while len(elements) < len(points):
        elements.new(0.5)
    # positions must be set in order so that the elements keep their sort
    for element, (t, r, g, b, a) in zip(elements, points):
        element.position = t
    for element, (t, r, g, b, a) in zip(elements, points):
        element.position = t
        element.color = (srgb_to_linear(r), srgb_to_linear(g), srgb_to_linear(b), a)


def ramp_node(root):
    group = bpy.data.node_groups.get(f"HaarVol TF.{root.name}")
    return None if group is None else group.nodes.get("Ramp")


def new_material(name: str):
    material = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender < 5.0 makes the tree only with use_nodes (deprecated in 5.0)
        material.use_nodes = True
    material.node_tree.nodes.clear()
    return material


def math_node(nodes, operation: str, a=None, b=None, location=(0, 0)):
    node = nodes.new("ShaderNodeMath")
    node.operation = operation
    node.location = location
    if a is not None:
        node.inputs[0].default_value = a
    if b is not None:
        node.inputs[1].default_value = b
    return node


def opacity_unit(root) -> float:
    """Frame length the preset's opacities refer to: the smallest full-resolution spacing."""
    return float(min(props.get(root, "spacing", [1.0, 1.0, 1.0])))


"""The transfer function every target shares: the root's preset and window, and the
node group (Map Range over the window, then a colour ramp) the materials use."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import bpy
import numpy as np

from haarvol.errors import InvalidInputError
from haarvol.render.transfer import TransferFunction
from haarvol.render.transfer import preset as tf_preset
from haarvol.scene.shading import ramp_points, scene_transfer
from haarvol.store.meta import StoreMeta

from .. import props


def transfer_function(root: Any, data: np.ndarray | None = None, meta: StoreMeta | None = None
                      ) -> TransferFunction:
    """The root's transfer function, its window (and, for AUTO, its table) fixed once, from
    the first level loaded and the store's ``meta`` (its recorded values and modality), so
    that every level is shown the same way."""
    preset = props.preset_of(root)
    window = props.get(root, "window")
    table = props.get(root, "table")
    if window and (table or preset is not props.Preset.AUTO):
        base = table or (props.Preset.MRI if preset is props.Preset.CUSTOM else preset).lower()
        tf = tf_preset(base).with_range(float(window[0]), float(window[1]))
        return replace(tf, name=str(props.get(root, "transfer", tf.name)))
    if data is None:
        raise InvalidInputError(f"{root.name}: no window yet ({props.KEYS['window']}) and no level data to "
                                "take it from")
    name = props.Preset.MRI if preset is props.Preset.CUSTOM else preset
    tf, base = scene_transfer(name.lower(), data, None if meta is None else meta.values,
                              None if meta is None else meta.modality)
    props.put(root, "window", list(window_of(tf)))
    props.put(root, "table", base)
    props.put(root, "transfer", tf.name)
    return tf


def window_of(tf: TransferFunction) -> tuple[float, float]:
    """The data values ``(low, high)`` a resolved transfer function's table spans."""
    if tf.low is None or tf.high is None:
        raise InvalidInputError(f"the transfer function has no window yet, got [{tf.low}, {tf.high}]")
    return float(tf.low), float(tf.high)


def srgb_to_linear(c: float) -> float:
    """An sRGB display value in linear light."""
    return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4


def tf_group(root: Any, tf: TransferFunction) -> Any:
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
        window = named_node(nodes, "ShaderNodeMapRange", "Window", (-300, 0))
        window.clamp = True
        ramp = named_node(nodes, "ShaderNodeValToRGB", "Ramp", (-80, 0))
        gin.location, gout.location = (-500, 0), (250, 0)
        links.new(gin.outputs["Value"], window.inputs["Value"])
        links.new(window.outputs["Result"], ramp.inputs["Fac"])
        links.new(ramp.outputs["Color"], gout.inputs["Color"])
        links.new(ramp.outputs["Alpha"], gout.inputs["Alpha"])
    window = group.nodes["Window"]
    window.inputs["From Min"].default_value, window.inputs["From Max"].default_value = window_of(tf)
    window.inputs["To Min"].default_value = 0.0
    window.inputs["To Max"].default_value = 1.0
    if fresh or props.preset_of(root) is not props.Preset.CUSTOM:
        set_ramp(group.nodes["Ramp"].color_ramp, ramp_points(tf.table))
    return group


def set_ramp(color_ramp: Any, points: Sequence[Sequence[float]]) -> None:
    """Make ``color_ramp`` the points ``(t, r, g, b, alpha)`` (sRGB colours), linearly interpolated."""
    color_ramp.interpolation = "LINEAR"
    elements = color_ramp.elements
    while len(elements) > len(points):
        elements.remove(elements[-1])
    while len(elements) < len(points):
        elements.new(0.5)
    # positions must be set in order so that the elements keep their sort
    for element, point in zip(elements, points):
        element.position = point[0]
    for element, (t, r, g, b, a) in zip(elements, points):
        element.position = t
        element.color = (srgb_to_linear(r), srgb_to_linear(g), srgb_to_linear(b), a)


def ramp_node(root: Any) -> Any:
    """The colour ramp node of the root's transfer function, or None."""
    group = bpy.data.node_groups.get(f"HaarVol TF.{root.name}")
    return None if group is None else group.nodes.get("Ramp")


def new_material(name: str) -> Any:
    """The material ``name`` (made if missing) with an empty node tree."""
    material = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender < 5.0 makes the tree only with use_nodes (deprecated in 5.0)
        material.use_nodes = True
    material.node_tree.nodes.clear()
    return material


def named_node(nodes: Any, kind: str, name: str, location: tuple[float, float]) -> Any:
    """A node of type ``kind`` named and labelled ``name`` (what updates look it up by)."""
    node = nodes.new(kind)
    node.name = node.label = name
    node.location = location
    return node


def tf_node(nodes: Any, group: Any, location: tuple[float, float]) -> Any:
    """A group node running the transfer function ``group`` (:func:`tf_group`): inputs
    ``Value``, outputs ``Color`` and ``Alpha``."""
    node = named_node(nodes, "ShaderNodeGroup", "Transfer function", location)
    node.node_tree = group
    return node


def math_node(nodes: Any, operation: str, a: float | None = None, b: float | None = None,
              location: tuple[float, float] = (0, 0)) -> Any:
    """A Math node doing ``operation``, its inputs set where given."""
    node = nodes.new("ShaderNodeMath")
    node.operation = operation
    node.location = location
    if a is not None:
        node.inputs[0].default_value = a
    if b is not None:
        node.inputs[1].default_value = b
    return node


def opacity_unit(root: Any) -> float:
    """Frame length the preset's opacities refer to: the smallest full-resolution spacing."""
    return float(min(props.get(root, "spacing", [1.0, 1.0, 1.0])))


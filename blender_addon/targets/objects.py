"""The objects every target shares: the root's frame, its children, its level folder.

Every target is a set of child objects of the root (an Empty holding the custom
properties). Children sit at ``-centre`` in the root's space, so the root's origin is the
volume's centre and the children's object space is haarvol's frame (see
:mod:`haarvol.scene`): moving, rotating or scaling the root moves the whole volume.
"""

from __future__ import annotations

import os
from typing import Any

import bpy
from mathutils import Matrix, Vector

from .. import props

PART = "haarvol_part"   # custom property naming a child's role ("volume", "planes"...)


def children(root: Any, part: str | None = None) -> list[Any]:
    """The root's parts (of role ``part``, or all), by name."""
    out = [o for o in root.children if PART in o.keys()]
    if part is not None:
        out = [o for o in out if str(o[PART]).startswith(part)]
    return sorted(out, key=lambda o: o.name)


def centre(root: Any) -> Vector:
    return Vector(props.get(root, "centre", [0.0, 0.0, 0.0]))


def frame_to_world(root: Any) -> Matrix:
    """The matrix from haarvol's frame (x, y, z in spacing units) to world space."""
    return root.matrix_world @ Matrix.Translation(-centre(root))


def attach(root: Any, obj: Any, part: str) -> None:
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


def remove_object(obj: Any) -> None:
    """Delete an object, and its volume or mesh data when nothing else uses it."""
    data = obj.data
    bpy.data.objects.remove(obj, do_unlink=True)
    if data is not None and data.users == 0:
        if isinstance(data, bpy.types.Volume):
            bpy.data.volumes.remove(data)
        elif isinstance(data, bpy.types.Mesh):
            bpy.data.meshes.remove(data)


def remove_root(root: Any) -> None:
    """Delete a root and every object it holds."""
    for child in children(root):
        remove_object(child)
    bpy.data.objects.remove(root, do_unlink=True)


def level_dir(root: Any) -> str:
    """The root's folder of level files (made if missing)."""
    folder = os.path.join(props.get_path(root, "cache"), "levels")
    os.makedirs(folder, exist_ok=True)
    return folder

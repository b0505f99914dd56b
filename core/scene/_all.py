"""Scene decisions for 3-D applications (the Blender add-on), with no Blender in them.

Everything the add-on decides that is not a call into ``bpy`` lives here, so it is
tested without Blender: where a level goes in a scene, which level a view needs (from
a view or camera matrix, a lens and a pixel count), the region of interest from an
object's bounding box, the memory budget and Blender's size limits, bricks for axes
longer than a GPU texture, file names that are never reused for other content, plane
stacks (which stack faces the view, where its planes go, texture atlases) and the
transfer function as a colour ramp with the opacity a volume or a plane stack needs.

Axes: haarvol is ``(z, y, x)`` with spacing ``(dz, dy, dx)``; scenes (Blender, USD,
OpenVDB) are ``x`` right, ``y`` back, ``z`` up. Functions named ``*_xyz`` take or
return scene order; everything else is haarvol order. The conversion happens here
and in :mod:`haarvol.io.openvdb`, nowhere else.

The *frame* of a loaded volume is the OpenVDB grid's object space (see
:mod:`haarvol.io.openvdb`): the centre of full-resolution voxel ``(z, y, x)`` is at
``(x dx, y dy, z dz)``, a level-``k`` voxel is ``2**k`` voxels large and centred on its
block, so every level's box starts at ``-spacing / 2``.
"""


from __future__ import annotations
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence
import numpy as np
from .errors import InvalidInputError
from .lod import box_at_level, level_for_budget, level_for_pixel, slice_indices
from .paged import default_budget


__all__ = [
    "MAX_GRID_AXIS", "BLENDER_MEMORY_LIMIT", "MAX_TEXTURE_SIDE", "MAX_PLANES", "VIEWPORT_SENSOR_MM",
    "zyx_to_xyz", "xyz_to_zyx", "level_box_xyz", "volume_box_xyz", "default_memory_budget",
    "ViewParams", "view_from_viewport", "view_from_camera", "pixel_size_at", "level_for_view",
    "level_for_memory", "automatic_level", "roi_from_points_xyz", "split_bricks", "region_key",
    "level_file_stem", "facing_axis", "StackLayout", "stack_layout", "AtlasPage", "atlas_pages",
    "atlas_pixels", "ramp_points", "extinction_scale", "plane_opacity_exponent", "fit_scale",
    "planes_bytes", "volume_bytes", "transparent_bounces", "slice_image", "is_store", "LevelSummary",
    "SourceInfo", "inspect_source", "cached_store_path", "ensure_store", "orbit_camera",
]

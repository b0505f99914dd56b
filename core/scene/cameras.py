"""Scene cameras that frame a volume's box, orbiting it as haarvol's renderer does."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray


def orbit_camera(box_min: Sequence[float], box_max: Sequence[float], *, azimuth: float = 60.0,
                 elevation: float = 15.0, fov: float = math.radians(40.0), margin: float = 1.05) -> NDArray[np.float64]:
    """A camera-to-world matrix (Blender's: the camera looks down its -z, +y up) that
    frames the world box ``[min, max]`` (xyz) from ``azimuth`` (degrees, in the x-y plane
    from +x towards +y) and ``elevation`` (degrees towards +z), as haarvol's renderer
    orbits; the box's bounding sphere fits the field of view ``fov`` (radians)."""
    low, high = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    target = (low + high) / 2.0
    radius = float(np.linalg.norm(high - low)) / 2.0 or 1.0
    az, el = math.radians(azimuth), math.radians(elevation)
    toward_eye = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    eye = target + margin * radius / math.sin(fov / 2.0) * toward_eye
    back = toward_eye                       # the camera's +z points away from what it sees
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    if np.linalg.norm(right) < 1e-9:        # straight above or below
        right = np.array([-math.sin(az), math.cos(az), 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, back, eye
    return m

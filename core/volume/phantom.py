"""A synthetic 3-D Shepp-Logan-style head phantom in Hounsfield-like int16 values.

Ellipsoids after Kak & Slaney's 3-D Shepp-Logan head, painted in order (later ones
overwrite earlier ones) with tissue values in HU rather than additive densities, so the
result has the sharp air/bone/soft-tissue edges and the wide int16 range of a CT scan.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError

__all__ = ["shepp_logan"]

AIR_HU = -1000

# centre (x, y, z), semi-axes (a, b, c), rotation about z in degrees, value in HU;
# coordinates are in the unit cube [-1, 1]^3.
_ELLIPSOIDS: tuple[tuple[tuple[float, float, float], tuple[float, float, float], float, int], ...] = (
    ((0.0, 0.0, 0.0), (0.69, 0.92, 0.90), 0.0, 1200),      # skull (cortical bone)
    ((0.0, 0.0, 0.0), (0.6624, 0.874, 0.88), 0.0, 30),      # brain (grey/white average)
    ((-0.22, 0.0, -0.25), (0.41, 0.16, 0.21), -72.0, 8),    # right ventricle (CSF)
    ((0.22, 0.0, -0.25), (0.31, 0.11, 0.22), 72.0, 8),      # left ventricle (CSF)
    ((0.0, 0.35, -0.25), (0.21, 0.25, 0.50), 0.0, 45),      # white-matter-like region
    ((0.0, 0.1, -0.25), (0.046, 0.046, 0.046), 0.0, 60),    # small dense lesion
    ((-0.08, -0.605, -0.25), (0.046, 0.023, 0.02), 0.0, 70),
    ((0.0, -0.1, -0.25), (0.046, 0.046, 0.046), 0.0, 60),
    ((0.0, -0.605, -0.25), (0.023, 0.023, 0.02), 0.0, 75),
    ((0.06, -0.605, -0.25), (0.023, 0.046, 0.02), 0.0, 70),
    ((0.0, 0.0, 0.625), (0.056, 0.056, 0.10), 0.0, 300),    # calcification
)


def shepp_logan(shape: Sequence[int] = (128, 128, 128), *, noise_hu: float = 0.0, seed: int = 0) -> NDArray[np.int16]:
    """A ``(z, y, x)`` int16 head phantom of ``shape``, optionally with Gaussian noise."""
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or any(n < 1 for n in shape):
        raise InvalidInputError(f"phantom shape must be three positive lengths, got {shape}")
    if noise_hu < 0:
        raise InvalidInputError(f"noise_hu must be >= 0, got {noise_hu}")
    z, y, x = (np.linspace(-1.0, 1.0, n, dtype=np.float64) if n > 1 else np.zeros(1) for n in shape)
    zz, yy, xx = z[:, None, None], y[None, :, None], x[None, None, :]
    volume = np.full(shape, AIR_HU, dtype=np.int16)
    for (cx, cy, cz), (a, b, c), angle, value in _ELLIPSOIDS:
        cos, sin = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        dx, dy = xx - cx, yy - cy
        u = (dx * cos + dy * sin) / a
        v = (-dx * sin + dy * cos) / b
        w = (zz - cz) / c
        volume[u * u + v * v + w * w <= 1.0] = value
    if noise_hu:
        noise = np.random.default_rng(seed).normal(0.0, noise_hu, shape)
        volume = np.clip(np.rint(volume + noise), -1024, 3071).astype(np.int16)
    return volume

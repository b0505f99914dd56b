"""Readers and writers at haarvol's edges; heavy backends are imported lazily.

Every reader returns arrays in haarvol's ``(z, y, x)`` order with ``(dz, dy, dx)``
spacing, converting the file's own order here and nowhere else.
"""

from .nifti import NiftiVolume, read_nifti

__all__ = ["NiftiVolume", "read_nifti"]

"""Volume writers chosen by file name from the format table, all streaming box by box.

Each writer follows :class:`~haarvol.io.sources.base.VolumeWriter`: ``write_box(start,
data)``, a ``slab_axis`` (the haarvol axis along which slabs are contiguous in its file,
the cheap order to stream in), the ``paths`` it writes, and a ``with`` block that commits
atomically. The formats with a writer are listed in :data:`WRITE_FORMATS`. A writer records
the world frame it is given as far as its format can: NIfTI all of it, a ``.hdr`` (and the
sidecar of a VOL file) the handedness of the index axes, ``.npy`` and TIFF nothing.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import DTypeLike

from haarvol.errors import HaarvolWarning, InvalidInputError
from haarvol.io.sources.base import Format, VolumeWriter, checked_spacing
from haarvol.io.sources.formats import FormatLabels, by_suffix
from haarvol.volume.geometry import Geometry

__all__ = ["create_writer", "WRITE_FORMATS"]

WRITE_FORMATS = FormatLabels(writable=True)


def create_writer(
    path: str | Path,
    shape: tuple[int, ...],
    dtype: DTypeLike,
    *,
    spacing: Sequence[float] = (1.0, 1.0, 1.0),
    budget: int | None = None,
    geometry: Geometry | None = None,
) -> VolumeWriter:
    """A writer for a ``(z, y, x[, c])`` volume of ``dtype`` with ``spacing`` ``(dz, dy, dx)``
    and world frame ``geometry`` (None: the unknown frame of ``spacing``) at ``path``, in
    the format its suffix names."""
    path = Path(path)
    if len(shape) not in (3, 4) or any(n <= 0 for n in shape):
        raise InvalidInputError(f"{path}: expected a (z, y, x[, c]) shape of positive lengths, got {shape}")
    dz, dy, dx = checked_spacing(tuple(spacing), f"{path}: spacing (dz, dy, dx)", InvalidInputError)
    fmt = by_suffix(path, writable=True)
    if fmt is None or fmt.writer is None:
        raise InvalidInputError(f"{path}: cannot write this format; haarvol writes: " + "; ".join(WRITE_FORMATS))
    found: np.dtype[Any] = np.dtype(dtype)
    geometry = geometry or Geometry.from_spacing((dz, dy, dx))
    _warn_of_what_is_dropped(path, fmt, (dz, dy, dx), geometry)
    return fmt.writer(path, tuple(shape), found, (dz, dy, dx), budget, geometry)


def _warn_of_what_is_dropped(path: Path, fmt: Format, spacing: tuple[float, float, float], geometry: Geometry) -> None:
    """A format that cannot hold the volume's spacing or world frame writes the voxels
    alone: say so, so that nobody takes the file's frame for the scan's."""
    dropped = []
    if "spacing" not in fmt.keeps and spacing != (1.0, 1.0, 1.0):
        dropped.append(f"the spacing {spacing} (dz, dy, dx)")
    if "frame" not in fmt.keeps and geometry.frame != "unknown":
        dropped.append(f"the {geometry.frame} world frame (axes {geometry.axis_codes()}, origin "
                       f"{tuple(round(v, 6) for v in geometry.origin)})")
    if dropped:
        what, them = (dropped[0], "it is") if len(dropped) == 1 else (" or ".join(dropped), "they are")
        warnings.warn(HaarvolWarning(f"{path}: a {fmt.name} file cannot hold {what}; {them} not written (write "
                                     ".nii to keep the frame)"), stacklevel=3)

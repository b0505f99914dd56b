"""Open any supported volume source by path as a lazy ``(z, y, x[, c])`` proxy."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from haarvol.errors import FormatError
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.source import ArraySource, VolumeProxy, VolumeSource

__all__ = ["open_volume", "open_source", "READ_FORMATS"]

_PHANTOM = re.compile(r"phantom:(\d+)(?:x(\d+)x(\d+))?$")

READ_FORMATS = (
    ".vols / .volb / .volc (SDSC VOL v1)",
    ".hdr (Mesh Viewer header + raw data)",
    ".nii / .nii.gz (NIfTI-1)",
    ".npy (memory-mapped)",
    ".tif / .tiff (multi-page TIFF stack, one page per slice; needs haarvol[io])",
    "a folder of image slices with slices.json (EXR/PNG/TIFF, as haarvol export --slices writes)",
    "a folder of DICOM files (one series) or a multi-frame .dcm (needs haarvol[io])",
    "phantom:N or phantom:ZxYxX (the synthetic CT phantom)",
)


def open_source(source: str | Path, *, budget: int | None = None) -> VolumeSource:
    """The :class:`VolumeSource` for a path (or ``phantom:N``), chosen by its name."""
    text = str(source)
    match = _PHANTOM.match(text)
    if match:
        z = int(match.group(1))
        shape = (z, int(match.group(2)), int(match.group(3))) if match.group(2) else (z, z, z)
        return ArraySource(shepp_logan(shape), format="phantom", name=text)
    path = Path(text)
    if not path.exists():
        raise FormatError(f"{path}: no such file or folder")
    name = path.name.lower()
    if path.is_dir() and (path / "slices.json").is_file():
        from haarvol.io.sources.slices import open_slices

        return open_slices(path)
    if path.is_dir() or name.endswith(".dcm"):
        from haarvol.io.sources.dicom import open_dicom_series

        return open_dicom_series(path)
    if name.endswith((".vols", ".volb", ".volc")):
        from haarvol.io.sources.vol import open_vol

        return open_vol(path, budget=budget)
    if name.endswith(".hdr"):
        from haarvol.io.sources.hdr import open_hdr

        return open_hdr(path, budget=budget)
    if name.endswith((".nii", ".nii.gz")):
        from haarvol.io.sources.nifti import open_nifti

        return open_nifti(path, budget=budget)
    if name.endswith(".npy"):
        try:
            data = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise FormatError(f"{path}: not a readable .npy file: {exc}") from exc
        return ArraySource(data, format="npy", name=str(path))
    if name.endswith((".tif", ".tiff")):
        from haarvol.io.sources.tiff import open_tiff_stack

        return open_tiff_stack(path)
    raise FormatError(f"{path}: unknown volume format; haarvol reads: " + "; ".join(READ_FORMATS))


def open_volume(source: str | Path, *, budget: int | None = None) -> VolumeProxy:
    """Open any supported source lazily; slicing the proxy reads only what it needs."""
    return VolumeProxy(open_source(source, budget=budget))

"""Open any supported volume source by path, in haarvol's ``(z, y, x)`` order."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FormatError, InvalidInputError
from ..phantom import shepp_logan
from .nifti import read_nifti

__all__ = ["LoadedVolume", "load_volume"]

_PHANTOM = re.compile(r"phantom:(\d+)(?:x(\d+)x(\d+))?$")


@dataclass(frozen=True)
class LoadedVolume:
    """A whole volume in memory with its spacing and where it came from."""

    data: np.ndarray
    spacing: tuple[float, ...]
    source: str


def load_volume(source: str | Path) -> LoadedVolume:
    """Load ``.nii``/``.nii.gz``, ``.npy`` or ``phantom:N`` (``phantom:ZxYxX``) whole."""
    text = str(source)
    match = _PHANTOM.match(text)
    if match:
        z = int(match.group(1))
        shape = (z, int(match.group(2)), int(match.group(3))) if match.group(2) else (z, z, z)
        return LoadedVolume(shepp_logan(shape), (1.0, 1.0, 1.0), text)
    path = Path(text)
    if not path.exists():
        raise FormatError(f"{path}: no such file")
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        volume = read_nifti(path)
        return LoadedVolume(volume.data, volume.spacing, text)
    if name.endswith(".npy"):
        try:
            data = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise FormatError(f"{path}: not a readable .npy file: {exc}") from exc
        return LoadedVolume(data, (1.0,) * data.ndim, text)
    raise InvalidInputError(f"{path}: unknown volume format; expected .nii, .nii.gz, .npy or phantom:N")

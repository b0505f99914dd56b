"""Volume writers chosen by file name, all streaming box by box within a memory budget.

Each writer has ``write_box(start, data)``, a ``slab_axis`` (the haarvol axis along which
slabs are contiguous in its file, the cheap order to stream in) and is a context manager
that commits atomically. Formats: VOL v1 (``.vols``/``.volb``/``.volc``), raw data with a
Mesh Viewer header (``.hdr`` names the header; the data go to the same stem + ``.raw``),
``.npy`` and NIfTI-1 (``.nii``).
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np
from haarvol.errors import InvalidInputError
from haarvol.io.sources.hdr import VOL_AXES, header_for, write_hdr
from haarvol.io.sources.nifti import HEADER_BYTES
from haarvol.io.sources.raw import RawVolumeWriter
from haarvol.io.sources.vol import create_vol, flavour_for_path
from haarvol.volume.source import RawLayout

__all__ = ["create_writer", "WRITE_FORMATS"]

WRITE_FORMATS = (".vols", ".volb", ".volc", ".hdr (+ .raw)", ".npy", ".nii", ".tif/.tiff (via convert)")

_NIFTI_TYPES = {"u1": 2, "i2": 4, "i4": 8, "f4": 16, "f8": 64, "i1": 256, "u2": 512, "u4": 768, "i8": 1024, "u8": 1280}


def create_writer(
    path: str | Path,
    shape: tuple[int, ...],
    dtype: np.dtype,
    *,
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
    budget: int | None = None,
) -> RawVolumeWriter:
    """A writer for a ``(z, y, x[, c])`` volume of ``dtype`` at ``path``."""
    path = Path(path)
    dtype = np.dtype(dtype)
    channels = shape[3] if len(shape) == 4 else 1
    if len(shape) not in (3, 4) or any(n <= 0 for n in shape):
        raise InvalidInputError(f"{path}: expected a (z, y, x[, c]) shape of positive lengths, got {shape}")
    flavour = flavour_for_path(path)
    if flavour is not None:
        if dtype != np.dtype(flavour.dtype) or channels != flavour.channels:
            raise InvalidInputError(
                f"{path}: {flavour.name} holds {flavour.channels} channel(s) of {np.dtype(flavour.dtype)}; "
                f"the volume has {channels} of {dtype} (write .hdr, .npy or .nii instead)"
            )
        # V1 cannot store spacing; a .hdr sidecar carries it when there is any to keep
        sidecar_spacing = None if tuple(spacing) == (1.0, 1.0, 1.0) else spacing
        writer = create_vol(path, shape, spacing=sidecar_spacing, budget=budget)
    elif path.suffix.lower() == ".hdr":
        writer = _raw_with_header(path, shape, dtype, spacing, budget)
    elif path.suffix.lower() == ".npy":
        writer = _npy(path, shape, dtype, budget)
    elif path.name.lower().endswith(".nii"):
        writer = _nifti(path, shape, dtype, spacing, budget)
    else:
        raise InvalidInputError(f"{path}: cannot write this format; haarvol writes " + ", ".join(WRITE_FORMATS))
    writer.slab_axis = writer.layout.axes.index(0)  # type: ignore[attr-defined]
    return writer


def _raw_with_header(path: Path, shape: tuple[int, ...], dtype: np.dtype, spacing, budget) -> RawVolumeWriter:
    data_path = path.with_suffix(".raw")
    header = header_for(data_path.name, shape, dtype, spacing)  # validates the dtype
    channels = header.channels
    layout = RawLayout(0, header.resolution, VOL_AXES, header.dtype, channels)
    return RawVolumeWriter(data_path, layout, b"", dtype=dtype, channels=channels, budget=budget, format="hdr",
                           after_commit=lambda: write_hdr(path, header))


def _npy(path: Path, shape: tuple[int, ...], dtype: np.dtype, budget) -> RawVolumeWriter:
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        stream, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": tuple(shape)}
    )
    prefix = stream.getvalue()
    channels = shape[3] if len(shape) == 4 else 1
    layout = RawLayout(len(prefix), tuple(shape[:3]), (0, 1, 2), dtype, channels)  # type: ignore[arg-type]
    return RawVolumeWriter(path, layout, prefix, dtype=dtype, channels=channels, budget=budget, format="npy")


def _nifti(path: Path, shape: tuple[int, ...], dtype: np.dtype, spacing, budget) -> RawVolumeWriter:
    if len(shape) == 4:
        raise InvalidInputError(f"{path}: haarvol writes scalar NIfTI only; the volume has {shape[3]} channels")
    code = _NIFTI_TYPES.get(dtype.str[1:])
    if code is None:
        raise InvalidInputError(f"{path}: NIfTI-1 has no datatype for {dtype}")
    z, y, x = shape
    dz, dy, dx = spacing
    header = bytearray(HEADER_BYTES + 4)
    struct.pack_into("<i", header, 0, HEADER_BYTES)
    struct.pack_into("<8h", header, 40, 3, x, y, z, 1, 1, 1, 1)
    struct.pack_into("<2h", header, 70, code, dtype.itemsize * 8)
    struct.pack_into("<8f", header, 76, 1.0, dx, dy, dz, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<f", header, 108, float(HEADER_BYTES + 4))
    struct.pack_into("<2f", header, 112, 1.0, 0.0)
    struct.pack_into("<B", header, 123, 2)  # xyzt_units: mm
    struct.pack_into("<2h", header, 252, 0, 1)  # qform_code 0, sform_code 1 (scanner)
    struct.pack_into("<4f", header, 280, dx, 0.0, 0.0, 0.0)
    struct.pack_into("<4f", header, 296, 0.0, dy, 0.0, 0.0)
    struct.pack_into("<4f", header, 312, 0.0, 0.0, dz, 0.0)
    header[344:348] = b"n+1\x00"
    layout = RawLayout(len(header), (z, y, x), (0, 1, 2), dtype.newbyteorder("<"))
    return RawVolumeWriter(path, layout, bytes(header), dtype=dtype, channels=1, budget=budget, format="nifti")

"""A small NIfTI-1 reader (``.nii`` and ``.nii.gz``), numpy and the standard library only.

NIfTI stores x fastest; read in C order the voxel bytes already form haarvol's
``(z, y, x)`` array, and ``pixdim[3], pixdim[2], pixdim[1]`` give ``(dz, dy, dx)``.
Stored values are returned as they are (the lossless transform is about stored
values); ``scl_slope`` and ``scl_inter`` are reported, not applied.
"""

from __future__ import annotations

import gzip
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FormatError

__all__ = ["NiftiVolume", "read_nifti"]

HEADER_BYTES = 348
_DATATYPES = {
    2: "u1", 4: "i2", 8: "i4", 16: "f4", 64: "f8", 256: "i1", 512: "u2", 768: "u4",
    1024: "i8", 1280: "u8",
}


@dataclass(frozen=True)
class NiftiVolume:
    """A NIfTI-1 volume in haarvol's axis order."""

    data: np.ndarray
    spacing: tuple[float, ...]
    scl_slope: float
    scl_inter: float
    path: Path


def _open(path: Path):
    with open(path, "rb") as probe:
        magic = probe.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def read_nifti(path: str | Path) -> NiftiVolume:
    """Read a whole NIfTI-1 file; malformed headers raise :class:`FormatError`."""
    path = Path(path)
    try:
        stream = _open(path)
    except OSError as exc:
        raise FormatError(f"{path}: cannot open: {exc}") from exc
    with stream:
        try:
            header = stream.read(HEADER_BYTES)
        except (OSError, EOFError) as exc:
            raise FormatError(f"{path}: cannot read the header: {exc}") from exc
        if len(header) < HEADER_BYTES:
            raise FormatError(f"{path}: header is {len(header)} bytes, expected {HEADER_BYTES}")
        endian = _endianness(path, header)
        dim = struct.unpack(endian + "8h", header[40:56])
        datatype, bitpix = struct.unpack(endian + "2h", header[70:74])
        pixdim = struct.unpack(endian + "8f", header[76:108])
        (vox_offset,) = struct.unpack(endian + "f", header[108:112])
        slope, inter = struct.unpack(endian + "2f", header[112:120])
        magic = header[344:348]
        if magic not in (b"n+1\x00", b"ni1\x00"):
            raise FormatError(f"{path}: offset 344: magic {magic!r}, expected b'n+1\\x00'")
        if magic == b"ni1\x00":
            raise FormatError(f"{path}: a .hdr/.img pair; give the .img reader the pair instead")
        ndim = dim[0]
        if not 1 <= ndim <= 7 or any(d < 1 for d in dim[1 : ndim + 1]):
            raise FormatError(f"{path}: offset 40: dim {dim} is not a valid NIfTI dimension list")
        if datatype not in _DATATYPES:
            raise FormatError(f"{path}: offset 70: datatype {datatype} is not supported")
        dtype = np.dtype(_DATATYPES[datatype]).newbyteorder(endian)
        if bitpix != dtype.itemsize * 8:
            raise FormatError(f"{path}: offset 72: bitpix {bitpix}, expected {dtype.itemsize * 8} for datatype {datatype}")
        offset = int(vox_offset)
        if offset < HEADER_BYTES + 4 or vox_offset != offset:
            raise FormatError(f"{path}: offset 108: vox_offset {vox_offset}, expected an integer >= 352")
        shape_xyz = dim[1 : ndim + 1]
        count = math.prod(shape_xyz)
        stream.read(offset - HEADER_BYTES)
        payload = stream.read(count * dtype.itemsize + 1)
    if len(payload) != count * dtype.itemsize:
        raise FormatError(
            f"{path}: voxel data at offset {offset} is {len(payload)} bytes, "
            f"expected {count * dtype.itemsize} for shape {shape_xyz} of {dtype}"
        )
    data = np.frombuffer(payload, dtype).reshape(tuple(reversed(shape_xyz)))
    spacing = tuple(float(pixdim[i]) for i in range(min(ndim, 3), 0, -1))
    return NiftiVolume(data, spacing, _finite_or(slope, 1.0), _finite_or(inter, 0.0), path)


def _finite_or(value: float, default: float) -> float:
    return value if math.isfinite(value) and value != 0 else default


def _endianness(path: Path, header: bytes) -> str:
    for endian in "<>":
        if struct.unpack(endian + "i", header[:4])[0] == HEADER_BYTES:
            return endian
    raise FormatError(f"{path}: offset 0: sizeof_hdr is not {HEADER_BYTES} in either byte order")

"""NIfTI-1 (``.nii``, ``.nii.gz``) as a lazy source, and ``.nii`` written box by box;
numpy and the standard library only.

NIfTI stores x fastest, so the voxel bytes in C order are already haarvol's
``(z, y, x)``; ``pixdim[3], pixdim[2], pixdim[1]`` give ``(dz, dy, dx)`` (a 0 reads as 1; a
negative one by its size, as nibabel reads it: a flip lives in the affine, not in pixdim;
a NaN or infinite one is refused). A ``.nii`` is
read through the page cache (out-of-core); gzip has no random access, so a ``.nii.gz``
is decompressed into memory, in bounded chunks and never past the size its header
declares. Stored values are returned as they are (the lossless transform is about
stored values); ``scl_slope``/``scl_inter`` are reported as attributes, not applied.
Volumes with a fourth dimension longer than 1 are refused.
"""

from __future__ import annotations

import gzip
import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NoReturn

import numpy as np

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.base import Format, checked_spacing
from haarvol.io.sources.raw import RawVolumeWriter
from haarvol.volume.paged import LocalFile, MemoryFile, PagedFile
from haarvol.volume.source import RawLayout, RawVolume

__all__ = ["NiftiHeader", "NiftiVolume", "open_nifti", "create_nifti", "HEADER_BYTES", "FORMAT"]

HEADER_BYTES = 348
_DATATYPES = {
    2: "u1", 4: "i2", 8: "i4", 16: "f4", 64: "f8", 256: "i1", 512: "u2", 768: "u4",
    1024: "i8", 1280: "u8",
}
_DATATYPE_CODES = {code: number for number, code in _DATATYPES.items()}
_CHUNK = 16 << 20


@dataclass(frozen=True)
class NiftiHeader:
    """What haarvol uses of a NIfTI-1 header."""

    shape_xyz: tuple[int, int, int]
    dtype: np.dtype[Any]
    spacing: tuple[float, float, float]
    offset: int
    scl_slope: float
    scl_inter: float

    @property
    def payload_bytes(self) -> int:
        return math.prod(self.shape_xyz) * self.dtype.itemsize


def _endianness(path: Path, header: bytes) -> Literal["<", ">"]:
    endians: tuple[Literal["<", ">"], ...] = ("<", ">")
    for endian in endians:
        if struct.unpack(endian + "i", header[:4])[0] == HEADER_BYTES:
            return endian
    raise FormatError(f"{path}: offset 0: sizeof_hdr is not {HEADER_BYTES} in either byte order")


def parse_header(path: Path, header: bytes) -> NiftiHeader:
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
        raise FormatError(f"{path}: offset 344: a .hdr/.img NIfTI pair; only single-file .nii is supported")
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
    shape = tuple(dim[1 : ndim + 1])
    if len(shape) > 3 and math.prod(shape[3:]) != 1:
        raise FormatError(f"{path}: offset 40: {ndim}-D data {shape}; only 3-D volumes are supported")
    x, y, z = (shape + (1, 1))[:3]
    # 0 (unset, as some writers leave it) reads as 1; a negative, NaN or infinite size is refused
    dx, dy, dz = checked_spacing([abs(p) if p != 0 else 1.0 for p in pixdim[1:4]],
                                 f"{path}: offset 80: pixdim[1:4] (dx, dy, dz; 0 reads as 1)")
    return NiftiHeader((x, y, z), dtype, (dz, dy, dx), offset, _finite_or(slope, 1.0), _finite_or(inter, 0.0))


def _finite_or(value: float, default: float) -> float:
    return value if math.isfinite(value) and value != 0 else default


def _read_gzip(path: Path) -> tuple[NiftiHeader, bytes]:
    try:
        with gzip.open(path, "rb") as stream:
            header = parse_header(path, stream.read(HEADER_BYTES))
            wanted = header.offset + header.payload_bytes - HEADER_BYTES
            chunks: list[bytes] = []
            got = 0
            while got < wanted:
                chunk = stream.read(min(_CHUNK, wanted - got))
                if not chunk:
                    break
                chunks.append(chunk)
                got += len(chunk)
    except (OSError, EOFError, zlib.error) as exc:
        raise FormatError(f"{path}: corrupt gzip stream: {exc}") from exc
    body = b"".join(chunks)
    if len(body) < wanted:
        raise FormatError(
            f"{path}: voxel data at offset {header.offset} is {max(0, len(body) - header.offset + HEADER_BYTES)} "
            f"bytes, expected {header.payload_bytes} for shape {header.shape_xyz} of {header.dtype}"
        )
    return header, bytes(HEADER_BYTES) + body


class NiftiVolume(RawVolume):
    """A NIfTI-1 volume; ``scl_slope`` and ``scl_inter`` are the header's scaling, not applied
    (1 and 0 where the header's are 0 or not finite)."""

    def __init__(self, paged: PagedFile, layout: RawLayout, header: NiftiHeader) -> None:
        super().__init__(paged, layout, dtype=header.dtype.newbyteorder("="), channels=1, spacing=header.spacing,
                         format="nifti")
        self.scl_slope = header.scl_slope
        self.scl_inter = header.scl_inter


def open_nifti(path: str | Path, *, budget: int | None = None) -> NiftiVolume:
    """Open a 3-D NIfTI-1 file as a ``(z, y, x)`` source."""
    path = Path(path)
    with open(path, "rb") if path.exists() else _missing(path) as probe:
        gzipped = probe.read(2) == b"\x1f\x8b"
    file: LocalFile | MemoryFile
    if gzipped:
        header, data = _read_gzip(path)
        file = MemoryFile(data, str(path))
    else:
        file = LocalFile(path)
        header = parse_header(path, file.read_at(0, HEADER_BYTES))
    x, y, z = header.shape_xyz
    layout = RawLayout(header.offset, (z, y, x), (0, 1, 2), header.dtype)
    try:
        if file.size() - header.offset < header.payload_bytes:
            raise FormatError(
                f"{path}: voxel data at offset {header.offset} is {max(0, file.size() - header.offset)} bytes, "
                f"expected {header.payload_bytes} for shape {header.shape_xyz} of {header.dtype}"
            )
    except FormatError:
        file.close()
        raise
    return NiftiVolume(PagedFile(file, budget=budget), layout, header)


def _missing(path: Path) -> NoReturn:
    raise FormatError(f"{path}: cannot open: no such file")


def create_nifti(path: Path, shape: tuple[int, ...], dtype: np.dtype[Any], spacing: tuple[float, float, float],
                 budget: int | None) -> RawVolumeWriter:
    """A writer of a scalar, uncompressed single-file NIfTI-1 with an sform of the spacing."""
    if len(shape) == 4:
        raise InvalidInputError(f"{path}: haarvol writes scalar NIfTI only; the volume has {shape[3]} channels")
    code = _DATATYPE_CODES.get(dtype.str[1:])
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


FORMAT: Format = Format(
    name="nifti", description="NIfTI-1", suffixes=(".nii", ".nii.gz"),
    open=lambda path, budget: open_nifti(path, budget=budget), writer=create_nifti, writes=(".nii",),
)

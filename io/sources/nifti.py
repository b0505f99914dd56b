"""NIfTI-1 (``.nii``, ``.nii.gz``) as a lazy source, and ``.nii`` written box by box;
numpy and the standard library only.

NIfTI stores x fastest, so the voxel bytes in C order are already haarvol's
``(z, y, x)``; ``pixdim[3], pixdim[2], pixdim[1]`` give ``(dz, dy, dx)`` (a 0 reads as 1; a
negative one by its size, as nibabel reads it: a flip lives in the affine, not in pixdim;
a NaN or infinite one is refused). A ``.nii`` is
read through the page cache (out-of-core); so is a ``.nii.gz``, through
:class:`~haarvol.io.sources.gzipped.GzipFile`: inflated once when opened, which keeps the
inflated bytes whole where they take at most half the budget, else builds a seek index (a
sixteenth of the budget; the page cache gets the rest) to inflate from the nearest index
point on each read; never past the size its header declares (``vox_offset`` + voxel
bytes: a stream that inflates further is refused as a gzip bomb).
Volumes with a fourth dimension longer than 1 are refused, and so are header numbers that
cannot describe a file: a ``vox_offset`` that is NaN, infinite, not an integer, below 352
dimensions that are not positive, and voxel bytes past the end of the file (or, for a
``.nii.gz``, more than its compressed bytes can inflate to), before anything is read.

World frame: the source's ``geometry`` comes from the sform if ``sform_code > 0``, else
from the qform (quaternion, qfac, pixdim and offsets) if ``qform_code > 0``, else it is the
unknown frame of the spacing, in the precedence nibabel applies
(:class:`~haarvol.volume.geometry.NiftiFrame`); the header's orientation fields travel with
it, so that :func:`create_nifti` writes a geometry read from a NIfTI back bit for bit.
Lengths (srow, qoffset, pixdim) are read in the unit ``xyzt_units`` names and come in as
millimetres, haarvol's world unit: metres times 1000, microns times 0.001, each rounded to
float32; mm, unknown (0) and undefined codes as they are. :func:`create_nifti` writes mm.

Values: ``scl_slope``/``scl_inter`` are applied, ``stored * slope + inter``; a slope of 0
or a non-finite one means no scaling (the intercept is then ignored), as NIfTI says, and
slope 1 with intercept 0 leaves the stored dtype. When the stored dtype is an integer and
slope and intercept are integers, the values stay exact integers: the file is read once
when first opened, for its stored range, and the dtype is the narrowest integer dtype that holds
the scaled range (unsigned where it has no negative value), e.g. int16 stored 0..4095 with
intercept -1024 reads as int16 Hounsfield units. Otherwise the values are float32
(float64 for stored float64, which float32 would round).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NoReturn

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.base import Format, checked_spacing, integer_dtype_for
from haarvol.io.sources.gzipped import POINT_BYTES, GzipFile, read_gzip_prefix
from haarvol.io.sources.raw import RawVolumeWriter
from haarvol.volume.geometry import Geometry, NiftiFrame, affine_qform
from haarvol.volume.paged import LocalFile, PagedFile, default_budget
from haarvol.volume.source import RawLayout, RawVolume, iter_slabs
from haarvol.volume.stats import nifti_hint

__all__ = ["NiftiHeader", "NiftiVolume", "open_nifti", "create_nifti", "orientation_fields", "HEADER_BYTES", "FORMAT"]

HEADER_BYTES = 348
_DATATYPES = {
    2: "u1", 4: "i2", 8: "i4", 16: "f4", 64: "f8", 256: "i1", 512: "u2", 768: "u4",
    1024: "i8", 1280: "u8",
}
_DATATYPE_CODES = {code: number for number, code in _DATATYPES.items()}
# the share of a .nii.gz's budget that its seek index may take
_INDEX_SHARE = 16


@dataclass(frozen=True)
class NiftiHeader:
    """What haarvol uses of a NIfTI-1 header."""

    shape_xyz: tuple[int, int, int]
    dtype: np.dtype[Any]
    spacing: tuple[float, float, float]
    offset: int
    scl_slope: float
    scl_inter: float
    frame: NiftiFrame
    descrip: str = ""        # offset 148, free text (e.g. the sequence: "T1 MPRAGE")
    intent_name: str = ""    # offset 328

    @property
    def modality_hint(self) -> str | None:
        """What the texts say for :func:`haarvol.volume.stats.guess_modality`."""
        return nifti_hint(self.intent_name, self.descrip)

    @property
    def payload_bytes(self) -> int:
        return math.prod(self.shape_xyz) * self.dtype.itemsize


def _endianness(path: Path, header: bytes) -> Literal["<", ">"]:
    endians: tuple[Literal["<", ">"], ...] = ("<", ">")
    for endian in endians:
        if struct.unpack(endian + "i", header[:4])[0] == HEADER_BYTES:
            return endian
    raise FormatError(f"{path}: offset 0: sizeof_hdr is not {HEADER_BYTES} in either byte order")


# xyzt_units (offset 123), its spatial code (bits 0-2) -> millimetres per unit: 1 metre, 3 micron;
# 2 is mm, and 0 (unknown) or a code NIfTI-1 does not define reads as mm, as nibabel's affine does
_MM_PER_UNIT = {1: 1000.0, 3: 0.001}


def _in_millimetres(frame: NiftiFrame, xyzt_units: int) -> NiftiFrame:
    """``frame`` with its lengths (srow, qoffset, pixdim[1:4]) in millimetres, haarvol's world
    unit, each rounded to float32 as a header in mm would store it."""
    scale = _MM_PER_UNIT.get(xyzt_units & 0x07)
    if scale is None:
        return frame

    def mm(value: float) -> float:
        return float(np.float32(value * scale))

    x_row, y_row, z_row = ((mm(a), mm(b), mm(c), mm(d)) for a, b, c, d in frame.srow)
    qx, qy, qz = (mm(v) for v in frame.qoffset)
    qfac, dx, dy, dz = frame.pixdim
    return NiftiFrame(frame.sform_code, frame.qform_code, (x_row, y_row, z_row), frame.quatern, (qx, qy, qz),
                      (qfac, mm(dx), mm(dy), mm(dz)))


def parse_header(path: Path, header: bytes) -> NiftiHeader:
    if len(header) < HEADER_BYTES:
        raise FormatError(f"{path}: header is {len(header)} bytes, expected {HEADER_BYTES}")
    endian = _endianness(path, header)
    dim = struct.unpack(endian + "8h", header[40:56])
    datatype, bitpix = struct.unpack(endian + "2h", header[70:74])
    pixdim = struct.unpack(endian + "8f", header[76:108])
    (vox_offset,) = struct.unpack(endian + "f", header[108:112])
    slope, inter = struct.unpack(endian + "2f", header[112:120])
    qform_code, sform_code = struct.unpack(endian + "2h", header[252:256])
    quatern = struct.unpack(endian + "3f", header[256:268])
    qoffset = struct.unpack(endian + "3f", header[268:280])
    srow = (struct.unpack(endian + "4f", header[280:296]), struct.unpack(endian + "4f", header[296:312]),
            struct.unpack(endian + "4f", header[312:328]))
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
    if not (math.isfinite(vox_offset) and vox_offset.is_integer() and vox_offset >= HEADER_BYTES + 4):
        raise FormatError(f"{path}: offset 108: vox_offset {vox_offset}, expected an integer >= 352")
    offset = int(vox_offset)
    shape = tuple(dim[1 : ndim + 1])
    if len(shape) > 3 and math.prod(shape[3:]) != 1:
        raise FormatError(f"{path}: offset 40: {ndim}-D data {shape}; only 3-D volumes are supported")
    x, y, z = (shape + (1, 1))[:3]
    frame = _in_millimetres(NiftiFrame(sform_code, qform_code, srow, quatern, qoffset, pixdim[:4]), header[123])
    # 0 (unset, as some writers leave it) reads as 1; a NaN or infinite size is refused
    dx, dy, dz = checked_spacing(list(frame.zooms), f"{path}: offset 80: pixdim[1:4] (dx, dy, dz; 0 reads as 1)")
    if not (math.isfinite(slope) and slope != 0):
        slope, inter = 1.0, 0.0  # NIfTI: no scaling
    elif not math.isfinite(inter):
        raise FormatError(f"{path}: offset 116: scl_inter {inter} with scl_slope {slope}, expected a finite number")
    return NiftiHeader((x, y, z), dtype, (dz, dy, dx), offset, slope, inter, frame, _text(header[148:228]),
                       _text(header[328:344]))


def _text(field: bytes) -> str:
    """A NUL-padded header text field (any bytes read, as latin-1)."""
    return field.split(b"\x00", 1)[0].decode("latin-1").strip()


class NiftiVolume(RawVolume):
    """A NIfTI-1 volume of scaled values (the module docs say how); ``scl_slope`` and
    ``scl_inter`` are the scaling applied (1 and 0 where the header's slope is 0 or not
    finite), ``stored_dtype`` the file's dtype, ``geometry`` the world frame of the header,
    ``modality_hint`` its intent_name and descrip texts (None where both are empty)."""

    def __init__(self, paged: PagedFile, layout: RawLayout, header: NiftiHeader, dtype: np.dtype[Any]) -> None:
        slope, inter = header.scl_slope, header.scl_inter
        scale: Callable[[NDArray[Any]], NDArray[Any]] | None = None
        if dtype.kind in "iu" and (slope, inter) != (1.0, 0.0):
            modulus = 2**64
            factor, offset = np.uint64(int(slope) % modulus), np.uint64(int(inter) % modulus)

            def scale(raw: NDArray[Any]) -> NDArray[Any]:
                # exact: uint64 arithmetic is exact modulo 2**64, and the true result fits the dtype
                wrapped = raw.astype(np.uint64) * factor + offset
                return wrapped.astype(dtype) if dtype.kind == "u" else wrapped.view(np.int64).astype(dtype)
        elif dtype.kind == "f" and (slope, inter) != (1.0, 0.0):
            def scale(raw: NDArray[Any]) -> NDArray[Any]:
                return (raw.astype(np.float64) * slope + inter).astype(dtype)
        super().__init__(paged, layout, dtype=dtype, channels=1, spacing=header.spacing, format="nifti", decode=scale)
        self.scl_slope = slope
        self.scl_inter = inter
        self.stored_dtype = header.dtype.newbyteorder("=")
        self._geometry = header.frame.geometry()
        self.modality_hint = header.modality_hint

    @property
    def geometry(self) -> Geometry:
        return self._geometry


def open_nifti(path: str | Path, *, budget: int | None = None) -> NiftiVolume:
    """Open a 3-D NIfTI-1 file as a ``(z, y, x)`` source."""
    path = Path(path)
    with open(path, "rb") if path.exists() else _missing(path) as probe:
        gzipped = probe.read(2) == b"\x1f\x8b"
    file: LocalFile | GzipFile
    budget = default_budget() if budget is None else budget
    if gzipped:
        header = parse_header(path, read_gzip_prefix(path, HEADER_BYTES))
        index_budget = max(POINT_BYTES, budget // _INDEX_SHARE)
        declared = header.offset + header.payload_bytes
        # kept whole where it takes at most half the budget: the page cache keeps the rest
        file = GzipFile(path, declared, index_budget, keep_budget=budget // 2)
        budget = max(budget - (declared if declared <= budget // 2 else index_budget), index_budget)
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
    paged = PagedFile(file, budget=budget)
    return NiftiVolume(paged, layout, header, _scaled_dtype(path, header, paged, layout, budget))


# (path, size, mtime) -> stored (min, max) of the files opened last: an encode opens its
# source more than once, and the range needs a whole read
_STORED_RANGES: dict[tuple[str, int, int], tuple[int, int]] = {}
_KEPT_RANGES = 16


def _scaled_dtype(path: Path, header: NiftiHeader, paged: PagedFile, layout: RawLayout, budget: int | None
                  ) -> np.dtype[Any]:
    """The dtype of the scaled values (the module docs give the rule)."""
    stored = header.dtype.newbyteorder("=")
    slope, inter = header.scl_slope, header.scl_inter
    if (slope, inter) == (1.0, 0.0):
        return stored
    if stored.kind not in "iu" or not (slope.is_integer() and inter.is_integer()):
        return np.dtype(np.float64 if stored == np.float64 else np.float32)
    status = path.stat()
    key = (str(path.resolve()), status.st_size, status.st_mtime_ns)
    if key not in _STORED_RANGES:
        raw = RawVolume(paged, layout, dtype=stored, channels=1)
        slab = max(1 << 20, (budget or default_budget()) // 4)
        ranges = [(int(box.min()), int(box.max())) for box in
                  (raw.read_box(start, stop) for start, stop in iter_slabs(raw.shape, 0, slab, stored.itemsize))]
        while len(_STORED_RANGES) >= _KEPT_RANGES:
            del _STORED_RANGES[next(iter(_STORED_RANGES))]  # the oldest
        _STORED_RANGES[key] = min(r[0] for r in ranges), max(r[1] for r in ranges)
    low, high = _STORED_RANGES[key]
    ends = (int(slope) * low + int(inter), int(slope) * high + int(inter))
    found = integer_dtype_for(min(ends), max(ends))
    return np.dtype(np.float64) if found is None else found  # beyond 64-bit integers: only a float holds it


def _missing(path: Path) -> NoReturn:
    raise FormatError(f"{path}: cannot open: no such file")


def create_nifti(path: Path, shape: tuple[int, ...], dtype: np.dtype[Any], spacing: tuple[float, float, float],
                 budget: int | None, geometry: Geometry) -> RawVolumeWriter:
    """A writer of a scalar, uncompressed single-file NIfTI-1 (scaling slope 1, intercept
    0) whose orientation fields are ``geometry``'s (:func:`orientation_fields`)."""
    if len(shape) == 4:
        raise InvalidInputError(f"{path}: haarvol writes scalar NIfTI only; the volume has {shape[3]} channels")
    code = _DATATYPE_CODES.get(dtype.str[1:])
    if code is None:
        raise InvalidInputError(f"{path}: NIfTI-1 has no datatype for {dtype}")
    z, y, x = shape
    frame = orientation_fields(geometry, spacing)
    header = bytearray(HEADER_BYTES + 4)
    struct.pack_into("<i", header, 0, HEADER_BYTES)
    struct.pack_into("<8h", header, 40, 3, x, y, z, 1, 1, 1, 1)
    struct.pack_into("<2h", header, 70, code, dtype.itemsize * 8)
    struct.pack_into("<8f", header, 76, *frame.pixdim, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<f", header, 108, float(HEADER_BYTES + 4))
    struct.pack_into("<2f", header, 112, 1.0, 0.0)
    struct.pack_into("<B", header, 123, 2)  # xyzt_units: mm, the unit of every geometry (the reader converts)
    struct.pack_into("<2h", header, 252, frame.qform_code, frame.sform_code)
    struct.pack_into("<3f", header, 256, *frame.quatern)
    struct.pack_into("<3f", header, 268, *frame.qoffset)
    for row, offset in zip(frame.srow, (280, 296, 312)):
        struct.pack_into("<4f", header, offset, *row)
    header[344:348] = b"n+1\x00"
    layout = RawLayout(len(header), (z, y, x), (0, 1, 2), dtype.newbyteorder("<"))
    return RawVolumeWriter(path, layout, bytes(header), dtype=dtype, channels=1, budget=budget, format="nifti")


def orientation_fields(geometry: Geometry, spacing: tuple[float, float, float]) -> NiftiFrame:
    """The NIfTI orientation fields that record ``geometry``:

    - read from a NIfTI and unchanged (not a level or a region of it): that header's fields;
    - frame RAS: the sform, and the qform where the axes are orthogonal (a qform holds no
      shear), both with the code of the NIfTI field the geometry came from, else 1
      (scanner); pixdim is the affine's column norms;
    - the unknown frame: the sform of the affine with code 1, no qform, pixdim the
      ``spacing`` ``(dz, dy, dx)`` (for :meth:`Geometry.from_spacing`, haarvol's plain
      ``diag(spacing)`` header as it always wrote it).
    """
    original = geometry.nifti
    if original is not None and original.geometry().affine == geometry.affine:
        return original
    affine = geometry.nifti_affine()
    srow = tuple((float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in affine[:3].tolist())
    rows = (srow[0], srow[1], srow[2])
    dz, dy, dx = spacing
    if geometry.frame == "unknown":
        return NiftiFrame(1, 0, rows, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, dx, dy, dz))
    code = original.code if original is not None and original.code > 0 else 1
    try:
        quatern, qoffset, qfac, zooms = affine_qform(affine)
    except InvalidInputError:  # sheared: the sform alone holds it
        zx, zy, zz = reversed(geometry.spacing)
        return NiftiFrame(code, 0, rows, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, zx, zy, zz))
    return NiftiFrame(code, code, rows, quatern, qoffset, (qfac, *zooms))


FORMAT: Format = Format(
    name="nifti", description="NIfTI-1", suffixes=(".nii", ".nii.gz"),
    open=lambda path, budget: open_nifti(path, budget=budget), writer=create_nifti, writes=(".nii",),
    keeps=("spacing", "frame"),
)

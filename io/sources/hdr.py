"""The SDSC Mesh Viewer ``.hdr`` sidecar: a raw volume's (or a VOL file's) description.

One ``Key: value`` per line, ``#`` starts a comment line. Keys: ``Datafile``,
``Resolution`` (X Y Z), ``Spacing`` (X Y Z), ``VoxelType`` (``SCALAR``, ``RGB``,
``RGBA``, ``MULTI N``), ``FieldType`` (``BYTE`` = uint8, ``SHORT`` = int16, ``INT`` =
int32, ``FLOAT`` = float32), ``MinVal``, ``MaxVal``, ``ByteOrder`` (``MSB``, the
default, or ``LSB``), ``CoordSystem`` (``RIGHT_HANDED``, the default, or
``LEFT_HANDED``), ``SkipBytes``, and haarvol's own extension ``Order``: ``Z_FASTEST`` (the
default: the VOL family's order, X slowest) or ``X_FASTEST`` (Z slowest: a ``(z, y, x)``
array in C order, as ``numpy.ndarray.tofile`` writes it). Unknown keys, repeated keys and
malformed values are errors naming the line.

World frame: a ``.hdr`` names no anatomy, so its geometry is the unknown frame of the
spacing (:meth:`MeshHeader.geometry`); ``LEFT_HANDED`` index axes are the mirror image of
that frame, the Z axis (fastest in the file) pointing the other way. The writer records the
handedness of the geometry it is given the same way.

The data file is read in the VOL family's order (X slowest, Z fastest), as the toolkit's
own example (``SkipBytes: 18`` over a ``#VOLC`` file) implies, unless ``Order`` says
otherwise; data whose rows line up far better in the other order get a warning naming the key.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from haarvol.atomic import atomic_write_text
from haarvol.errors import FormatError, HaarvolWarning
from haarvol.io.sources.base import Format
from haarvol.io.sources.raw import RawVolumeWriter
from haarvol.volume.geometry import Geometry
from haarvol.volume.paged import LocalFile, PagedFile
from haarvol.volume.source import RawLayout, RawVolume

__all__ = ["MeshHeader", "HdrVolume", "read_hdr", "write_hdr", "open_hdr", "create_raw_with_header", "VOL_AXES",
           "FORMAT"]

# haarvol axis (z, y, x) -> file axis, for files stored X slowest and Z fastest.
VOL_AXES = (2, 1, 0)

FIELD_TYPES = {"BYTE": "u1", "SHORT": "i2", "INT": "i4", "FLOAT": "f4"}
VOXEL_TYPES = {"SCALAR": 1, "RGB": 3, "RGBA": 4}
_KEYS = ("Datafile", "Resolution", "Spacing", "VoxelType", "FieldType", "MinVal", "MaxVal",
         "ByteOrder", "CoordSystem", "SkipBytes", "Order")
C_ORDER_AXES = (0, 1, 2)  # Order: X_FASTEST, the file is (z, y, x) slowest first
_PLAUSIBILITY_BYTES = 4 << 20  # the start of the data the order check reads
MAX_HDR_BYTES = 1 << 16
_T = TypeVar("_T")


@dataclass(frozen=True)
class MeshHeader:
    """A parsed ``.hdr``; sizes and spacing are in the file's X Y Z order."""

    datafile: str
    resolution: tuple[int, int, int]
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    channels: int = 1
    voxel_type: str = "SCALAR"
    field_type: str = "BYTE"
    min_val: float | None = None
    max_val: float | None = None
    byte_order: str = "MSB"
    coord_system: str = "RIGHT_HANDED"
    skip_bytes: int = 0
    order: str = "Z_FASTEST"

    @property
    def layout(self) -> RawLayout:
        """Where the voxels lie in the data file, in the order ``Order`` names."""
        if self.order == "X_FASTEST":
            x, y, z = self.resolution
            return RawLayout(self.skip_bytes, (z, y, x), C_ORDER_AXES, self.dtype, self.channels)
        return RawLayout(self.skip_bytes, self.resolution, VOL_AXES, self.dtype, self.channels)

    @property
    def dtype(self) -> np.dtype[Any]:
        return np.dtype(FIELD_TYPES[self.field_type]).newbyteorder(">" if self.byte_order == "MSB" else "<")

    @property
    def zyx_spacing(self) -> tuple[float, float, float]:
        sx, sy, sz = self.spacing
        return (sz, sy, sx)

    @property
    def geometry(self) -> Geometry:
        """The unknown frame of the spacing, its Z axis mirrored where ``CoordSystem`` is ``LEFT_HANDED``."""
        words = f"hdr (CoordSystem {self.coord_system})"
        if self.coord_system == "RIGHT_HANDED":
            return Geometry.from_spacing(self.zyx_spacing, source_frame=words)
        sx, sy, sz = self.spacing
        return Geometry.from_nifti_affine(np.diag([sx, sy, -sz, 1.0]), "unknown", words)

    def to_text(self) -> str:
        voxel = f"MULTI {self.channels}" if self.voxel_type == "MULTI" else self.voxel_type
        lines = [
            "# SDSC Mesh Viewer header written by haarvol",
            f"Datafile: {self.datafile}",
            "Resolution: " + " ".join(str(n) for n in self.resolution),
            "Spacing: " + " ".join(repr(float(s)) for s in self.spacing),
            f"VoxelType: {voxel}",
            f"FieldType: {self.field_type}",
        ]
        if self.min_val is not None:
            lines.append(f"MinVal: {self.min_val!r}")
        if self.max_val is not None:
            lines.append(f"MaxVal: {self.max_val!r}")
        lines += [f"ByteOrder: {self.byte_order}", f"CoordSystem: {self.coord_system}", f"SkipBytes: {self.skip_bytes}"]
        if self.order != "Z_FASTEST":
            lines.append(f"Order: {self.order}")
        return "\n".join(lines) + "\n"

    @classmethod
    def parse(cls, text: str, name: str = "<hdr>") -> MeshHeader:
        values: dict[str, tuple[int, str]] = {}  # key: (line number, value)
        for number, raw in enumerate(text.splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            key, sep, value = line.partition(":")
            key, value = key.strip(), value.strip()
            canonical = next((k for k in _KEYS if k.lower() == key.lower()), None)
            if not sep or canonical is None:
                raise FormatError(f"{name}: line {number}: unknown key {key!r}; expected one of {', '.join(_KEYS)}")
            if canonical in values:
                raise FormatError(f"{name}: line {number}: {canonical} given twice "
                                  f"(first on line {values[canonical][0]})")
            values[canonical] = (number, value)
        for required in ("Datafile", "Resolution"):
            if required not in values:
                raise FormatError(f"{name}: the required key {required} is missing")

        def parsed(key: str, parse: Callable[[str], _T]) -> _T:
            number, value = values[key]
            try:
                return parse(value)
            except ValueError as exc:
                raise FormatError(f"{name}: line {number}: {key}: bad value {value!r}: {exc}") from None

        def optional(key: str, parse: Callable[[str], _T], default: _T) -> _T:
            return parsed(key, parse) if key in values else default

        voxel_type, channels = optional("VoxelType", _voxel_type, (cls.voxel_type, cls.channels))
        return cls(
            datafile=parsed("Datafile", _datafile),
            resolution=parsed("Resolution", _resolution),
            spacing=optional("Spacing", _spacing, cls.spacing),
            channels=channels,
            voxel_type=voxel_type,
            field_type=optional("FieldType", _one_of(*FIELD_TYPES), cls.field_type),
            min_val=optional("MinVal", _finite, cls.min_val),
            max_val=optional("MaxVal", _finite, cls.max_val),
            byte_order=optional("ByteOrder", _one_of("MSB", "LSB"), cls.byte_order),
            coord_system=optional("CoordSystem", _one_of("RIGHT_HANDED", "LEFT_HANDED"), cls.coord_system),
            skip_bytes=optional("SkipBytes", _skip_bytes, cls.skip_bytes),
            order=optional("Order", _one_of("Z_FASTEST", "X_FASTEST"), cls.order),
        )


# One parser per key: the value's text to its field, or a ValueError saying what was expected.

def _datafile(value: str) -> str:
    if not value:
        raise ValueError("empty file name")
    return value


def _resolution(value: str) -> tuple[int, int, int]:
    sizes = [int(w) for w in value.split()]
    if len(sizes) != 3 or any(n <= 0 for n in sizes):
        raise ValueError("three positive integers expected")
    x, y, z = sizes
    return x, y, z


def _spacing(value: str) -> tuple[float, float, float]:
    spacing = [float(w) for w in value.split()]
    if len(spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in spacing):
        raise ValueError("three finite numbers > 0 expected")
    x, y, z = spacing
    return x, y, z


def _voxel_type(value: str) -> tuple[str, int]:
    """The voxel type and its channel count."""
    upper = value.upper().split()
    if len(upper) == 1 and upper[0] in VOXEL_TYPES:
        return upper[0], VOXEL_TYPES[upper[0]]
    if len(upper) == 2 and upper[0] == "MULTI" and int(upper[1]) >= 1:
        return "MULTI", int(upper[1])
    raise ValueError("SCALAR, RGB, RGBA or MULTI N expected")


def _one_of(*choices: str) -> Callable[[str], str]:
    def parse(value: str) -> str:
        if value.upper() not in choices:
            raise ValueError(f"{', '.join(choices[:-1])} or {choices[-1]} expected")
        return value.upper()
    return parse


def _finite(value: str) -> float:
    number = float(value)
    if not math.isfinite(number):
        raise ValueError("a finite number expected")
    return number


def _skip_bytes(value: str) -> int:
    skip = int(value)
    if skip < 0:
        raise ValueError("a non-negative integer expected")
    return skip


def read_hdr(path: str | Path) -> MeshHeader:
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            raw = handle.read(MAX_HDR_BYTES + 1)
    except OSError as exc:
        raise FormatError(f"{path}: cannot read ({exc.strerror})") from exc
    if len(raw) > MAX_HDR_BYTES:
        raise FormatError(f"{path}: larger than {MAX_HDR_BYTES} bytes; not a Mesh Viewer header")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{path}: offset {exc.start}: not ASCII text; not a Mesh Viewer header") from None
    return MeshHeader.parse(text, str(path))


def write_hdr(path: str | Path, header: MeshHeader) -> None:
    atomic_write_text(path, header.to_text())


class HdrVolume(RawVolume):
    """The raw data a ``.hdr`` describes; ``header`` is that header, as parsed."""

    def __init__(self, path: Path, paged: PagedFile, layout: RawLayout, header: MeshHeader) -> None:
        super().__init__(paged, layout, dtype=header.dtype.newbyteorder("="), channels=header.channels,
                         spacing=header.zyx_spacing, format="hdr")
        self.name = str(path)  # the header, not the data file it names
        self.header = header

    @property
    def geometry(self) -> Geometry:
        return self.header.geometry


def open_hdr(path: str | Path, *, budget: int | None = None, page_size: int | None = None) -> HdrVolume:
    """Open the raw data a ``.hdr`` describes, lazily."""
    path = Path(path)
    header = read_hdr(path)
    data_path = (path.parent / header.datafile)
    layout = header.layout
    file = LocalFile(data_path)
    try:
        layout.check_fits(str(data_path), file.size(), exact=True)
    except FormatError:
        file.close()
        raise
    stat = data_path.stat()
    measured = _row_steps(str(data_path), stat.st_size, stat.st_mtime_ns, header)
    if measured is not None and measured[1] * 4 < measured[0]:
        other_order = "X_FASTEST" if header.order == "Z_FASTEST" else "Z_FASTEST"
        warnings.warn(HaarvolWarning(
            f"{path}: the data look stored in the other order (rows differ by {measured[0]:.3g} on average as read, "
            f"{measured[1]:.3g} read as Order: {other_order}); if the volume comes out scrambled, add the line "
            f"'Order: {other_order}' to the header"), stacklevel=2)
    return HdrVolume(path, PagedFile(file, budget=budget, page_size=page_size), layout, header)


@functools.lru_cache(maxsize=64)
def _row_steps(data_path: str, size: int, mtime_ns: int, header: MeshHeader) -> tuple[float, float] | None:
    """The mean step between neighbouring rows of the start of the data, read as the header
    says and in the other order (a C-order array described as VOL order comes out
    scrambled, with no error to say so); None where the two readings cannot differ. Once
    per file version (``size``, ``mtime_ns``) and process: an encode reopens its source per brick."""
    x, y, z = header.resolution
    if header.channels != 1 or x == z:  # the same row length either way: nothing to tell
        return None
    declared, other = (z, x) if header.order == "Z_FASTEST" else (x, z)
    plane = y * max(declared, other)
    count = min(_PLAUSIBILITY_BYTES // header.dtype.itemsize, x * y * z) // plane * plane
    if count == 0:
        return None
    with open(data_path, "rb") as handle:
        handle.seek(header.skip_bytes)
        samples = np.frombuffer(handle.read(count * header.dtype.itemsize), header.dtype).astype(np.float64)

    def row_step(row: int) -> float:
        rows = samples[: samples.size // (y * row) * (y * row)].reshape(-1, y, row)
        return float(np.mean(np.abs(np.diff(rows, axis=1)))) if rows.size else 0.0

    return row_step(declared), row_step(other)


def header_for(datafile: str, shape_zyx: tuple[int, ...], dtype: np.dtype[Any], spacing_zyx: tuple[float, float, float],
               *, skip_bytes: int = 0, geometry: Geometry | None = None) -> MeshHeader:
    """The header describing a ``(z, y, x[, c])`` volume stored in VOL order, with the
    handedness of ``geometry`` (right-handed if None)."""
    dt = np.dtype(dtype)
    field = next((k for k, v in FIELD_TYPES.items() if np.dtype(v) == dt.newbyteorder("=")), None)
    if field is None:
        raise FormatError(f"{datafile}: dtype {dt} has no Mesh Viewer FieldType (BYTE, SHORT, INT, FLOAT)")
    channels = shape_zyx[3] if len(shape_zyx) == 4 else 1
    voxel = {1: "SCALAR", 3: "RGB", 4: "RGBA"}.get(channels, "MULTI")
    z, y, x = shape_zyx[:3]
    dz, dy, dx = spacing_zyx
    order = "LSB" if dt.byteorder == "<" or (dt.byteorder in "=|" and np.little_endian and dt.itemsize > 1) else "MSB"
    return replace(MeshHeader(datafile, (x, y, z)), spacing=(dx, dy, dz), channels=channels, voxel_type=voxel,
                   field_type=field, byte_order=order, skip_bytes=skip_bytes,
                   coord_system="RIGHT_HANDED" if geometry is None or geometry.right_handed else "LEFT_HANDED")


def create_raw_with_header(path: Path, shape: tuple[int, ...], dtype: np.dtype[Any],
                           spacing: tuple[float, float, float], budget: int | None,
                           geometry: Geometry) -> RawVolumeWriter:
    """A writer of raw data in VOL order to ``path`` with suffix ``.raw``, described by the
    header ``path`` that is written after the data (with ``geometry``'s handedness)."""
    data_path = path.with_suffix(".raw")
    header = header_for(data_path.name, shape, dtype, spacing, geometry=geometry)  # validates the dtype
    layout = RawLayout(0, header.resolution, VOL_AXES, header.dtype, header.channels)
    return RawVolumeWriter(data_path, layout, b"", dtype=dtype, channels=header.channels, budget=budget, format="hdr",
                           sidecar=(path, header.to_text()))


FORMAT: Format = Format(
    name="hdr", description="Mesh Viewer header + raw data", suffixes=(".hdr",),
    open=lambda path, budget: open_hdr(path, budget=budget), writer=create_raw_with_header, writes=(".hdr",),
)

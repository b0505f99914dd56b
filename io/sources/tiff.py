"""Multi-page TIFF stacks (one page per z slice) through OpenImageIO, read lazily.

Page ``k`` is slice ``z = k``; a page's rows are ``y`` and its columns ``x``, so a stack
of ``n`` pages of ``w x h`` pixels with ``c`` channels has shape ``(n, h, w)`` (``c == 1``)
or ``(n, h, w, c)``. Every page must have the size, channel count and sample format of
the first. The dtype is the file's own sample format (uint8, uint16, float32, ...):
samples are returned as stored, never scaled. OpenImageIO is asked for raw colour and
unassociated alpha, so it neither converts CMYK nor premultiplies a stored alpha.

Spacing ``(dz, dy, dx)``: TIFF has no tag for the distance between pages, and its
XResolution/YResolution are mostly print densities (the 72 dpi many writers put in), so
plain resolution tags are not taken as voxel sizes: the spacing is ``(1, 1, 1)`` and the
tags are kept in :attr:`TiffStack.resolution`. A stack with an ImageJ description
(``ImageJ=...`` with ``unit=`` and ``spacing=``, as ImageJ/Fiji and
:func:`write_tiff_stack` write it) is calibrated: ``dx = 1/XResolution``,
``dy = 1/YResolution`` and ``dz = spacing``, converted to mm when ``unit`` is a length
(micron, nm, mm, cm, m, inch) and left in the file's unit otherwise.

Budgets: before any page is decoded, the bytes the pages declare (width x height x
samples) are checked against the file: uncompressed pages must fit in it, and compressed
ones must not declare more than their compression can inflate the file to
(:data:`MAX_RATIOS`; a TIFF bomb is refused here). A page larger than a quarter of the
memory budget is read in bands of whole strips (or rows of tiles) that fit that quarter,
only the bands a box needs; a page whose single strip or tile row exceeds the whole
budget cannot be read in pieces and is refused, naming its size and the budget. libtiff
decodes a strip into a buffer of its declared size, so no strip inflates past it.
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError, UnsupportedDtypeError
from haarvol.io.sources.base import Format, checked_spacing
from haarvol.io.sources.raw import AtomicWriter
from haarvol.volume.geometry import Geometry
from haarvol.volume.paged import default_budget

__all__ = ["TiffStack", "TiffStackWriter", "open_tiff_stack", "write_tiff_stack", "band_rows", "read_rows",
           "WRITE_DTYPES", "COMPRESSIONS", "MAX_RATIOS", "BAND_SHARE", "FORMAT"]

# OpenImageIO's names for its TypeDesc base types
_TYPES = {
    "uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2", "uint": "u4", "int": "i4",
    "uint64": "u8", "int64": "i8", "half": "f2", "float": "f4", "double": "f8",
}
_OIIO_NAMES = {np.dtype(code): name for name, code in _TYPES.items()}
# float16 is left out: OpenImageIO reads a half-float TIFF back as float32
WRITE_DTYPES = tuple(np.dtype(t) for t in ("u1", "i1", "u2", "i2", "u4", "i4", "f4", "f8"))
COMPRESSIONS = ("zip", "lzw", "none")  # lossless only
# the most that each compression (OpenImageIO's name) inflates its bytes by: deflate 258 bytes per
# 2 bits; LZW a 12-bit code per string of at most 4096 bytes; PackBits 128 bytes per 2. Others
# (zstd, JPEG...) have no useful bound: their pages are only read within the budget.
MAX_RATIOS = {"none": 1, "zip": 1032, "lzw": 4096, "packbits": 64}
# a page (or band of one) read at once holds at most this share of the memory budget
BAND_SHARE = 4
_MM_PER_UNIT = {
    "mm": 1.0, "millimeter": 1.0, "cm": 10.0, "centimeter": 10.0, "m": 1000.0, "meter": 1000.0,
    "micron": 1e-3, "um": 1e-3, "\u00b5m": 1e-3, "\\u00b5m": 1e-3, "microns": 1e-3, "nm": 1e-6,
    "inch": 25.4, "in": 25.4,
}


def _oiio() -> Any:
    try:
        import OpenImageIO
    except ImportError as exc:
        raise MissingDependencyError(f"TIFF stacks need OpenImageIO ({exc}): pip install haarvol[io]") from exc
    return OpenImageIO


class TiffStack:
    """A multi-page TIFF as a :class:`~haarvol.volume.source.VolumeSource`; see the module docs.

    The file stays open until :meth:`close`; ``pages_read`` counts decoded pages.
    """

    format = "tiff"

    def __init__(self, path: Path, image_input: Any, pages: int, spec: Any, oiio_format: Any, budget: int) -> None:
        self.name = str(path)
        self._input = image_input
        self._format = oiio_format
        self._lock = threading.Lock()  # an ImageInput reads one page at a time
        self.channels = int(spec.nchannels)
        self.dtype = np.dtype(_TYPES[str(oiio_format)])
        self.shape: tuple[int, ...] = (pages, int(spec.height), int(spec.width)) + (
            (self.channels,) if self.channels > 1 else ()
        )
        self.resolution = (
            spec.getattribute("XResolution"),
            spec.getattribute("YResolution"),
            spec.getattribute("ResolutionUnit"),
        )
        self.spacing = _spacing(path, spec)
        self.pages_read = 0
        # rows decoded at once: the whole page, or bands of whole strips within the budget
        self.band = band_rows(f"{path}: page 0", spec, self.dtype, budget, _decode_unit(spec))

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        """Decode pages ``start[0]..stop[0]-1`` and crop them to the box's rows and columns."""
        (z0, y0, x0), (z1, y1, x1) = tuple(start)[:3], tuple(stop)[:3]
        if not all(0 <= lo <= hi <= n for lo, hi, n in zip((z0, y0, x0), (z1, y1, x1), self.shape)):
            raise InvalidInputError(f"{self.name}: box {tuple(start)}..{tuple(stop)} is outside {self.shape[:3]}")
        out = np.empty((z1 - z0, y1 - y0, x1 - x0, self.channels), self.dtype)
        if out.size:
            with self._lock:
                if self._input is None:
                    raise InvalidInputError(f"{self.name}: the TIFF stack is closed")
                for k, page in enumerate(range(z0, z1)):
                    out[k] = read_rows(self._input, f"{self.name}: page {page}", page, (y0, y1, x0, x1), self.band,
                                       self.dtype, self._format)
                    self.pages_read += 1
        return out if self.channels > 1 else out[..., 0]

    def close(self) -> None:
        with self._lock:
            if self._input is not None:
                self._input.close()
                self._input = None

    def __repr__(self) -> str:
        return f"TiffStack({self.name!r}, shape={self.shape}, dtype={self.dtype})"


def _decode_unit(spec: Any) -> int:
    """The fewest rows of a TIFF page that libtiff decodes at once: a row of tiles, or a strip."""
    if spec.tile_width > 0:
        return int(spec.tile_height)
    rows = spec.getattribute("tiff:RowsPerStrip")
    return int(rows) if isinstance(rows, int) and rows > 0 else int(spec.height)


def band_rows(where: str, spec: Any, dtype: np.dtype[Any], budget: int, unit: int) -> int:
    """How many rows of an image of ``spec`` (decoded ``unit`` rows at a time) to read at once
    within ``budget``: all of them when the image fits :data:`BAND_SHARE`-th of it, else whole
    units that fit (at least one). An image whose single unit exceeds the whole budget is
    refused with a FormatError naming ``where``, its size and the budget."""
    height = int(spec.height)
    row_bytes = int(spec.width) * int(spec.nchannels) * dtype.itemsize
    image_bytes = height * row_bytes
    if image_bytes <= budget // BAND_SHARE:
        return height
    unit = min(max(1, unit), height)
    if unit * row_bytes > budget:
        whole = "as a whole" if unit == height else f"in pieces of {unit} rows ({unit * row_bytes} bytes)"
        raise FormatError(f"{where}: a slice of {image_bytes} bytes is larger than the memory budget of {budget} "
                          f"bytes, and its format decodes it {whole}: give a memory budget of at least "
                          f"{unit * row_bytes} bytes, or store it in smaller strips or tiles")
    return max(unit, budget // BAND_SHARE // row_bytes // unit * unit)


def read_rows(image: Any, where: str, subimage: int, box: tuple[int, int, int, int], band: int,
              dtype: np.dtype[Any], oiio_format: Any) -> NDArray[Any]:
    """Rows ``y0..y1`` and columns ``x0..x1`` (``box``) of ``subimage`` of the open ImageInput
    ``image``, ``(y1 - y0, x1 - x0, channels)``, decoded ``band`` rows at a time (the
    bands that hold the box; a ``band`` of the image's height reads it whole)."""
    y0, y1, x0, x1 = box
    spec = image.spec_dimensions(subimage, 0)
    height, width, channels = int(spec.height), int(spec.width), int(spec.nchannels)
    if band >= height:
        # whole pages: OpenImageIO 3.0-3.2 return garbage from read_scanlines on a row range
        # of a float64 TIFF that does not start at a strip
        pixels = image.read_image(subimage, 0, 0, channels, oiio_format)
        if pixels is None:
            raise FormatError(f"{where}: {image.geterror() or 'unreadable'}")
        return np.asarray(pixels).reshape(height, width, channels)[y0:y1, x0:x1]
    out = np.empty((y1 - y0, x1 - x0, channels), dtype)
    for b0 in range(y0 // band * band, y1, band):  # bands start at strips: see above
        b1 = min(b0 + band, height)
        pixels = image.read_scanlines(subimage, 0, b0, b1, 0, 0, channels, oiio_format)
        if pixels is None:
            raise FormatError(f"{where}: rows {b0}..{b1 - 1}: {image.geterror() or 'unreadable'}")
        lo, hi = max(y0, b0), min(y1, b1)
        out[lo - y0 : hi - y0] = np.asarray(pixels).reshape(b1 - b0, width, channels)[lo - b0 : hi - b0, x0:x1]
    return out


def open_tiff_stack(path: str | Path, *, budget: int | None = None) -> TiffStack:
    """Open a multi-page TIFF lazily; reads page headers only. ``budget`` (default
    :func:`~haarvol.volume.paged.default_budget`) bounds what a read decodes at once."""
    oiio = _oiio()
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    config = oiio.ImageSpec()
    config.attribute("oiio:RawColor", 1)
    config.attribute("oiio:UnassociatedAlpha", 1)
    image_input = oiio.ImageInput.open(str(path), config)
    if image_input is None:
        raise FormatError(f"{path}: not a readable TIFF: {oiio.geterror()}")
    try:
        if image_input.format_name() != "tiff":
            raise FormatError(f"{path}: not a TIFF (OpenImageIO reads it as {image_input.format_name()})")
        check_directory_chain(path)
        first = image_input.spec()
        _check_page(path, 0, first, first)
        inflated = _inflated_bytes(first)
        pages = 1
        while image_input.seek_subimage(pages, 0):
            _check_page(path, pages, image_input.spec(), first)
            inflated += _inflated_bytes(image_input.spec())
            pages += 1
        _check_page_count(path, pages, first, image_input.geterror())
        _check_declared_size(path, pages, first, inflated)
        return TiffStack(path, image_input, pages, first, first.format,
                         default_budget() if budget is None else budget)
    except BaseException:
        image_input.close()
        raise


def _check_page(path: Path, page: int, spec: Any, first: Any) -> None:
    described = f"{spec.width}x{spec.height} pixels, {spec.nchannels} channels of {spec.format}"
    if page == 0:
        if str(spec.format) not in _TYPES or len(spec.channelformats) > 0:
            raise FormatError(f"{path}: page 0: sample format {described} is not supported")
    elif (spec.width, spec.height, spec.nchannels, str(spec.format)) != (
        first.width, first.height, first.nchannels, str(first.format)
    ) or len(spec.channelformats) > 0:
        raise FormatError(
            f"{path}: page {page} is {described}; page 0 is "
            f"{first.width}x{first.height} pixels, {first.nchannels} channels of {first.format}"
        )
    if spec.deep or spec.depth != 1:
        raise FormatError(f"{path}: page {page}: deep or volumetric TIFF pages are not supported")


def _page_bytes(spec: Any) -> int:
    """The bytes a page declares: width x height x samples."""
    return int(spec.width) * int(spec.height) * int(spec.nchannels) * np.dtype(_TYPES[str(spec.format)]).itemsize


def _inflated_bytes(spec: Any) -> float:
    """The file bytes a page needs at the least: its declared bytes over its compression's
    :data:`MAX_RATIOS` (0 for a compression without a bound)."""
    ratio = MAX_RATIOS.get(str(spec.getattribute("compression") or "none").lower())
    return 0.0 if ratio is None else _page_bytes(spec) / ratio


def _check_declared_size(path: Path, pages: int, first: Any, least: float) -> None:
    """Refuse pages that declare more bytes than the file can hold, even compressed (a bomb)."""
    size = path.stat().st_size
    if least > size:
        raise FormatError(
            f"{path}: {pages} pages of {first.width}x{first.height} pixels, {first.nchannels} channels of "
            f"{first.format} ({_page_bytes(first)} bytes each, compression {first.getattribute('compression')}) need "
            f"at least {math.ceil(least)} bytes of file, the file has {size}: a truncated file or forged page sizes")


def check_directory_chain(path: Path) -> int:
    """Walk the TIFF's chain of page directories (classic and BigTIFF) and return the page
    count; a :class:`FormatError` for a directory that lies past the end of the file (a
    truncated stack), whatever libtiff version would otherwise just stop early."""
    size = path.stat().st_size
    with path.open("rb") as handle:
        header = handle.read(16)
        order = {b"II": "<", b"MM": ">"}.get(header[:2])
        if order is None or len(header) < 8:
            raise FormatError(f"{path}: offset 0: not a TIFF header (expected II or MM)")
        (version,) = struct.unpack(order + "H", header[2:4])
        big = version == 43
        if version not in (42, 43):
            raise FormatError(f"{path}: offset 2: TIFF version {version}, expected 42 or 43 (BigTIFF)")
        count_format, entry_bytes, pointer_format = ("Q", 20, "Q") if big else ("H", 12, "I")
        offset = struct.unpack(order + pointer_format, header[8:16] if big else header[4:8])[0]
        pages, seen = 0, set()
        while offset:
            if offset in seen:
                raise FormatError(f"{path}: page {pages}: its directory at offset {offset} loops back")
            seen.add(offset)
            count_bytes = struct.calcsize(count_format)
            if offset + count_bytes > size:
                raise FormatError(f"{path}: page {pages}: its directory at offset {offset} is past the end of the "
                                  f"{size}-byte file (is the file truncated?)")
            handle.seek(offset)
            (entries,) = struct.unpack(order + count_format, handle.read(count_bytes))
            end = offset + count_bytes + entries * entry_bytes + struct.calcsize(pointer_format)
            if end > size:
                raise FormatError(f"{path}: page {pages}: its directory ends at offset {end}, past the end of the "
                                  f"{size}-byte file (is the file truncated?)")
            handle.seek(end - struct.calcsize(pointer_format))
            (offset,) = struct.unpack(order + pointer_format, handle.read(struct.calcsize(pointer_format)))
            pages += 1
    return pages


def _check_page_count(path: Path, pages: int, first: Any, seek_error: str) -> None:
    """Refuse a stack that lost pages: libtiff's message for a page directory past the end
    of the file (seeking past the last page always leaves some message behind), or fewer
    pages than an ImageJ description counts."""
    if "Failed to read directory" in seek_error:
        raise FormatError(f"{path}: page {pages}: {seek_error.removeprefix('Err: ')} (is the file truncated?)")
    declared = _imagej_fields(first).get("images", "").strip()
    if declared.isdigit() and int(declared) != pages:
        raise FormatError(f"{path}: the ImageJ description counts images={declared}, the file holds {pages} "
                          "pages (is the file truncated?)")


def _imagej_fields(spec: Any) -> dict[str, str]:
    """The ``key=value`` lines of an ImageJ description, or nothing without one."""
    description = spec.getattribute("ImageDescription")
    if not isinstance(description, str) or not description.startswith("ImageJ="):
        return {}
    return dict(line.split("=", 1) for line in description.splitlines() if "=" in line)


def _spacing(path: Path, spec: Any) -> tuple[float, float, float]:
    fields = _imagej_fields(spec)
    if not fields:
        return (1.0, 1.0, 1.0)
    factor = _MM_PER_UNIT.get(fields.get("unit", "").strip().lower(), 1.0)

    def size(value: Any, invert: bool, name: str) -> float:
        if value is None:
            return 1.0
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise FormatError(f"{path}: {name} {value!r} is not a number") from None
        if not math.isfinite(number) or number <= 0:
            raise FormatError(f"{path}: {name} {value!r} must be positive")
        return (1.0 / number if invert else number) * factor

    # each field is positive; its voxel size in mm may still overflow to inf or underflow to 0
    return checked_spacing(
        (size(fields.get("spacing"), False, "ImageJ spacing"),
         size(spec.getattribute("YResolution"), True, "YResolution"),
         size(spec.getattribute("XResolution"), True, "XResolution")),
        f"{path}: voxel size in mm (ImageJ spacing, 1/YResolution, 1/XResolution)")


class TiffStackWriter(AtomicWriter):
    """A multi-page TIFF of a ``(z, y, x[, c])`` volume, written page by page (a
    :class:`~haarvol.io.sources.base.VolumeWriter`): ``write_box`` takes whole pages in
    order, one z slice each, lossless (see :data:`COMPRESSIONS`) in the volume's dtype (see
    :data:`WRITE_DTYPES`). ``spacing`` ``(dz, dy, dx)`` in mm is stored ImageJ-style so that
    :func:`open_tiff_stack` (and ImageJ) read it back. The file appears at ``path`` when
    every page is written and the writer is committed."""

    slab_axis = 0  # one page is one z slice

    def __init__(self, path: str | Path, shape: Sequence[int], dtype: DTypeLike, *, compression: str = "zip",
                 spacing: Sequence[float] | None = None) -> None:
        oiio = _oiio()
        path = Path(path)
        shape = tuple(int(n) for n in shape)
        if len(shape) not in (3, 4) or 0 in shape:
            raise InvalidInputError(f"{path}: expected a non-empty (z, y, x) or (z, y, x, c) array, got shape {shape}")
        given = np.dtype(dtype)
        self.dtype = given.newbyteorder("=")
        if self.dtype not in WRITE_DTYPES:
            raise UnsupportedDtypeError(
                f"{path}: cannot write {given} to TIFF; supported: " + ", ".join(str(t) for t in WRITE_DTYPES)
            )
        if compression not in COMPRESSIONS:
            raise InvalidInputError(f"{path}: compression {compression!r} is not one of {COMPRESSIONS} (lossless)")
        self.shape = shape
        depth, height, width = shape[:3]
        self._page_shape = (height, width, shape[3] if len(shape) == 4 else 1)
        spec = oiio.ImageSpec(width, height, self._page_shape[2], _OIIO_NAMES[self.dtype])
        spec.attribute("compression", compression)
        if spacing is not None:
            dz, dy, dx = checked_spacing(tuple(spacing), f"{path}: spacing", InvalidInputError)
            spec.attribute("ImageDescription",
                           f"ImageJ=1.11a\nimages={depth}\nslices={depth}\nunit=mm\nspacing={dz!r}\n")
            spec.attribute("XResolution", 1.0 / dx)
            spec.attribute("YResolution", 1.0 / dy)
            # OpenImageIO writes YResolution as XResolution * PixelAspectRatio, ignoring the above
            spec.attribute("PixelAspectRatio", dx / dy)
            spec.attribute("ResolutionUnit", "none")
        super().__init__(path)
        self._spec = spec
        self.pages_written = 0
        try:
            self._output = oiio.ImageOutput.create("tiff")
            if self._output is None:
                raise MissingDependencyError(f"OpenImageIO has no TIFF writer: {oiio.geterror()}; "
                                             "pip install haarvol[io]")
            self._closers.append(self._output.close)
            # success is judged by return values: libtiff leaves a spurious Exif message
            # in geterror() after every page even when the file is fine
            if not self._output.open(str(self._temp), [spec] * depth):
                raise FormatError(f"{path}: cannot create the TIFF: {self._output.geterror()}")
        except BaseException as exc:
            self.abort(exc)
            raise

    def write_box(self, start: Sequence[int], data: NDArray[Any]) -> None:
        """Write the pages ``start[0]..`` of ``data``, a ``(pages, y, x[, c])`` box that spans
        whole pages and starts at the next unwritten one."""
        height, width, channels = self._page_shape
        if tuple(start)[:3] != (self.pages_written, 0, 0) or tuple(data.shape[1:]) != self.shape[1:]:
            raise InvalidInputError(
                f"{self.path}: a TIFF stack is written in whole pages, in order: expected a box at "
                f"({self.pages_written}, 0, 0) of pages {self.shape[1:]}, got {tuple(data.shape)} at {tuple(start)}"
            )
        if self.pages_written + len(data) > self.shape[0]:
            raise InvalidInputError(f"{self.path}: pages {self.pages_written}..{self.pages_written + len(data) - 1} "
                                    f"go past the stack's {self.shape[0]}")
        for k in range(len(data)):
            page = self.pages_written
            if page and not self._output.open(str(self._temp), self._spec, "AppendSubimage"):
                raise FormatError(f"{self.path}: cannot start page {page}: {self._output.geterror()}")
            # (h, w, channels): OpenImageIO scrambles a 2-D array
            pixels = np.ascontiguousarray(data[k], dtype=self.dtype).reshape(height, width, channels)
            if not self._output.write_image(pixels):
                raise FormatError(f"{self.path}: writing page {page} failed: {self._output.geterror()}")
            self.pages_written += 1

    def _finish(self) -> None:
        if self.pages_written != self.shape[0]:
            raise InvalidInputError(f"{self.path}: {self.pages_written} of {self.shape[0]} pages written")
        if not self._output.close():
            raise FormatError(f"{self.path}: closing the TIFF failed: {self._output.geterror()}")

    def __enter__(self) -> TiffStackWriter:
        return self


def write_tiff_stack(
    path: str | Path,
    array: ArrayLike,
    *,
    compression: str = "zip",
    spacing: tuple[float, float, float] | None = None,
) -> Path:
    """Write a ``(z, y, x)`` or ``(z, y, x, c)`` array as a lossless multi-page TIFF (see
    :class:`TiffStackWriter`), written to a temporary file beside ``path`` and renamed over
    it only when complete.

    ``array`` is a numpy array or anything with ``shape``, ``dtype`` and basic slicing
    (a :class:`haarvol.volume.source.VolumeProxy` streams: one slice is read per page).
    """
    data: Any = array if hasattr(array, "shape") and hasattr(array, "dtype") else np.asarray(array)
    with TiffStackWriter(path, data.shape, data.dtype, compression=compression, spacing=spacing) as writer:
        for z in range(data.shape[0]):
            writer.write_box((z, 0, 0), data[z : z + 1])
    return Path(path)


def _create_writer(path: Path, shape: tuple[int, ...], dtype: np.dtype[Any], spacing: tuple[float, float, float],
                   budget: int | None, geometry: Geometry) -> TiffStackWriter:
    # one page at a time: no budget to share; TIFF has no world frame to keep
    return TiffStackWriter(path, shape, dtype, spacing=spacing)


FORMAT: Format = Format(
    name="tiff", description="multi-page TIFF stack, one page per z slice", suffixes=(".tif", ".tiff"),
    open=lambda path, budget: open_tiff_stack(path, budget=budget), writer=_create_writer, writes=(".tif", ".tiff"),
    extra="io",
)

"""A DICOM series as a lazy ``(z, y, x)`` source: a folder of slices, or one multi-frame file.

Opening reads headers only (``stop_before_pixels``); :meth:`DicomSeries.read_box`
decodes just the slices (or frames) in ``[z0, z1)``, one at a time, with pydicom.

Which files count, in a folder (subfolders are not searched):

* files that do not parse as DICOM Part 10 (no ``DICM`` prefix: text, thumbnails,
  ``.DS_Store``, raw datasets without file meta) are skipped, and so are DICOM objects
  that are not images: a ``DICOMDIR``, structured reports, presentation states. They
  are listed in :attr:`DicomSeries.skipped`. A file whose SOP class is an image but
  whose header has no Rows/Columns (a truncated slice) is refused, not skipped.
* a folder may hold several series (SeriesInstanceUID): :func:`list_series` lists them
  (number, description, modality, slices, rows x columns x slices), and ``series=`` (the
  command line's ``--series``) chooses one by SeriesNumber, SeriesInstanceUID or
  SeriesDescription, compared exactly; a choice that matches no series, or several, is
  refused with the candidates. Without ``series=`` a folder must hold one series, not
  counting series made only of localizers.
* localizers (scouts) are skipped, with one :class:`~haarvol.errors.HaarvolWarning` that
  names the files and why (:attr:`DicomSeries.localizers`): images whose ImageType holds
  LOCALIZER (unless the series holds nothing else), and single-frame images whose Rows,
  Columns or ImageOrientationPatient differ from the bulk of the series (more than half
  of its images) when the bulk alone is a consistent series. Otherwise slices that differ
  from the series are refused, the error naming them.
* the images read must agree on Rows, Columns, PixelSpacing, ImageOrientationPatient,
  SamplesPerPixel (1: colour is refused), BitsAllocated, BitsStored and PixelRepresentation.

Geometry: slices are sorted by their position along the slice normal (the cross product
of the row and column direction cosines of ImageOrientationPatient, dotted with
ImagePositionPatient), lowest first; ``z = 0`` is that slice. A row of a slice is ``y``
and a column ``x``, so ``spacing = (dz, PixelSpacing[0], PixelSpacing[1])`` (PixelSpacing
is row spacing, then column spacing). ``dz`` is the mean gap of the sorted positions,
which must be even (see :data:`SPACING_TOLERANCE`); a gap that is a multiple of the others
is reported as missing slices. Without PixelSpacing ``dy = dx = 1``; a PixelSpacing of 0
or less is refused. A lone slice, or a multi-frame file without per-frame positions
(frames then stay in file order), takes ``dz`` from SpacingBetweenSlices, else
SliceThickness (each skipped when 0, refused when negative), else 1. MONOCHROME1 is not
inverted: values are modality values, not display values.

World frame (:attr:`DicomSeries.geometry`, the conventions of :mod:`haarvol.volume.geometry`):
voxel ``(z, y, x)`` lies at ``P + z s + y dy c + x dx r`` in DICOM's patient frame LPS+,
given in RAS+ (X and Y negated; ``source_frame`` "DICOM LPS"): ``P`` is the
ImagePositionPatient of slice 0, ``r`` and ``c`` the row and column direction cosines of
ImageOrientationPatient (the directions in which x and y increase) and ``s = dz n`` the
step along the normal ``n = r x c``. Oblique orientations keep their full affine. Gantry
tilt (slice positions that also move within the slice plane, by more than 1% of the gap)
is not resampled: ``s`` is then the measured step from slice to slice, the affine is
sheared and ``dz`` is that step's length. Without ImageOrientationPatient the frame is
unknown (:meth:`~haarvol.volume.geometry.Geometry.from_spacing`); with it but without a
position (frames without per-frame positions) the origin is 0 and ``source_frame`` says so.

Values: RescaleSlope/RescaleIntercept (per slice, or per frame from the functional
groups) are applied. When every slope and intercept is an integer, the dtype is the
smallest integer dtype that holds the rescaled range of the stored bits (BitsStored,
signed when PixelRepresentation is 1), e.g. 12 unsigned bits with intercept -1024 give
int16; otherwise float32. Modality LUT sequences are not applied.

Sizes: before any pixel data is read, every image's Rows, Columns, SamplesPerPixel and
BitsAllocated must be positive, and the pixel data they declare (times NumberOfFrames) must
fit in the file for a native (uncompressed) transfer syntax; pydicom decodes a whole frame
at once, so a frame larger than the memory budget is refused, naming its size and the
budget, for every transfer syntax (decoders write into a buffer of the declared size, so
no compressed frame inflates past it).

A multi-frame file (e.g. Enhanced CT/MR) is read on its own: pass its path, or a folder
that holds it as its only image (of the chosen series). Frame geometry and rescale come
from the per-frame, then the shared functional groups, then the top-level attributes.
"""


from __future__ import annotations

import struct
import warnings
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, HaarvolWarning, InvalidInputError, MissingDependencyError
from haarvol.io.sources.base import Format, checked_spacing, integer_dtype_for
from haarvol.io.sources.dicom_deflate import is_deflated, read_deflated
from haarvol.io.sources.dicom_exam import (
    Images,
    SeriesInfo,
    check_uniform,
    choose_series,
    group_series,
    is_localizer,
    list_series,
    listed,
    scan_folder,
    without_localizers,
)
from haarvol.io.sources.dicom_slices import (
    SPACING_TOLERANCE,
    DicomSlice,
    file_label,
    first_item,
    float_tags,
    int_tag,
    pixel_format,
    require_pydicom,
    rescale_of,
    slice_directions,
    stack_order,
)
from haarvol.volume.geometry import Geometry
from haarvol.volume.paged import default_budget
from haarvol.volume.stats import dicom_hint

__all__ = ["DicomSeries", "SeriesInfo", "open_dicom_series", "list_series", "FORMAT"]


# what pydicom raises from a decoder on bad or unsupported pixel data
# what pydicom's decoders raise on malformed pixel data (struct.error: a truncated offset
# table, found by the random fuzz; zlib.error: a damaged deflate stream)
_DECODE_ERRORS = (ValueError, TypeError, AttributeError, KeyError, IndexError, RuntimeError, OSError, EOFError,
                  struct.error, zlib.error)


# the transfer syntaxes whose pixel data is stored as it is: Implicit VR, Explicit VR little and big endian
_NATIVE_SYNTAXES = ("1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2")


# the elements pydicom's pixel reader decodes, whichever comes first: float, double and integer pixel data
_PIXEL_TAGS = (0x7FE00008, 0x7FE00009, 0x7FE00010)


# DICOM's patient frame LPS+ to RAS+: X and Y change sign
_LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


class DicomSeries:
    """One DICOM series as a :class:`~haarvol.volume.source.VolumeSource` (see the module docs).

    ``slices`` are in z order; ``positions`` are their offsets along the slice normal in
    mm (``None`` where the files give none); ``decoded`` counts decoded slices; ``series``
    describes the series read; ``localizers`` names the files skipped as localizers, with why;
    ``modality_hint`` is its Modality tag (:func:`haarvol.volume.stats.dicom_hint`).
    """

    format = "dicom"
    channels = 1

    def __init__(
        self,
        name: str,
        slices: Sequence[DicomSlice],
        positions: Sequence[float] | None,
        spacing: tuple[float, float, float],
        geometry: Geometry,
        dtype: np.dtype[Any],
        series: SeriesInfo,
        skipped: Sequence[str],
        localizers: Sequence[str],
        pixel_array: Callable[..., NDArray[Any]],
    ) -> None:
        self.name = name
        self.slices = tuple(slices)
        self.positions = None if positions is None else tuple(positions)
        self.spacing = spacing
        self._geometry = geometry
        self.dtype = np.dtype(dtype)
        self.series = series
        self.skipped = tuple(skipped)
        self.localizers = tuple(localizers)
        self.shape: tuple[int, ...] = (len(self.slices), self.slices[0].rows, self.slices[0].columns)
        self.decoded = 0
        self._pixel_array = pixel_array

    @property
    def geometry(self) -> Geometry:
        """Where the voxels lie, in RAS+ millimetres (see the module docs)."""
        return self._geometry

    @property
    def modality_hint(self) -> str | None:
        return dicom_hint(self.series.modality)

    @property
    def series_uid(self) -> str:
        return self.series.uid

    @property
    def files(self) -> tuple[str, ...]:
        """The slice labels (file names, with the frame for a multi-frame file) in z order."""
        return tuple(s.label for s in self.slices)

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        """Decode slices ``start[0]..stop[0]-1`` and crop rows and columns to the box."""
        (z0, y0, x0), (z1, y1, x1) = tuple(start)[:3], tuple(stop)[:3]
        if not all(0 <= lo <= hi <= n for lo, hi, n in zip((z0, y0, x0), (z1, y1, x1), self.shape)):
            raise InvalidInputError(f"{self.name}: box {tuple(start)}..{tuple(stop)} is outside {self.shape}")
        out = np.empty((z1 - z0, y1 - y0, x1 - x0), self.dtype)
        integer = out.dtype.kind in "iu"
        for k, item in enumerate(self.slices[z0:z1]):
            crop = self._decode(item)[y0:y1, x0:x1]
            if integer:
                # exact: the dtype was chosen to hold every rescaled stored value
                out[k] = crop.astype(np.int64) * int(item.slope) + int(item.intercept)
            else:
                out[k] = crop.astype(np.float64) * item.slope + item.intercept
        return out

    def _decode(self, item: DicomSlice) -> NDArray[Any]:
        try:
            # a path, not a dataset: pydicom then reads only the one frame it decodes
            stored = self._pixel_array(str(item.path), index=item.frame)
        except FormatError as exc:  # haarvol's own checks before pydicom decodes: they name the file
            raise FormatError(f"{self.name}: {exc}") from None
        except _DECODE_ERRORS as exc:
            raise FormatError(f"{self.name}: {item.label}: cannot decode pixel data: {exc}") from exc
        self.decoded += 1
        if stored.shape != (item.rows, item.columns) or stored.dtype.kind not in "iu":
            raise FormatError(
                f"{self.name}: {item.label}: pixel data decodes to {stored.shape} {stored.dtype}, "
                f"expected ({item.rows}, {item.columns}) integers"
            )
        return stored

    def close(self) -> None:
        """Nothing to release: every read opens and closes its own file."""

    def __repr__(self) -> str:
        return f"DicomSeries({self.name!r}, shape={self.shape}, dtype={self.dtype}, spacing={self.spacing})"


def open_dicom_series(path: str | Path, series: str | int | None = None, *, budget: int | None = None
                      ) -> DicomSeries:
    """Open a DICOM series lazily: the one series of a folder (or a multi-frame file), or the
    series that ``series`` names by SeriesNumber, SeriesInstanceUID or SeriesDescription;
    ``budget`` (default :func:`~haarvol.volume.paged.default_budget`) bounds one frame."""
    pydicom = require_pydicom()
    path = Path(path)
    budget = default_budget() if budget is None else budget
    images, skipped = scan_folder(path, pydicom, budget)
    info, images, passed = choose_series(path, group_series(path, images), series, len(images))
    notes = [f"{other.label} ({len(other.files)} localizer files: {listed(other.files)})" for other in passed]
    localizers = [name for other in passed for name in other.files]
    tagged = [file.name for file, header in images if is_localizer(header)]
    if tagged and not info.localizer:  # a series of localizers only, chosen on purpose, is read as it is
        notes += [f"{name} (ImageType LOCALIZER)" for name in tagged]
        localizers += tagged
        images = [(file, header) for file, header in images if not is_localizer(header)]

    multi = [(f, h) for f, h in images if int_tag(h, "NumberOfFrames", 1, file_label(path, f)) > 1]
    if multi and len(images) > 1:
        raise FormatError(
            f"{path}: {len(multi)} multi-frame files among {len(images)} images ({multi[0][0].name}); "
            "haarvol reads one multi-frame file or a folder of single-frame slices"
        )
    for syntax in {str(header.file_meta.get("TransferSyntaxUID", "")) for _, header in images}:
        _check_decoder(path, images, syntax, pydicom.pixels.get_decoder)
    for file, header in images:
        _check_pixel_bytes(file_label(path, file), file, header, budget)

    slices, scouts = without_localizers(path, [item for file, header in images for item in _frames(path, file, header)])
    notes += [f"{item.label} ({why})" for item, why in scouts]
    localizers += [item.label for item, _ in scouts]
    check_uniform(path, slices)
    ordered, positions, dz = stack_order(path, slices, images[0][1])
    spacing, geometry = _world(path, ordered, dz)
    if notes:
        warnings.warn(HaarvolWarning(f"{path}: skipped localizer images: {'; '.join(notes)}"), stacklevel=2)
    deflated = {str(file) for file, header in images if is_deflated(header)}
    return DicomSeries(str(path), ordered, positions, spacing, geometry, _output_dtype(ordered), info, skipped,
                       localizers, _pixel_reader(pydicom, deflated, budget))


def _pixel_reader(pydicom: Any, deflated: set[str], budget: int) -> Callable[..., NDArray[Any]]:
    """``read(path, index=frame)``: pydicom's decoder, after a bounded inflate for the
    ``deflated`` files (:mod:`haarvol.io.sources.dicom_deflate`)."""

    checked: set[str] = set()

    def read(path: str, index: int | None = None) -> NDArray[Any]:
        if path not in deflated:
            if path not in checked:
                _check_fragments(Path(path), pydicom)
                checked.add(path)
            found: NDArray[Any] = pydicom.pixels.pixel_array(path, index=index)
            return found
        dataset = read_deflated(Path(path), Path(path).name, budget, pydicom, pixels=True)
        inflated: NDArray[Any] = pydicom.pixels.pixel_array(dataset, index=index)
        return inflated

    return read


def _check_fragments(path: Path, pydicom: Any) -> None:
    """Refuse encapsulated pixel data with a fragment longer than what the file holds after
    it: pydicom reads a fragment with one ``read(length)``, which allocates ``length``
    (up to 4 GiB) before it finds the file shorter. Reads the item headers only, found as
    pydicom's pixel reader finds them: the first pixel data element's header is 12 bytes
    (8 for implicit VR) whatever its VR and length say, and fragments follow it."""
    size = path.stat().st_size
    with open(path, "rb") as handle:
        try:
            pydicom.filereader.read_preamble(handle, True)
            meta = pydicom.filereader._read_file_meta_info(handle)  # noqa: SLF001 - no public reader gives the offset
            syntax = pydicom.uid.UID(str(meta.get("TransferSyntaxUID", "")))
            if not syntax or syntax in _NATIVE_SYNTAXES:
                return
            pydicom.filereader.read_dataset(handle, syntax.is_implicit_VR, syntax.is_little_endian,
                                            stop_when=lambda tag, vr, length: int(tag) in _PIXEL_TAGS)
        except Exception:  # the same parse fails in pydicom's reader, which names the damage
            return
        order: Literal["little", "big"] = "little" if syntax.is_little_endian else "big"
        handle.seek(8 if syntax.is_implicit_VR else 12, 1)
        while len(head := handle.read(8)) == 8:
            tag = int.from_bytes(head[:2], order) << 16 | int.from_bytes(head[2:4], order)
            length = int.from_bytes(head[4:], order)
            if tag != 0xFFFEE000:  # the sequence delimiter, or damage pydicom names
                return
            if length > size - handle.tell():
                raise FormatError(f"{path.name}: a pixel data fragment at offset {handle.tell() - 8} declares "
                                  f"{length} bytes; the file has {size - handle.tell()} after it (truncated or "
                                  "damaged)")
            handle.seek(length, 1)


def _check_decoder(path: Path, images: Images, syntax: str, get_decoder: Any) -> None:
    example = next(f.name for f, h in images if str(h.file_meta.get("TransferSyntaxUID", "")) == syntax)
    try:
        decoder = get_decoder(syntax)
    except (NotImplementedError, ValueError) as exc:
        raise FormatError(f"{path}: {example}: transfer syntax {syntax!r}: {exc}") from exc
    if not decoder.is_available:
        raise MissingDependencyError(
            f"{path}: {example}: decoding {decoder.UID.name} needs one of: "
            + "; ".join(decoder.missing_dependencies)
            + " (pip install haarvol[io] covers uncompressed, deflated and RLE DICOM)"
        )


def _check_pixel_bytes(label: str, file: Path, header: Any, budget: int) -> None:
    """Refuse an image whose declared pixel data cannot be in its file, or whose frame the
    budget cannot hold (see the module docs), before anything is read from its size."""
    fmt = pixel_format(header, label)
    frames = int_tag(header, "NumberOfFrames", 1, label)
    for keyword, value in (("Rows", fmt["rows"]), ("Columns", fmt["columns"]), ("SamplesPerPixel", fmt["samples"]),
                           ("BitsAllocated", fmt["bits_allocated"]), ("NumberOfFrames", frames)):
        if value < 1:
            raise FormatError(f"{label}: {keyword} {value}: expected a number >= 1")
    frame_bytes = -(-fmt["rows"] * fmt["columns"] * fmt["samples"] * fmt["bits_allocated"] // 8)
    described = (f"Rows {fmt['rows']} x Columns {fmt['columns']} x {fmt['samples']} samples of "
                 f"{fmt['bits_allocated']} bits")
    size = file.stat().st_size
    if str(header.file_meta.get("TransferSyntaxUID", "")) in _NATIVE_SYNTAXES and frames * frame_bytes > size:
        raise FormatError(f"{label}: {described} x {frames} frames declare {frames * frame_bytes} bytes of pixel "
                          f"data; the file has {size} bytes (a truncated file or wrong Rows/Columns)")
    if is_deflated(header) and frames * frame_bytes > budget:
        raise FormatError(f"{label}: {described} x {frames} frames declare {frames * frame_bytes} bytes of pixel "
                          f"data, more than the memory budget of {budget} bytes; a deflated file is inflated whole "
                          "to decode any frame of it")
    if frame_bytes > budget:
        raise FormatError(f"{label}: a frame of {described} is {frame_bytes} bytes, more than the memory budget of "
                          f"{budget} bytes; DICOM frames are decoded whole: give a budget of at least "
                          f"{frame_bytes} bytes")


def _frames(folder: Path, file: Path, header: Any) -> list[DicomSlice]:
    """The slices of one file: one per frame, or a single one (``frame=None``)."""
    label = file_label(folder, file)
    count = int_tag(header, "NumberOfFrames", 1, label)
    single = count == 1
    shared = first_item(header, "SharedFunctionalGroupsSequence")
    per_frame = header.get("PerFrameFunctionalGroupsSequence")
    if per_frame is not None and len(per_frame) != count:
        raise FormatError(f"{label}: {len(per_frame)} per-frame functional groups for {count} frames")
    fmt = pixel_format(header, label)
    slices = []
    for frame in range(count):
        groups = per_frame[frame] if per_frame is not None else None
        where = label if single else f"{label} frame {frame + 1}"

        def item(sequence: str, groups: Any = groups) -> Any:
            # the per-frame group overrides the shared one, which overrides the top level
            for source in (groups, shared):
                found = first_item(source, sequence)
                if found is not None:
                    return found
            return None

        measures = item("PixelMeasuresSequence")
        transform = item("PixelValueTransformationSequence")
        orientation = item("PlaneOrientationSequence")
        plane = item("PlanePositionSequence")
        slope, intercept = rescale_of(transform if transform is not None else header, where)
        pixel_spacing = float_tags(measures, "PixelSpacing", 2, where) or float_tags(header, "PixelSpacing", 2, where)
        if pixel_spacing is not None and min(pixel_spacing) <= 0:
            raise FormatError(f"{where}: PixelSpacing {list(pixel_spacing)}: expected two numbers > 0")
        slices.append(
            DicomSlice(
                label=file.name if single else f"{file.name} frame {frame + 1}",
                path=file,
                frame=None if single else frame,
                pixel_spacing=pixel_spacing,
                orientation=float_tags(orientation, "ImageOrientationPatient", 6, where)
                or float_tags(header, "ImageOrientationPatient", 6, where),
                # a top-level position is only the first frame's, so it serves single frames only
                position=float_tags(plane, "ImagePositionPatient", 3, where)
                or (float_tags(header, "ImagePositionPatient", 3, where) if single else None),
                slope=slope,
                intercept=intercept,
                **fmt,
            )
        )
    return slices


def _world(folder: Path, ordered: list[DicomSlice], dz: float) -> tuple[tuple[float, float, float], Geometry]:
    """The spacing and the geometry of the ordered slices, ``dz`` apart along the normal."""
    first, last = ordered[0], ordered[-1]
    dy, dx = first.pixel_spacing if first.pixel_spacing is not None else (1.0, 1.0)
    where = f"{folder}: spacing (slice gap, PixelSpacing)"
    # each part is checked where it is read; the slice gap may still overflow to inf
    spacing = checked_spacing((dz, dy, dx), where)
    if first.orientation is None:
        return spacing, Geometry.from_spacing(spacing, "DICOM (no ImageOrientationPatient)")
    row, column, normal = slice_directions(folder, first, first.orientation)
    step = dz * normal
    if len(ordered) > 1 and first.position is not None and last.position is not None:
        measured = (np.asarray(last.position) - np.asarray(first.position)) / (len(ordered) - 1)
        if np.linalg.norm(measured - (measured @ normal) * normal) > SPACING_TOLERANCE * dz:
            # gantry tilt: the voxels lie on a sheared grid, which the affine keeps
            step = measured
            spacing = checked_spacing((float(np.linalg.norm(measured)), dy, dx), where)
    lps = np.eye(4)
    lps[:3, 0], lps[:3, 1], lps[:3, 2] = step, dy * column, dx * row
    words = "DICOM LPS"
    if first.position is None:
        words += " (no ImagePositionPatient: origin 0)"
    else:
        lps[:3, 3] = first.position
    affine = tuple((a, b, c, d) for a, b, c, d in (_LPS_TO_RAS @ lps).tolist())
    return spacing, Geometry(affine, "RAS", words)


def _output_dtype(slices: Sequence[DicomSlice]) -> np.dtype[Any]:
    first = slices[0]
    bits = first.bits_stored
    low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if first.signed else (0, (1 << bits) - 1)
    pairs = {(s.slope, s.intercept) for s in slices}
    if not all(float(m).is_integer() and float(b).is_integer() for m, b in pairs):
        return np.dtype(np.float32)
    ends = [int(m) * v + int(b) for m, b in pairs for v in (low, high)]
    found = integer_dtype_for(min(ends), max(ends))
    # beyond 64-bit integers: only a float can hold the range
    return found if found is not None else np.dtype(np.float64)


# a folder is DICOM unless a format before this one in the table claims it
FORMAT: Format = Format(
    name="dicom", description="DICOM: a multi-frame file, or a folder of series (series= chooses one)",
    suffixes=(".dcm",), detect=Path.is_dir, extra="io", options=("series",),
    open=lambda path, budget, series=None: open_dicom_series(path, series, budget=budget),
)

"""A DICOM series as a lazy ``(z, y, x)`` source: a folder of slices, or one multi-frame file.

Opening reads headers only (``stop_before_pixels``); :meth:`DicomSeries.read_box`
decodes just the slices (or frames) in ``[z0, z1)``, one at a time, with pydicom.

Which files count, in a folder (subfolders are not searched):

* files that do not parse as DICOM Part 10 (no ``DICM`` prefix: text, thumbnails,
  ``.DS_Store``, raw datasets without file meta) are skipped, and so are DICOM objects
  that are not images: a ``DICOMDIR``, structured reports, presentation states. They
  are listed in :attr:`DicomSeries.skipped`. A file whose SOP class is an image but
  whose header has no Rows/Columns (a truncated slice) is refused, not skipped.
* all images must belong to one SeriesInstanceUID and agree on Rows, Columns,
  PixelSpacing, ImageOrientationPatient, SamplesPerPixel (1: colour is refused),
  BitsAllocated, BitsStored and PixelRepresentation.

Geometry: slices are sorted by their position along the slice normal (the cross product
of the row and column direction cosines of ImageOrientationPatient, dotted with
ImagePositionPatient), lowest first; ``z = 0`` is that slice. A row of a slice is ``y``
and a column ``x``, so ``spacing = (dz, PixelSpacing[0], PixelSpacing[1])`` (PixelSpacing
is row spacing, then column spacing). ``dz`` is the mean gap of the sorted positions,
which must be even (see :data:`SPACING_TOLERANCE`); a gap that is a multiple of the others
is reported as missing slices. Without PixelSpacing ``dy = dx = 1``; a PixelSpacing of 0
or less is refused. A lone slice, or a multi-frame file without per-frame positions
(frames then stay in file order), takes ``dz`` from SpacingBetweenSlices, else
SliceThickness (each skipped when 0, refused when negative), else 1. Gantry tilt (positions
that also move within the slice plane) is not corrected. MONOCHROME1 is not inverted:
values are modality values, not display values.

Values: RescaleSlope/RescaleIntercept (per slice, or per frame from the functional
groups) are applied. When every slope and intercept is an integer, the dtype is the
smallest integer dtype that holds the rescaled range of the stored bits (BitsStored,
signed when PixelRepresentation is 1), e.g. 12 unsigned bits with intercept -1024 give
int16; otherwise float32. Modality LUT sequences are not applied.

A multi-frame file (e.g. Enhanced CT/MR) is read on its own: pass its path, or a folder
that holds it as its only image. Frame geometry and rescale come from the per-frame,
then the shared functional groups, then the top-level attributes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError
from haarvol.io.sources.base import Format, checked_spacing

__all__ = ["DicomSeries", "open_dicom_series", "SPACING_TOLERANCE", "SPACING_TOLERANCE_MM", "FORMAT"]

# Slice positions are decimal strings (DS) that writers often round to 0.01 mm, and a
# missing slice shows as a deviation of a whole gap; 1% of the gap (at least 0.01 mm)
# absorbs the rounding yet still refuses variable-spacing acquisitions, whose gaps
# differ by far more, instead of silently stretching them onto a regular grid.
SPACING_TOLERANCE = 0.01
SPACING_TOLERANCE_MM = 0.01
# ImageOrientationPatient cosines are DS too; 1e-4 is about 0.006 degrees.
_ORIENTATION_TOLERANCE = 1e-4
_PIXEL_SPACING_RTOL = 1e-4
_DICOMDIR_SOP_CLASS = "1.2.840.10008.1.3.10"
_INTEGER_DTYPES = tuple(np.dtype(t) for t in ("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8"))
# what pydicom raises from a decoder on bad or unsupported pixel data
_DECODE_ERRORS = (ValueError, TypeError, AttributeError, KeyError, IndexError, RuntimeError, OSError, EOFError)


@dataclass(frozen=True)
class _Slice:
    """One 2-D image of the series: a single-frame file, or one frame of a multi-frame file."""

    label: str
    path: Path
    frame: int | None
    rows: int
    columns: int
    pixel_spacing: tuple[float, float] | None
    orientation: tuple[float, ...] | None
    position: tuple[float, ...] | None
    samples: int
    bits_allocated: int
    bits_stored: int
    signed: bool
    slope: float
    intercept: float


class DicomSeries:
    """One DICOM series as a :class:`~haarvol.volume.source.VolumeSource` (see the module docs).

    ``slices`` are in z order; ``positions`` are their offsets along the slice normal in
    mm (``None`` where the files give none); ``decoded`` counts decoded slices.
    """

    format = "dicom"
    channels = 1

    def __init__(
        self,
        name: str,
        slices: Sequence[_Slice],
        positions: Sequence[float] | None,
        spacing: tuple[float, float, float],
        dtype: np.dtype[Any],
        series_uid: str,
        skipped: Sequence[str],
        pixel_array: Callable[..., NDArray[Any]],
    ) -> None:
        self.name = name
        self.slices = tuple(slices)
        self.positions = None if positions is None else tuple(positions)
        self.spacing = spacing
        self.dtype = np.dtype(dtype)
        self.series_uid = series_uid
        self.skipped = tuple(skipped)
        self.shape: tuple[int, ...] = (len(self.slices), self.slices[0].rows, self.slices[0].columns)
        self.decoded = 0
        self._pixel_array = pixel_array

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

    def _decode(self, item: _Slice) -> NDArray[Any]:
        try:
            # a path, not a dataset: pydicom then reads only the one frame it decodes
            stored = self._pixel_array(str(item.path), index=item.frame)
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


def open_dicom_series(path: str | Path) -> DicomSeries:
    """Open a folder holding one DICOM series (or one multi-frame DICOM file) lazily."""
    try:
        import pydicom
        from pydicom.errors import InvalidDicomError
        from pydicom.pixels import get_decoder, pixel_array  # type: ignore[attr-defined]  # not in its __all__
    except ImportError as exc:
        raise MissingDependencyError(
            f"reading DICOM needs pydicom >= 3.0 ({exc}): pip install haarvol[io]"
        ) from exc

    path = Path(path)
    if path.is_dir():
        candidates = sorted(p for p in path.iterdir() if p.is_file())
    elif path.is_file():
        candidates = [path]
    else:
        raise FormatError(f"{path}: no such file or folder")

    images: list[tuple[Path, Any]] = []
    skipped: list[str] = []
    for file in candidates:
        try:
            header = pydicom.dcmread(file, stop_before_pixels=True)
        except InvalidDicomError:
            if file == path:
                raise FormatError(f"{path}: not a DICOM file (no 'DICM' prefix)") from None
            skipped.append(file.name)
            continue
        except Exception as exc:  # pydicom reports a corrupt header with many exception types
            raise FormatError(f"{path}: {file.name}: unreadable DICOM header: {exc}") from exc
        sop_class = header.file_meta.get("MediaStorageSOPClassUID") or header.get("SOPClassUID") or ""
        sop_name = str(getattr(sop_class, "name", ""))
        if "Rows" in header and "Columns" in header and sop_class != _DICOMDIR_SOP_CLASS:
            images.append((file, header))
        elif "Image Storage" in sop_name:
            raise FormatError(
                f"{path}: {file.name}: {sop_name} without Rows/Columns (truncated header?)"
            )
        else:
            skipped.append(file.name)

    if not images:
        note = f" (skipped {len(skipped)} non-image or non-DICOM files)" if skipped else ""
        raise FormatError(f"{path}: no DICOM images found{note}")

    series: dict[str, list[str]] = {}
    for file, header in images:
        series.setdefault(str(header.get("SeriesInstanceUID", "")) or "<no SeriesInstanceUID>", []).append(file.name)
    if len(series) > 1:
        listing = "; ".join(f"{uid}: {len(names)} files (e.g. {names[0]})" for uid, names in series.items())
        raise FormatError(f"{path}: {len(images)} images from {len(series)} series, expected one: {listing}")

    multi = [(f, h) for f, h in images if _int(h, "NumberOfFrames", 1, f"{path}: {f.name}") > 1]
    if multi and len(images) > 1:
        raise FormatError(
            f"{path}: {len(multi)} multi-frame files among {len(images)} images ({multi[0][0].name}); "
            "haarvol reads one multi-frame file or a folder of single-frame slices"
        )
    for syntax in {str(header.file_meta.get("TransferSyntaxUID", "")) for _, header in images}:
        _check_decoder(path, images, syntax, get_decoder)

    slices = [item for file, header in images for item in _frames(path, file, header)]
    _check_uniform(path, slices)
    ordered, positions, dz = _order(path, slices, images[0][1])
    first = ordered[0]
    dy, dx = first.pixel_spacing if first.pixel_spacing is not None else (1.0, 1.0)
    # each part is checked where it is read; the slice gap may still overflow to inf
    spacing = checked_spacing((dz, dy, dx), f"{path}: spacing (slice gap, PixelSpacing)")
    return DicomSeries(
        str(path),
        ordered,
        positions,
        spacing,
        _output_dtype(ordered),
        next(iter(series)),
        skipped,
        pixel_array,
    )


def _check_decoder(path: Path, images: list[tuple[Path, Any]], syntax: str, get_decoder: Any) -> None:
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


def _int(ds: Any, keyword: str, default: int | None, label: str) -> int:
    value = ds.get(keyword)
    if value is None or value == "":
        if default is None:
            raise FormatError(f"{label}: {keyword} is missing")
        return default
    try:
        return int(value)
    except (TypeError, ValueError):
        raise FormatError(f"{label}: {keyword} {value!r} is not an integer") from None


@overload
def _floats(ds: Any, keyword: str, count: Literal[1], label: str) -> tuple[float] | None: ...


@overload
def _floats(ds: Any, keyword: str, count: Literal[2], label: str) -> tuple[float, float] | None: ...


@overload
def _floats(ds: Any, keyword: str, count: int, label: str) -> tuple[float, ...] | None: ...


def _floats(ds: Any, keyword: str, count: int, label: str) -> tuple[float, ...] | None:
    """The ``count`` finite numbers of ``keyword`` in ``ds``, or None where it is absent or empty."""
    if ds is None or keyword not in ds or ds[keyword].value in (None, ""):
        return None
    value = ds[keyword].value
    try:
        items = value if isinstance(value, Sequence) and not isinstance(value, str) else [value]
        numbers = tuple(float(v) for v in items)
    except (TypeError, ValueError):
        raise FormatError(f"{label}: {keyword} {value!r} is not numeric") from None
    if len(numbers) != count or not all(math.isfinite(v) for v in numbers):
        raise FormatError(f"{label}: {keyword} {list(numbers)} must be {count} finite numbers")
    return numbers


def _rescale(ds: Any, label: str) -> tuple[float, float]:
    slope = _floats(ds, "RescaleSlope", 1, label)
    intercept = _floats(ds, "RescaleIntercept", 1, label)
    slope_value = 1.0 if slope is None else slope[0]
    if slope_value == 0:
        raise FormatError(f"{label}: RescaleSlope is 0")
    return slope_value, 0.0 if intercept is None else intercept[0]


def _pixel_format(header: Any, label: str) -> dict[str, Any]:
    return {
        "rows": _int(header, "Rows", None, label),
        "columns": _int(header, "Columns", None, label),
        "samples": _int(header, "SamplesPerPixel", 1, label),
        "bits_allocated": _int(header, "BitsAllocated", None, label),
        "bits_stored": _int(header, "BitsStored", _int(header, "BitsAllocated", None, label), label),
        "signed": _int(header, "PixelRepresentation", 0, label) == 1,
    }


def _frames(folder: Path, file: Path, header: Any) -> list[_Slice]:
    """The slices of one file: one per frame, or a single one (``frame=None``)."""
    label = _where(folder, file)
    count = _int(header, "NumberOfFrames", 1, label)
    single = count == 1
    shared = _first_item(header, "SharedFunctionalGroupsSequence")
    per_frame = header.get("PerFrameFunctionalGroupsSequence")
    if per_frame is not None and len(per_frame) != count:
        raise FormatError(f"{label}: {len(per_frame)} per-frame functional groups for {count} frames")
    fmt = _pixel_format(header, label)
    slices = []
    for frame in range(count):
        groups = per_frame[frame] if per_frame is not None else None
        where = label if single else f"{label} frame {frame + 1}"

        def item(sequence: str, groups: Any = groups) -> Any:
            # the per-frame group overrides the shared one, which overrides the top level
            for source in (groups, shared):
                found = _first_item(source, sequence)
                if found is not None:
                    return found
            return None

        measures = item("PixelMeasuresSequence")
        transform = item("PixelValueTransformationSequence")
        orientation = item("PlaneOrientationSequence")
        plane = item("PlanePositionSequence")
        slope, intercept = _rescale(transform if transform is not None else header, where)
        pixel_spacing = _floats(measures, "PixelSpacing", 2, where) or _floats(header, "PixelSpacing", 2, where)
        if pixel_spacing is not None and min(pixel_spacing) <= 0:
            raise FormatError(f"{where}: PixelSpacing {list(pixel_spacing)}: expected two numbers > 0")
        slices.append(
            _Slice(
                label=file.name if single else f"{file.name} frame {frame + 1}",
                path=file,
                frame=None if single else frame,
                pixel_spacing=pixel_spacing,
                orientation=_floats(orientation, "ImageOrientationPatient", 6, where)
                or _floats(header, "ImageOrientationPatient", 6, where),
                # a top-level position is only the first frame's, so it serves single frames only
                position=_floats(plane, "ImagePositionPatient", 3, where)
                or (_floats(header, "ImagePositionPatient", 3, where) if single else None),
                slope=slope,
                intercept=intercept,
                **fmt,
            )
        )
    return slices


def _first_item(ds: Any, keyword: str) -> Any:
    if ds is None or keyword not in ds:
        return None
    sequence = ds[keyword].value
    return sequence[0] if sequence else None


def _check_uniform(folder: Path, slices: list[_Slice]) -> None:
    first = slices[0]
    checks: list[tuple[str, str, Callable[[Any, Any], bool]]] = [
        ("rows", "Rows", lambda a, b: a == b),
        ("columns", "Columns", lambda a, b: a == b),
        ("samples", "SamplesPerPixel", lambda a, b: a == b),
        ("bits_allocated", "BitsAllocated", lambda a, b: a == b),
        ("bits_stored", "BitsStored", lambda a, b: a == b),
        ("signed", "PixelRepresentation (signed)", lambda a, b: a == b),
        ("pixel_spacing", "PixelSpacing", lambda a, b: _close(a, b, rtol=_PIXEL_SPACING_RTOL, atol=0.0)),
        ("orientation", "ImageOrientationPatient", lambda a, b: _close(a, b, rtol=0.0, atol=_ORIENTATION_TOLERANCE)),
    ]
    for attribute, keyword, same in checks:
        reference = getattr(first, attribute)
        for other in slices[1:]:
            value = getattr(other, attribute)
            if not same(reference, value):
                raise FormatError(
                    f"{folder}: {keyword} differs between slices: {_show(reference)} in {first.label}, "
                    f"{_show(value)} in {other.label}"
                )
    if first.samples != 1:
        raise FormatError(f"{folder}: {first.label}: SamplesPerPixel {first.samples}; only greyscale is supported")
    if first.bits_allocated not in (8, 16, 32) or not 1 <= first.bits_stored <= first.bits_allocated:
        raise FormatError(
            f"{folder}: {first.label}: BitsAllocated {first.bits_allocated} / BitsStored {first.bits_stored} "
            "is not supported (8, 16 or 32 bits allocated)"
        )


def _close(a: tuple[float, ...] | None, b: tuple[float, ...] | None, *, rtol: float, atol: float) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.allclose(a, b, rtol=rtol, atol=atol))


def _show(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return str(value)


def _order(folder: Path, slices: list[_Slice], header: Any) -> tuple[list[_Slice], list[float] | None, float]:
    """Sort by position along the normal; return slices, positions and dz."""
    if len(slices) == 1 or (slices[0].frame is not None and all(s.position is None for s in slices)):
        return slices, None, _nominal_dz(header, _where(folder, slices[0].path))
    for item in slices:
        for attribute, keyword in (("position", "ImagePositionPatient"), ("orientation", "ImageOrientationPatient")):
            if getattr(item, attribute) is None:
                raise FormatError(f"{folder}: {item.label}: {keyword} is missing; cannot order the slices")
    cosines = np.asarray(slices[0].orientation, dtype=np.float64)
    normal = np.cross(cosines[:3], cosines[3:])
    if not 0.9 < np.linalg.norm(normal) < 1.1:
        raise FormatError(
            f"{folder}: {slices[0].label}: ImageOrientationPatient {_show(slices[0].orientation)} "
            "is not two orthogonal unit vectors"
        )
    keyed = sorted(((float(normal @ np.asarray(s.position)), s) for s in slices), key=lambda pair: pair[0])
    positions = [p for p, _ in keyed]
    ordered = [s for _, s in keyed]
    gaps = np.diff(positions)
    step = float(gaps.min())
    if step <= SPACING_TOLERANCE_MM:
        at = int(gaps.argmin())
        raise FormatError(
            f"{folder}: {ordered[at].label} and {ordered[at + 1].label} lie at the same position "
            f"{positions[at]:.4f} mm along the slice normal (several echoes, phases or times in one series?)"
        )
    # the smallest gap is the true one when slices are missing, so measure against it
    tolerance = max(SPACING_TOLERANCE * step, SPACING_TOLERANCE_MM)
    for at, gap in enumerate(gaps):
        if abs(gap - step) > tolerance:
            ratio = gap / step
            hint = (
                f"; about {round(ratio) - 1} slice(s) missing"
                if round(ratio) >= 2 and abs(ratio - round(ratio)) < 0.1
                else ""
            )
            raise FormatError(
                f"{folder}: uneven slice spacing: gap of {gap:.4f} mm between {ordered[at].label} "
                f"and {ordered[at + 1].label} (z {at} and {at + 1}), expected {step:.4f} mm "
                f"within {tolerance:.4f} mm{hint}"
            )
    return ordered, positions, (positions[-1] - positions[0]) / (len(positions) - 1)


def _where(folder: Path, file: Path) -> str:
    """How errors name ``file`` of the series opened as ``folder`` (which may be that file)."""
    return f"{folder}: {file.name}" if folder != file else str(file)


def _nominal_dz(header: Any, where: str) -> float:
    shared = _first_item(_first_item(header, "SharedFunctionalGroupsSequence"), "PixelMeasuresSequence")
    for source in (shared, header):
        for keyword in ("SpacingBetweenSlices", "SliceThickness"):
            value = _floats(source, keyword, 1, where)
            if value is not None and value[0] < 0:
                raise FormatError(f"{where}: {keyword} {value[0]:g}: expected a number > 0 (or 0 for none)")
            if value is not None and value[0] > 0:
                return value[0]
    return 1.0


def _output_dtype(slices: Sequence[_Slice]) -> np.dtype[Any]:
    first = slices[0]
    bits = first.bits_stored
    low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if first.signed else (0, (1 << bits) - 1)
    pairs = {(s.slope, s.intercept) for s in slices}
    if not all(float(m).is_integer() and float(b).is_integer() for m, b in pairs):
        return np.dtype(np.float32)
    ends = [int(m) * v + int(b) for m, b in pairs for v in (low, high)]
    lo, hi = min(ends), max(ends)
    for dtype in _INTEGER_DTYPES:
        info = np.iinfo(dtype)
        if info.min <= lo and hi <= info.max:
            return dtype
    return np.dtype(np.float64)  # beyond 64-bit integers: only a float can hold the range


# a folder is DICOM unless a format before this one in the table claims it
FORMAT: Format = Format(
    name="dicom", description="DICOM: a multi-frame file, or a folder holding one series", suffixes=(".dcm",),
    detect=Path.is_dir, open=lambda path, budget: open_dicom_series(path), extra="io",
)

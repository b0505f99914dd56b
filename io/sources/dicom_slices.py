"""One DICOM image as the series reader sees it: its tags read with checks (sizes, spacings,
rescale, pixel format), and the place of each slice in the stack (its directions and order)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, MissingDependencyError


@dataclass(frozen=True)
class DicomSlice:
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


def require_pydicom() -> Any:
    """pydicom with its ``pixels`` and ``errors`` modules, or the error that names the extra."""
    try:
        import pydicom
        import pydicom.errors
        import pydicom.pixels
    except ImportError as exc:
        raise MissingDependencyError(
            f"reading DICOM needs pydicom >= 3.0 ({exc}): pip install haarvol[io]"
        ) from exc
    return pydicom


def int_tag(ds: Any, keyword: str, default: int | None, label: str) -> int:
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
def float_tags(ds: Any, keyword: str, count: Literal[1], label: str) -> tuple[float] | None: ...


@overload
def float_tags(ds: Any, keyword: str, count: Literal[2], label: str) -> tuple[float, float] | None: ...


@overload
def float_tags(ds: Any, keyword: str, count: int, label: str) -> tuple[float, ...] | None: ...


def float_tags(ds: Any, keyword: str, count: int, label: str) -> tuple[float, ...] | None:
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


def rescale_of(ds: Any, label: str) -> tuple[float, float]:
    slope = float_tags(ds, "RescaleSlope", 1, label)
    intercept = float_tags(ds, "RescaleIntercept", 1, label)
    slope_value = 1.0 if slope is None else slope[0]
    if slope_value == 0:
        raise FormatError(f"{label}: RescaleSlope is 0")
    return slope_value, 0.0 if intercept is None else intercept[0]


def pixel_format(header: Any, label: str) -> dict[str, Any]:
    return {
        "rows": int_tag(header, "Rows", None, label),
        "columns": int_tag(header, "Columns", None, label),
        "samples": int_tag(header, "SamplesPerPixel", 1, label),
        "bits_allocated": int_tag(header, "BitsAllocated", None, label),
        "bits_stored": int_tag(header, "BitsStored", int_tag(header, "BitsAllocated", None, label), label),
        "signed": int_tag(header, "PixelRepresentation", 0, label) == 1,
    }


def first_item(ds: Any, keyword: str) -> Any:
    if ds is None or keyword not in ds:
        return None
    sequence = ds[keyword].value
    return sequence[0] if sequence else None


def same_value(a: Any, b: Any) -> bool:
    return bool(a == b)


def same_orientation(a: tuple[float, ...] | None, b: tuple[float, ...] | None) -> bool:
    return close_enough(a, b, rtol=0.0, atol=ORIENTATION_TOLERANCE)


def same_pixel_spacing(a: tuple[float, ...] | None, b: tuple[float, ...] | None) -> bool:
    return close_enough(a, b, rtol=PIXEL_SPACING_RTOL, atol=0.0)


def close_enough(a: tuple[float, ...] | None, b: tuple[float, ...] | None, *, rtol: float, atol: float) -> bool:
    if a is None or b is None:
        return a is b
    return bool(np.allclose(a, b, rtol=rtol, atol=atol))


def shown(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return "[" + ", ".join(f"{v:g}" for v in value) + "]"
    return str(value)


def file_label(folder: Path, file: Path) -> str:
    """How errors name ``file`` of the series opened as ``folder`` (which may be that file)."""
    return f"{folder}: {file.name}" if folder != file else str(file)


# ImageOrientationPatient cosines are DS too; 1e-4 is about 0.006 degrees.
ORIENTATION_TOLERANCE = 1e-4


PIXEL_SPACING_RTOL = 1e-4


def slice_directions(folder: Path, item: DicomSlice, orientation: tuple[float, ...]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The unit row, column and normal directions of ``orientation`` (``item``'s), in LPS."""
    cosines = np.asarray(orientation, dtype=np.float64)
    row, column = cosines[:3], cosines[3:]
    normal = np.cross(row, column)
    if not 0.9 < np.linalg.norm(normal) < 1.1:
        raise FormatError(
            f"{folder}: {item.label}: ImageOrientationPatient {shown(orientation)} "
            "is not two orthogonal unit vectors"
        )
    unit: list[NDArray[np.float64]] = [v / np.linalg.norm(v) for v in (row, column, normal)]
    return unit[0], unit[1], unit[2]


def stack_order(folder: Path, slices: list[DicomSlice], header: Any
                ) -> tuple[list[DicomSlice], list[float] | None, float]:
    """Sort by position along the normal; return slices, positions and dz."""
    if len(slices) == 1 or (slices[0].frame is not None and all(s.position is None for s in slices)):
        return slices, None, nominal_dz(header, file_label(folder, slices[0].path))
    for item in slices:
        for attribute, keyword in (("position", "ImagePositionPatient"), ("orientation", "ImageOrientationPatient")):
            if getattr(item, attribute) is None:
                raise FormatError(f"{folder}: {item.label}: {keyword} is missing; cannot order the slices")
    assert slices[0].orientation is not None  # checked above
    _, _, normal = slice_directions(folder, slices[0], slices[0].orientation)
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


def nominal_dz(header: Any, where: str) -> float:
    shared = first_item(first_item(header, "SharedFunctionalGroupsSequence"), "PixelMeasuresSequence")
    for source in (shared, header):
        for keyword in ("SpacingBetweenSlices", "SliceThickness"):
            value = float_tags(source, keyword, 1, where)
            if value is not None and value[0] < 0:
                raise FormatError(f"{where}: {keyword} {value[0]:g}: expected a number > 0 (or 0 for none)")
            if value is not None and value[0] > 0:
                return value[0]
    return 1.0


# Slice positions are decimal strings (DS) that writers often round to 0.01 mm, and a
# missing slice shows as a deviation of a whole gap; 1% of the gap (at least 0.01 mm)
# absorbs the rounding yet still refuses variable-spacing acquisitions, whose gaps
# differ by far more, instead of silently stretching them onto a regular grid. The same
# 1% of the gap tells gantry tilt from rounding of the in-plane position.
SPACING_TOLERANCE = 0.01


SPACING_TOLERANCE_MM = 0.01

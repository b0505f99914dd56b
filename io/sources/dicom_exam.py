"""A folder as an exam: its images grouped into series, one series chosen (by number, UID or
description), localizers set aside, and the rest checked to be one uniform stack."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.dicom_deflate import is_deflated, read_deflated
from haarvol.io.sources.dicom_slices import (
    DicomSlice,
    file_label,
    int_tag,
    require_pydicom,
    same_orientation,
    same_pixel_spacing,
    same_value,
    shown,
    stack_order,
)
from haarvol.volume.paged import default_budget


@dataclass(frozen=True)
class SeriesInfo:
    """One series of a DICOM folder, as :func:`list_series` lists it.

    ``slices`` counts its 2-D images (a multi-frame file's frames); ``size`` is ``(rows,
    columns, slices)`` of its most common rows x columns; ``localizer``: every image is one.
    """

    uid: str
    number: int | None
    description: str
    modality: str
    files: tuple[str, ...]
    slices: int
    size: tuple[int, int, int]
    localizer: bool

    @property
    def label(self) -> str:
        """``series NUMBER 'DESCRIPTION'``, as listings name the series."""
        number = "?" if self.number is None else str(self.number)
        return f"series {number} {repr(self.description) if self.description else '(no description)'}"

    def __str__(self) -> str:
        rows, columns, count = self.size
        kind = ", localizer" if self.localizer else ""
        return (f"{self.label} {self.modality or '(no modality)'}{kind}, {self.slices} slices, "
                f"{rows} x {columns} x {count}, UID {self.uid}: {len(self.files)} files (e.g. {self.files[0]})")


def list_series(path: str | Path) -> tuple[SeriesInfo, ...]:
    """The series of the DICOM images in a folder (or one file), by SeriesNumber (then UID)."""
    path = Path(path)
    images, _ = scan_folder(path, require_pydicom())
    return tuple(info for info, _ in group_series(path, images))


def scan_folder(path: Path, pydicom: Any, budget: int | None = None) -> tuple[Images, list[str]]:
    """The image files in ``path`` (a folder, or one file) with their headers, and the
    names of the files skipped as not DICOM or not images. A deflated file's header is
    inflated within ``budget`` (default :func:`~haarvol.volume.paged.default_budget`;
    :mod:`haarvol.io.sources.dicom_deflate`); every header value is converted here, so
    that a malformed one is an error naming its file, not a crash where it is used."""
    if path.is_dir():
        candidates = sorted(p for p in path.iterdir() if p.is_file())
    elif path.is_file():
        candidates = [path]
    else:
        raise FormatError(f"{path}: no such file or folder")
    images: Images = []
    skipped: list[str] = []
    for file in candidates:
        try:
            if is_deflated(pydicom.filereader.read_file_meta_info(file)):  # pydicom would inflate it unbounded
                label = file_label(path, file)
                header = read_deflated(file, label, default_budget() if budget is None else budget, pydicom,
                                       pixels=False)
            else:
                header = pydicom.dcmread(file, stop_before_pixels=True)
            for dataset in (header.file_meta, header):
                dataset.walk(lambda dataset, element: None)
        except pydicom.errors.InvalidDicomError:
            if file == path:
                raise FormatError(f"{path}: not a DICOM file (no 'DICM' prefix)") from None
            skipped.append(file.name)
            continue
        except FormatError:
            raise
        except Exception as exc:  # pydicom reports a corrupt header with many exception types
            # the first line: pydicom's tag_in_exception appends a traceback to the message
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise FormatError(f"{path}: {file.name}: unreadable DICOM header: {reason}") from exc
        sop_class = header.file_meta.get("MediaStorageSOPClassUID") or header.get("SOPClassUID") or ""
        sop_name = str(getattr(sop_class, "name", ""))
        if "Rows" in header and "Columns" in header and sop_class != DICOMDIR_SOP_CLASS:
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
    return images, skipped


def group_series(path: Path, images: Images) -> list[tuple[SeriesInfo, Images]]:
    """The images grouped by SeriesInstanceUID, with what lists each group, by SeriesNumber."""
    groups: dict[str, Images] = {}
    for file, header in images:
        groups.setdefault(str(header.get("SeriesInstanceUID", "")) or NO_UID, []).append((file, header))
    found = [(series_info(path, uid, members), members) for uid, members in groups.items()]
    return sorted(found, key=lambda pair: (pair[0].number is None, pair[0].number or 0, pair[0].uid))


def series_info(path: Path, uid: str, members: Images) -> SeriesInfo:
    sizes: Counter[tuple[int, int]] = Counter()
    for file, header in members:
        label = file_label(path, file)
        size = (int_tag(header, "Rows", None, label), int_tag(header, "Columns", None, label))
        sizes[size] += int_tag(header, "NumberOfFrames", 1, label)
    (rows, columns), count = sizes.most_common(1)[0]
    file, first = members[0]
    number = first.get("SeriesNumber")
    return SeriesInfo(
        uid=uid,
        number=None if number is None or number == "" else int_tag(first, "SeriesNumber", None, file_label(path, file)),
        description=str(first.get("SeriesDescription", "") or ""),
        modality=str(first.get("Modality", "") or ""),
        files=tuple(f.name for f, _ in members),
        slices=sum(sizes.values()),
        size=(rows, columns, count),
        localizer=all(is_localizer(header) for _, header in members),
    )


def choose_series(path: Path, found: list[tuple[SeriesInfo, Images]], series: str | int | None, images: int
            ) -> tuple[SeriesInfo, Images, list[SeriesInfo]]:
    """The series to read, its images, and the localizer series passed over to find it."""
    listing = "; ".join(str(info) for info, _ in found)
    if series is None:
        if len(found) == 1:
            return found[0][0], found[0][1], []
        real = [(info, members) for info, members in found if not info.localizer]
        if len(real) == 1:
            return real[0][0], real[0][1], [info for info, _ in found if info.localizer]
        raise FormatError(f"{path}: {images} images from {len(found)} series, expected one; choose one with "
                          f"series= (--series) by SeriesNumber, SeriesInstanceUID or SeriesDescription: {listing}")
    text = str(series)
    matches = [(info, members) for info, members in found if names_series(info, text)]
    if len(matches) == 1:
        return matches[0][0], matches[0][1], []
    if not matches:
        raise InvalidInputError(f"{path}: no series has the SeriesNumber, SeriesInstanceUID or SeriesDescription "
                                f"{text!r}; the series: {listing}")
    raise InvalidInputError(f"{path}: series {text!r} is ambiguous, {len(matches)} series match it: "
                            + "; ".join(str(info) for info, _ in matches) + "; choose one by its SeriesInstanceUID")


def names_series(info: SeriesInfo, text: str) -> bool:
    """Whether ``text`` is the SeriesNumber, SeriesInstanceUID or SeriesDescription of ``info``."""
    number = text.strip()
    is_number = number.lstrip("+-").isdecimal() and info.number is not None and int(number) == info.number
    return is_number or text in (info.uid, info.description)


def is_localizer(header: Any) -> bool:
    value = header.get("ImageType")
    values = [value] if isinstance(value, str) else list(value or ())
    return any(str(v).strip().upper() == "LOCALIZER" for v in values)


def listed(labels: Sequence[str]) -> str:
    """``labels`` as a list for a message: the first few, then how many more."""
    shown = ", ".join(labels[:NAMES_SHOWN])
    return shown if len(labels) <= NAMES_SHOWN else f"{shown} and {len(labels) - NAMES_SHOWN} more"


def group_by(slices: Sequence[DicomSlice], attribute: str, same: Callable[[Any, Any], bool]) -> list[list[DicomSlice]]:
    """``slices`` grouped by their value of ``attribute``, each in slice order; the largest
    group first (of equal ones, the first seen)."""
    groups: list[list[DicomSlice]] = []
    for item in slices:
        for group in groups:
            if same(getattr(group[0], attribute), getattr(item, attribute)):
                group.append(item)
                break
        else:
            groups.append([item])
    return sorted(groups, key=len, reverse=True)


def without_localizers(folder: Path, slices: list[DicomSlice]) -> tuple[list[DicomSlice], list[tuple[DicomSlice, str]]]:
    """``slices`` less the single-frame images whose size or orientation differs from the bulk
    (more than half) of the series when the bulk alone is a consistent series, and why each
    was left out; else ``slices`` as they are (the uniformity check then names what differs)."""
    if len(slices) < 3 or any(item.frame is not None for item in slices):
        return slices, []
    bulk, scouts = slices, []
    for attribute, keyword, same in SHAPE_CHECKS:
        main, *others = group_by(bulk, attribute, same)
        series_value = shown(getattr(main[0], attribute))
        scouts += [(item, f"{keyword} {shown(getattr(item, attribute))}, not the series' {series_value}")
                   for group in others for item in group]
        bulk = main
    if not scouts or 2 * len(bulk) <= len(slices):
        return slices, []
    try:
        check_uniform(folder, bulk)
        stack_order(folder, bulk, None)
    except FormatError:
        return slices, []
    order = {id(item): k for k, item in enumerate(slices)}
    return bulk, sorted(scouts, key=lambda pair: order[id(pair[0])])


def check_uniform(folder: Path, slices: list[DicomSlice]) -> None:
    """Refuse slices that differ from the rest of the series, naming them."""
    for attribute, keyword, same in SHAPE_CHECKS + STORAGE_CHECKS:
        bulk, *others = group_by(slices, attribute, same)
        if others:
            reference, other = bulk[0], others[0][0]
            kept = {id(item) for item in bulk}
            odd = [item.label for item in slices if id(item) not in kept]
            listing = f"; {len(odd)} of {len(slices)} slices differ from {reference.label}: {listed(odd)}"
            raise FormatError(
                f"{folder}: {keyword} differs between slices: {shown(getattr(reference, attribute))} in "
                f"{reference.label}, {shown(getattr(other, attribute))} in {other.label}"
                + (listing if len(odd) > 1 else "")
            )
    first = slices[0]
    if first.samples != 1:
        raise FormatError(f"{folder}: {first.label}: SamplesPerPixel {first.samples}; only greyscale is supported")
    if first.bits_allocated not in (8, 16, 32) or not 1 <= first.bits_stored <= first.bits_allocated:
        raise FormatError(
            f"{folder}: {first.label}: BitsAllocated {first.bits_allocated} / BitsStored {first.bits_stored} "
            "is not supported (8, 16 or 32 bits allocated)"
        )


DICOMDIR_SOP_CLASS = "1.2.840.10008.1.3.10"


NO_UID = "<no SeriesInstanceUID>"


# file names an error or a warning lists before it counts the rest
NAMES_SHOWN = 8


Images = list[tuple[Path, Any]]  # (file, header) of each image file


# (attribute of DicomSlice, the DICOM keyword, whether two values agree): what sets a slice's
# place in space (a scout differs in these), then how its pixels are stored and measured
SHAPE_CHECKS: tuple[tuple[str, str, Callable[[Any, Any], bool]], ...] = (
    ("rows", "Rows", same_value),
    ("columns", "Columns", same_value),
    ("orientation", "ImageOrientationPatient", same_orientation),
)


STORAGE_CHECKS: tuple[tuple[str, str, Callable[[Any, Any], bool]], ...] = (
    ("samples", "SamplesPerPixel", same_value),
    ("bits_allocated", "BitsAllocated", same_value),
    ("bits_stored", "BitsStored", same_value),
    ("signed", "PixelRepresentation (signed)", same_value),
    ("pixel_spacing", "PixelSpacing", same_pixel_spacing),
)

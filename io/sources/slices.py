"""Folders of 2-D slices (EXR, PNG or TIFF, one file per slice) through OpenImageIO.

Writing: :func:`write_slices` cuts a ``(z, y, x[, c])`` volume along ``axis`` (0 = z,
1 = y, 2 = x) into ``name_0000.png`` ... and writes ``slices.json`` last, which says
the axis, shape, dtype and spacing (so a half-written folder has no manifest). Slice
``i`` along ``axis`` is an image whose rows are the slower of the two other axes and
whose columns the faster, row 0 first and nothing flipped: a z slice has rows ``y`` and
columns ``x``, exactly like a page of :mod:`haarvol.io.sources.tiff`'s multi-page TIFF (use
:func:`haarvol.io.sources.tiff.write_tiff_stack` for one file of z pages). Samples are stored
as they are, losslessly (PNG's deflate, EXR and TIFF zip) in the volume's dtype: PNG
takes uint8/uint16, EXR float16/float32/uint32, TIFF the dtypes of
:data:`haarvol.io.sources.tiff.WRITE_DTYPES`.

Reading: :func:`open_slices` opens such a folder (or any folder of numbered slice
images, given the axis) as a :class:`~haarvol.volume.source.VolumeSource` that decodes only
the slices a box needs, one at a time. A slice larger than a quarter of the memory
budget is read in bands of rows, as :mod:`haarvol.io.sources.tiff` reads its pages: TIFF in
whole strips or tile rows, EXR in bands of 256 rows (the largest scanline block of any
OpenEXR compression); OpenImageIO decodes a PNG as a whole, so a PNG slice larger than the
budget is refused, naming its size and the budget.
"""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, DTypeLike, NDArray

from haarvol.atomic import atomic_path, atomic_write_text
from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError, UnsupportedDtypeError
from haarvol.io.sources.base import Format, checked_spacing
from haarvol.io.sources.tiff import _OIIO_NAMES, _TYPES, WRITE_DTYPES, _decode_unit, _oiio, band_rows, read_rows
from haarvol.volume.paged import default_budget

__all__ = ["SLICE_FORMATS", "MANIFEST", "SliceStack", "SliceReport", "write_slices", "open_slices",
           "check_slice_dtype", "FORMAT"]

MANIFEST = "slices.json"
_EXTENSIONS = {"png": ".png", "exr": ".exr", "tif": ".tif", "tiff": ".tif"}
_READ_SUFFIXES = (".png", ".exr", ".tif", ".tiff")
# what each file format stores exactly (OpenImageIO converts anything else)
SLICE_FORMATS: dict[str, tuple[np.dtype[Any], ...]] = {
    "png": (np.dtype("u1"), np.dtype("u2")),
    "exr": (np.dtype("f2"), np.dtype("f4"), np.dtype("u4")),
    "tif": WRITE_DTYPES,
}
_COMPRESSION = {"png": None, "exr": "zip", "tif": "zip"}
_CHANNEL_NAMES = {1: ["Y"], 2: ["Y", "A"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}
_EXR_UNIT = 256  # rows: DWAB's scanline blocks, the largest of any OpenEXR compression


def _format_key(fmt: str) -> str:
    key = fmt.lower().lstrip(".")
    key = "tif" if key == "tiff" else key
    if key not in SLICE_FORMATS:
        raise InvalidInputError(f"slice format {fmt!r} is not one of png, exr, tif")
    return key


def check_slice_dtype(fmt: str, dtype: DTypeLike, where: str,
                      advice: str = "window the level to uint8/uint16 for PNG, or choose tif") -> str:
    """The normalised format name, if ``fmt`` holds ``dtype`` exactly; else UnsupportedDtypeError
    ending in ``advice`` (what to do instead, in the caller's terms)."""
    key = _format_key(fmt)
    found = np.dtype(dtype).newbyteorder("=")
    if found not in SLICE_FORMATS[key]:
        raise UnsupportedDtypeError(
            f"{where}: {key.upper()} slices cannot hold {found} exactly; {key} takes "
            + ", ".join(str(t) for t in SLICE_FORMATS[key]) + f" ({advice})")
    return key


def _plane_axes(axis: int) -> tuple[int, int]:
    """The (row, column) volume axes of a slice along ``axis``."""
    rows, cols = (a for a in range(3) if a != axis)
    return rows, cols


def _spacing_argument(folder: Path, spacing: Sequence[float] | None) -> tuple[float, float, float] | None:
    """A caller's ``spacing`` (dz, dy, dx), checked; None stays None."""
    if spacing is None:
        return None
    return checked_spacing(tuple(spacing), f"{folder}: spacing", InvalidInputError)


@dataclass(frozen=True)
class SliceReport:
    folder: Path
    files: tuple[Path, ...]
    manifest: Path
    file_bytes: int


def write_slices(
    folder: str | Path,
    array: ArrayLike,
    *,
    axis: int = 0,
    format: str = "png",
    name: str = "slice",
    spacing: Sequence[float] | None = None,
    progress: Callable[[int, int], None] | None = None,
    metadata: dict[str, Any] | None = None,
) -> SliceReport:
    """Write ``array`` as one image per slice along ``axis`` (see the module docstring).

    ``array`` is a numpy array or anything with ``shape``, ``dtype`` and basic slicing
    (a :class:`haarvol.volume.source.VolumeProxy` streams one slice at a time). Each file and
    then the manifest go to a temporary name first and are renamed when complete.
    """
    oiio = _oiio()
    key = _format_key(format)
    folder = Path(folder)
    data: Any = array if hasattr(array, "shape") and hasattr(array, "dtype") else np.asarray(array)
    shape = tuple(int(n) for n in data.shape)
    if len(shape) not in (3, 4) or 0 in shape:
        raise InvalidInputError(f"{folder}: expected a non-empty (z, y, x) or (z, y, x, c) array, got shape {shape}")
    if axis not in (0, 1, 2):
        raise InvalidInputError(f"{folder}: axis must be 0 (z), 1 (y) or 2 (x), got {axis!r}")
    dtype = np.dtype(data.dtype).newbyteorder("=")
    check_slice_dtype(key, dtype, str(folder))
    channels = shape[3] if len(shape) == 4 else 1
    if key == "png" and channels > 4:
        raise InvalidInputError(f"{folder}: PNG holds 1 to 4 channels, the volume has {channels}")
    if not name or any(c in name for c in "/\\\0"):
        raise InvalidInputError(f"{folder}: slice name {name!r} must be non-empty with no path separator")
    given_spacing = _spacing_argument(folder, spacing)
    folder.mkdir(parents=True, exist_ok=True)
    rows_axis, cols_axis = _plane_axes(axis)
    height, width = shape[rows_axis], shape[cols_axis]
    spec = oiio.ImageSpec(width, height, channels, _OIIO_NAMES[dtype])
    if channels in _CHANNEL_NAMES:
        spec.channelnames = tuple(_CHANNEL_NAMES[channels])
    spec.attribute("oiio:UnassociatedAlpha", 1)  # samples are stored as given, never premultiplied
    if _COMPRESSION[key]:
        spec.attribute("compression", _COMPRESSION[key])
    count = shape[axis]
    digits = max(4, len(str(count - 1)))
    files = []
    for index in range(count):
        target = folder / f"{name}_{index:0{digits}d}{_EXTENSIONS[key]}"
        selector: list[slice | int] = [slice(None)] * len(shape)
        selector[axis] = index
        plane = np.ascontiguousarray(data[tuple(selector)], dtype=dtype).reshape(height, width, channels)
        _write_image(oiio, key, target, spec, plane)
        files.append(target)
        if progress is not None:
            progress(index + 1, count)
    manifest = {
        "format": "haarvol-slices",
        "version": 1,
        "axis": axis,
        "axes": "zyxc" if channels > 1 else "zyx",
        "shape": list(shape),
        "dtype": dtype.str,
        "channels": channels,
        "spacing": list(given_spacing or (1.0, 1.0, 1.0)),
        "image_format": key,
        "files": [f.name for f in files],
        **({"metadata": metadata} if metadata else {}),
    }
    atomic_write_text(folder / MANIFEST, json.dumps(manifest, indent=1) + "\n")
    return SliceReport(folder, tuple(files), folder / MANIFEST, sum(f.stat().st_size for f in files))


def _write_image(oiio: Any, key: str, target: Path, spec: Any, pixels: NDArray[Any]) -> None:
    with atomic_path(target) as temp:
        output = oiio.ImageOutput.create("tiff" if key == "tif" else ("openexr" if key == "exr" else key))
        if output is None:
            raise MissingDependencyError(f"OpenImageIO has no {key} writer: {oiio.geterror()}; "
                                         "pip install 'haarvol[io]'")
        try:
            if not output.open(str(temp), spec):
                raise FormatError(f"{target}: cannot create the image: {output.geterror()}")
            if not output.write_image(pixels):  # (h, w, channels): a 2-D array is scrambled
                raise FormatError(f"{target}: writing the image failed: {output.geterror()}")
        finally:
            closed = output.close()
        if not closed:
            raise FormatError(f"{target}: closing the image failed: {output.geterror()}")


class SliceStack:
    """A folder of slice images as a :class:`~haarvol.volume.source.VolumeSource`.

    Only the slices a box needs are decoded, one at a time; ``slices_read`` counts them.
    """

    format = "slices"

    def __init__(self, folder: Path, files: Sequence[Path], axis: int, plane: tuple[int, int], channels: int,
                 dtype: np.dtype[Any], spacing: tuple[float, float, float], budget: int | None = None) -> None:
        self.name = str(folder)
        self.budget = default_budget() if budget is None else budget
        self.files = tuple(files)
        self.axis = axis
        self.channels = channels
        self.dtype = np.dtype(dtype)
        self.spacing = spacing
        rows_axis, cols_axis = _plane_axes(axis)
        spatial = [0, 0, 0]
        spatial[axis], spatial[rows_axis], spatial[cols_axis] = len(files), plane[0], plane[1]
        self.shape: tuple[int, ...] = tuple(spatial) + ((channels,) if channels > 1 else ())
        self.slab_axis = axis  # whole slices are the cheap unit to read
        self.slices_read = 0
        self._lock = threading.Lock()
        self._oiio = _oiio()

    def _read_slice(self, index: int, box: tuple[int, int, int, int] | None = None) -> NDArray[Any]:
        """Rows ``y0..y1`` and columns ``x0..x1`` (``box``; default all) of slice ``index``."""
        path = self.files[index]
        config = self._oiio.ImageSpec()
        config.attribute("oiio:RawColor", 1)
        config.attribute("oiio:UnassociatedAlpha", 1)
        image = self._oiio.ImageInput.open(str(path), config)
        if image is None:
            raise FormatError(f"{path}: not a readable image: {self._oiio.geterror()}")
        try:
            spec = image.spec()
            rows, cols = (self.shape[a] for a in _plane_axes(self.axis))
            if (spec.height, spec.width, spec.nchannels) != (rows, cols, self.channels):
                raise FormatError(f"{path}: {spec.width}x{spec.height} pixels, {spec.nchannels} channels; the "
                                  f"stack's slices are {cols}x{rows}, {self.channels} channels")
            found = _TYPES.get(str(spec.format))
            if found is None or np.dtype(found) != self.dtype:
                raise FormatError(f"{path}: samples are {spec.format}, the stack's are {self.dtype}")
            name = image.format_name()
            unit = _decode_unit(spec) if name == "tiff" else _EXR_UNIT if name == "openexr" else rows
            band = band_rows(str(path), spec, self.dtype, self.budget, unit)
            pixels = read_rows(image, str(path), 0, box or (0, rows, 0, cols), band, self.dtype,
                               _OIIO_NAMES[self.dtype])
        finally:
            image.close()
        self.slices_read += 1
        return pixels

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        start, stop = tuple(int(v) for v in start)[:3], tuple(int(v) for v in stop)[:3]
        if not all(0 <= lo <= hi <= n for lo, hi, n in zip(start, stop, self.shape)):
            raise InvalidInputError(f"{self.name}: box {start}..{stop} is outside {self.shape[:3]}")
        out = np.empty(tuple(b - a for a, b in zip(start, stop)) + (self.channels,), self.dtype)
        rows_axis, cols_axis = _plane_axes(self.axis)
        if out.size:
            with self._lock:
                for k, index in enumerate(range(start[self.axis], stop[self.axis])):
                    plane = self._read_slice(index, (start[rows_axis], stop[rows_axis], start[cols_axis],
                                                     stop[cols_axis]))
                    selector: list[slice | int] = [slice(None)] * 4
                    selector[self.axis] = k
                    out[tuple(selector)] = plane  # the plane's (rows, cols) are the box's remaining axes in order
        return out if self.channels > 1 else out[..., 0]

    def close(self) -> None:
        pass

    def __repr__(self) -> str:
        return f"SliceStack({self.name!r}, axis={self.axis}, shape={self.shape}, dtype={self.dtype})"


def _number(path: Path) -> tuple[int, str]:
    digits = re.findall(r"\d+", path.stem)
    return (int(digits[-1]) if digits else -1, path.name)


def open_slices(folder: str | Path, *, axis: int | None = None, spacing: Sequence[float] | None = None,
                budget: int | None = None) -> SliceStack:
    """Open a folder of slices lazily (headers of the first slice only).

    With a ``slices.json`` (as :func:`write_slices` writes) its axis, files and spacing
    are used; a different ``axis`` is refused. Without one, every .png/.exr/.tif(f) is
    a slice, ordered by the last number in its name, along ``axis`` (default 0) with
    ``spacing`` (default 1, 1, 1); all must match the first one's size and samples.
    """
    oiio = _oiio()
    folder = Path(folder)
    if not folder.is_dir():
        raise FormatError(f"{folder}: no such folder")
    manifest_path = folder / MANIFEST
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FormatError(f"{manifest_path}: not valid JSON: {exc}") from None
        if not isinstance(manifest, dict) or manifest.get("format") != "haarvol-slices":
            raise FormatError(f"{manifest_path}: field format: expected 'haarvol-slices'")
        try:
            stored_axis = manifest["axis"]
            names = manifest["files"]
            shape = [int(n) for n in manifest["shape"]]
            raw_spacing = manifest["spacing"]
            channels = int(manifest["channels"])
            dtype = np.dtype(manifest["dtype"])
        except KeyError as exc:
            raise FormatError(f"{manifest_path}: field {exc.args[0]} is missing") from None
        except (TypeError, ValueError) as exc:
            raise FormatError(f"{manifest_path}: malformed field: {exc}") from None
        if stored_axis not in (0, 1, 2) or not isinstance(names, list) or len(names) != shape[stored_axis]:
            raise FormatError(f"{manifest_path}: fields axis/files/shape disagree ({stored_axis}, "
                              f"{len(names) if isinstance(names, list) else names!r} files, shape {shape})")
        stored_spacing = checked_spacing(raw_spacing, f"{manifest_path}: field spacing")
        if axis is not None and axis != stored_axis:
            raise InvalidInputError(f"{folder}: the slices are along axis {stored_axis} (slices.json), not {axis}")
        files = [folder / str(n) for n in names]
        missing = [f.name for f in files if not f.is_file()]
        if missing:
            raise FormatError(f"{folder}: {len(missing)} slice file(s) listed in {MANIFEST} are missing, "
                              f"first {missing[0]}")
        rows_axis, cols_axis = _plane_axes(stored_axis)
        stack = SliceStack(folder, files, stored_axis, (shape[rows_axis], shape[cols_axis]), channels, dtype,
                           _spacing_argument(folder, spacing) or stored_spacing, budget)
        stack._read_slice(0, (0, 1, 0, 1))  # fail now, naming the file, if it does not match the manifest
        stack.slices_read = 0
        return stack
    axis = 0 if axis is None else axis
    if axis not in (0, 1, 2):
        raise InvalidInputError(f"{folder}: axis must be 0 (z), 1 (y) or 2 (x), got {axis!r}")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in _READ_SUFFIXES and not p.name.startswith(".")),
                   key=_number)
    if not files:
        raise FormatError(f"{folder}: no .png, .exr or .tif slices (and no {MANIFEST})")
    headers = []
    for path in files:
        image = oiio.ImageInput.open(str(path))
        if image is None:
            raise FormatError(f"{path}: not a readable image: {oiio.geterror()}")
        spec = image.spec()
        image.close()
        headers.append((spec.width, spec.height, spec.nchannels, str(spec.format)))
        if headers[-1] != headers[0]:
            w, h, c, f = headers[0]
            raise FormatError(f"{path}: {spec.width}x{spec.height} pixels, {spec.nchannels} channels of "
                              f"{spec.format}; {files[0].name} is {w}x{h}, {c} channels of {f}")
    width, height, channels, fmt = headers[0]
    if fmt not in _TYPES:
        raise FormatError(f"{files[0]}: sample format {fmt} is not supported")
    return SliceStack(folder, files, axis, (height, width), channels, np.dtype(_TYPES[fmt]),
                      _spacing_argument(folder, spacing) or (1.0, 1.0, 1.0), budget)


FORMAT: Format = Format(
    name="slices", description="a folder of EXR/PNG/TIFF slices with a slices.json, as haarvol export --slices "
    "writes it", suffixes=(), detect=lambda path: (path / MANIFEST).is_file(),
    open=lambda path, budget: open_slices(path, budget=budget), extra="io",
)

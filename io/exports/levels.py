"""The export job: levels of a store as scene assets (OpenVDB, USD, TIFF stacks, slices).

:func:`export` streams a store coarse to fine (``haarvol.open`` + ``refine``) and writes
each wanted level as it arrives, so a level is in memory only while it is written:

* ``vdb=DIR``: ``DIR/name_NNNN.vdb`` per level (:mod:`haarvol.io.exports.openvdb`), NNNN the
  frame :func:`~haarvol.io.exports.openvdb.sequence_number`, 1 at the store's coarsest level
  to ``levels + 1`` at full resolution (level ``k`` is frame ``levels - k + 1``): Blender
  plays only numbered files as a sequence, the number being the frame; the same level
  always gets the same file name, and its grids' ``haarvol_level`` says which it is;
* ``usd=FILE``: a stage referencing those files (:mod:`haarvol.io.exports.usd`); without
  ``vdb`` they are written beside it;
* ``tiff=FILE``: a multi-page TIFF of z pages (:func:`haarvol.io.sources.tiff.write_tiff_stack`);
* ``slices=DIR``: one image per slice along ``slice_axis`` (:mod:`haarvol.io.sources.slices`).

Every other per-level name is the level's own, ``level<k>`` (0 = full resolution), as the
stage's ``lod`` variants name them: with more than one level ``FILE`` becomes
``stem_level<k>.tif`` and ``DIR`` gets a ``level<k>`` folder each; one level is written to
the name given. Each :class:`LevelExport` says which level its files hold.

Values: a window (``window``: ``(low, high)`` or ``"auto"``, the ``auto`` preset's window from
the statistics the store recorded; none given: :func:`haarvol.io.exports.window.default_window`,
the ``auto`` one for a source that declared its modality; ``raw``: none) turns the VDB grids,
the TIFF and the slices into display values (:mod:`haarvol.io.exports.window`); without one
they all hold the level's values.

:func:`haarvol.cli.export.add_export` registers ``haarvol export`` on the CLI's subparsers.
"""


from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from haarvol.errors import InvalidInputError
from haarvol.io.exports.openvdb import grid_names, level_box, level_file_name, load_openvdb, sequence_number, write_vdb
from haarvol.io.exports.usd import UsdLevel, require_usd, variant_name, write_usd_stage
from haarvol.io.exports.window import (
    AUTO,
    Window,
    auto_window,
    checked_window,
    default_window,
    display_dtype,
    display_values,
    windows_by_default,
)
from haarvol.io.sources.slices import check_slice_dtype, write_slices
from haarvol.io.sources.tiff import WRITE_DTYPES, write_tiff_stack
from haarvol.stream.refine import HaarStore, open_store
from haarvol.stream.requests import parse_roi

if TYPE_CHECKING:
    from haarvol.io.exports.openvdb import VdbReport
    from haarvol.io.exports.usd import UsdLevel
    from haarvol.io.sources.slices import SliceReport
    from haarvol.stream.refine import HaarStore

Progress = Callable[[int, int], None]


_AXES = {"z": 0, "y": 1, "x": 2, "0": 0, "1": 1, "2": 2}


@dataclass
class LevelExport:
    """What was written for one level, and how long it took (refinement excluded)."""

    level: int                       # every file below holds this level (0 = full resolution)
    shape: tuple[int, ...]
    lo: tuple[int, int, int]
    seconds: float = 0.0
    window: Window | None = None     # applied to the VDB grids, the TIFF and the slices; None: values as stored
    vdb: VdbReport | None = None
    frame: int | None = None         # the .vdb's sequence number (its name's NNNN)
    tiff: Path | None = None
    tiff_bytes: int = 0
    slices: SliceReport | None = None

    @property
    def files(self) -> list[Path]:
        """The level's files (a slice folder as the folder), in the order written."""
        return [p for p in (self.vdb.path if self.vdb else None, self.tiff,
                            self.slices.folder if self.slices else None) if p is not None]

    @property
    def file_bytes(self) -> int:
        return ((self.vdb.file_bytes if self.vdb else 0) + self.tiff_bytes
                + (self.slices.file_bytes if self.slices else 0))


@dataclass
class ExportReport:
    """What :func:`export` wrote: one entry per level, the stage, and the time taken."""

    store: str
    levels: list[LevelExport] = field(default_factory=list)   # in the order written: coarsest first
    usd: Path | None = None
    seconds: float = 0.0
    refine_seconds: float = 0.0


_WINDOW_HINT = "give --window LOW:HIGH or --window auto (window=(low, high) or \"auto\") for 8-bit display values"


def _per_level(path: Path, level: int, many: bool, *, folder: bool) -> Path:
    """The file or folder of ``level``: ``path`` itself for a single level."""
    if not many:
        return path
    tag = variant_name(level)
    return path / tag if folder else path.with_name(f"{path.stem}_{tag}{path.suffix}")


def export(
    store: HaarStore | str | Path,
    *,
    level: int | None = None,
    all_levels: bool = False,
    roi: Sequence[Sequence[int]] | str | None = None,
    vdb: str | Path | None = None,
    usd: str | Path | None = None,
    tiff: str | Path | None = None,
    slices: str | Path | None = None,
    name: str | None = None,
    window: Sequence[float] | str | None = None,
    raw: bool = False,
    tolerance: float = 0.0,
    origin: Sequence[float] | None = None,
    slice_axis: int | str = 0,
    slice_format: str = "png",
    meters_per_unit: float = 0.001,
    progress: Progress | None = None,
) -> ExportReport:
    """Export ``level`` (or every level with ``all_levels``) of ``store`` (a path, URL or
    an opened :class:`haarvol.stream.refine.HaarStore`), optionally a ``roi`` of
    full-resolution voxels, to any combination of outputs (see the module docstring).

    ``window=(low, high)`` maps the values of the VDB grids, the TIFF and the slices to display
    values (:mod:`haarvol.io.exports.window`; ``"auto"``: the ``auto`` preset's window,
    :func:`~haarvol.io.exports.window.auto_window`, one for every level; default
    :func:`~haarvol.io.exports.window.default_window`, the ``auto`` window for a source that
    declared its modality); ``raw`` keeps the values (no window; not with ``window``);
    ``tolerance`` thins the VDB grids (:func:`haarvol.io.exports.openvdb.write_vdb`).
    The VDB grids and the stage's extent are in the store's world frame (``store.geometry``,
    each level's full affine); ``origin`` (world ``(Z, Y, X)``) replaces its centre of voxel 0
    (default: the store's; the unknown frame's is 0). Arguments are all checked
    before anything is read or written. ``progress(done, total)`` is called after each
    refinement step and each file written.
    """

    started = time.perf_counter()
    if (level is None) == (not all_levels):
        raise InvalidInputError("give one of level=L or all_levels=True")
    if all(o is None for o in (vdb, usd, tiff, slices)):
        raise InvalidInputError("nothing to export: give at least one of --vdb DIR, --usd FILE, --tiff FILE, "
                                "--slices DIR")
    if isinstance(roi, str):
        roi = parse_roi(roi)
    automatic = isinstance(window, str)
    if automatic and str(window).lower() != AUTO:
        raise InvalidInputError(f"--window {window!r}: expected LOW:HIGH or auto")
    fixed = checked_window(window, "--window") if window is not None and not isinstance(window, str) else None
    if raw and window is not None:
        raise InvalidInputError(f"--raw keeps the values: give it or --window {window!r}, not both")
    if not (math.isfinite(tolerance) and tolerance >= 0):
        raise InvalidInputError(f"tolerance must be a finite number >= 0, got {tolerance}")
    axis = _AXES.get(str(slice_axis).lower()) if not isinstance(slice_axis, int) else slice_axis
    if axis not in (0, 1, 2):
        raise InvalidInputError(f"slice axis must be z, y or x (0, 1, 2), got {slice_axis!r}")
    usd_path = Path(usd) if usd is not None else None
    if usd_path is not None and usd_path.suffix.lower() not in (".usda", ".usd", ".usdc"):
        raise InvalidInputError(f"--usd {usd_path}: the stage must be a .usda, .usd or .usdc file")
    if usd_path is not None and not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise InvalidInputError(f"--meters-per-unit must be a positive number, got {meters_per_unit}")
    tiff_path = Path(tiff) if tiff is not None else None
    if tiff_path is not None and tiff_path.suffix.lower() not in (".tif", ".tiff"):
        raise InvalidInputError(f"--tiff {tiff_path}: a multi-page TIFF ends in .tif or .tiff")
    opened = store if isinstance(store, HaarStore) else open_store(str(store))
    url = opened.url
    request = opened.request(0 if all_levels else level, roi=roi)  # LevelError names a bad level
    wanted = set(range(request.level, opened.levels + 1)) if all_levels else {request.level}
    dtype = opened.meta.dtype if opened.meta.mode == "lossless" else np.dtype("f8")  # average mode: float64
    windowed = fixed is not None or automatic or (not raw and windows_by_default(opened.meta.modality))
    if slices is not None:

        check_slice_dtype(slice_format, display_dtype(slice_format) if windowed else dtype,
                          f"--slices {slices} (levels of {opened.url})",
                          advice=f"{_WINDOW_HINT}, or --slice-format tif for the values")
    if tiff_path is not None and not windowed and dtype not in WRITE_DTYPES:
        raise InvalidInputError(f"--tiff {tiff_path}: a TIFF stack cannot hold this store's {dtype} levels; "
                                f"{_WINDOW_HINT}")
    vdb_dir = Path(vdb) if vdb is not None else (usd_path.parent if usd_path is not None else None)
    stem = name or (usd_path.stem if usd_path is not None else _store_stem(url))
    if vdb_dir is not None:

        level_file_name(stem, 1)  # refuses a bad name now
        load_openvdb()            # a missing module is an error before any work
    if usd_path is not None:

        require_usd()
    for folder in [p for p in (vdb_dir, usd_path.parent if usd_path else None,
                               tiff_path.parent if tiff_path else None, Path(slices) if slices else None) if p]:
        folder.mkdir(parents=True, exist_ok=True)

    report = ExportReport(url)
    refinement = opened.refine(request)
    results = iter(refinement)
    writes_per_level = sum(o is not None for o in (vdb_dir, tiff_path, slices))
    extra = len(wanted) * writes_per_level + (usd_path is not None)
    done_writes = 0
    total = extra + 1
    seen = None
    usd_levels: list[UsdLevel] = []
    while not refinement.done:
        began = time.perf_counter()
        step = refinement.step()
        report.refine_seconds += time.perf_counter() - began
        total = step.units_total + extra
        if progress is not None:
            progress(step.units_done + done_writes, total)
        if refinement.current is seen or refinement.current is None:
            continue
        seen = refinement.current
        result = next(results)  # the level step() just finished (the iterator hands it over and forgets it)
        if result.level not in wanted:
            continue
        many = all_levels and len(wanted) > 1
        if fixed is None and not raw:  # the first level exported decides, for a store with no statistics
            meta = opened.meta
            fixed = (auto_window if automatic else default_window)(meta.values, meta.modality, result.data)
        shown = fixed
        item = LevelExport(result.level, tuple(result.data.shape), result.lo, window=shown)
        began = time.perf_counter()
        scale = 1 << result.level
        dz, dy, dx = opened.spacing
        level_spacing = (dz * scale, dy * scale, dx * scale)
        if vdb_dir is not None:

            item.frame = sequence_number(opened.levels, result.level)
            item.vdb = write_vdb(vdb_dir / level_file_name(stem, item.frame), result.data, geometry=opened.geometry,
                                 level=result.level, lo=result.lo, origin=origin, window=shown,
                                 tolerance=tolerance, source=url, levels=opened.levels)
            if usd_path is not None:

                low, high = level_box(result.data.shape, opened.geometry, result.level, origin, result.lo)
                usd_levels.append(UsdLevel(result.level, item.frame, item.vdb.path, tuple(low), tuple(high)))
            done_writes += 1
        if tiff_path is not None:

            values = result.data if shown is None else display_values(result.data, shown, "tif")
            item.tiff = write_tiff_stack(_per_level(tiff_path, result.level, many, folder=False), values,
                                         spacing=level_spacing)
            item.tiff_bytes = item.tiff.stat().st_size
            done_writes += 1
        if slices is not None:

            values = result.data if shown is None else display_values(result.data, shown, slice_format)
            metadata = {"source": url, "level": result.level, "lo": list(result.lo)}
            item.slices = write_slices(_per_level(Path(slices), result.level, many, folder=True), values,
                                       axis=axis, format=slice_format, name=stem, spacing=level_spacing,
                                       metadata=metadata if shown is None else {**metadata, "window": list(shown)})
            done_writes += 1
        item.seconds = time.perf_counter() - began
        report.levels.append(item)
        if progress is not None:
            progress(step.units_done + done_writes, step.units_total + extra)
    if usd_path is not None:

        report.usd = write_usd_stage(usd_path, usd_levels, name=stem, grids=grid_names(opened.channels),
                                     meters_per_unit=meters_per_unit, geometry=opened.geometry)
        done_writes += 1
        if progress is not None:
            progress(total, total)
    report.seconds = time.perf_counter() - started
    return report


def _store_stem(url: str) -> str:
    stem = Path(url.rstrip("/").split("/")[-1] or "volume").name
    for suffix in (".zarr", ".haarvol"):
        stem = stem.removesuffix(suffix)
    return stem or "volume"

"""OpenVDB export: a level (or a region of it) as a sparse ``.vdb`` fog volume.

One ``FloatGrid`` per channel: a scalar volume is one grid named ``density``; an RGBA
volume (4 channels) is four grids ``r``, ``g``, ``b`` and ``density`` (the alpha
channel, so that a renderer's default density attribute is the opacity); any other
channel count is ``density`` (channel 0) then ``channel_1``, ``channel_2``, ... Every
grid has class ``FOG_VOLUME`` and background 0.

Axes: haarvol arrays are ``(z, y, x)``; OpenVDB's ``copyFromArray`` maps ``a[i, j, k]``
to voxel ``(i, j, k)`` and Blender/USD put x right and z up, so each channel is passed
transposed to ``(x, y, z)``: voxel ``(x, y, z)`` of the grid holds ``data[z, y, x]``.

World position: the grid's index-to-world transform is the level's full affine
(:meth:`haarvol.volume.geometry.Geometry.level`, through
:func:`haarvol.scene.frames.level_transform`): the centre of level-``k`` voxel ``(x, y, z)``
(grid index, level indices, so a region keeps its place) is at ``affine_k @ (z, y, x, 1)``,
a level-``k`` voxel being the average of a ``2**k`` block and centred on it; OpenVDB's
``(x, y, z)`` index order and row vectors make the grid's matrix the transpose of the
affine with its first three columns reversed. A geometry with a frame (RAS+ millimetres)
turns and flips the grid as the patient lies; the unknown frame (a spacing alone) puts
full-resolution voxel ``(z, y, x)`` at ``origin + (x dx, y dy, z dz)``, as every file
written before world frames did, bit for bit. Every level's lower box corner is therefore
the cell corner of voxel 0; on an axis whose length is not a multiple of ``2**k`` the
level's last voxel holds fewer samples and the level box ends up to ``2**k - 1`` full
voxels past the full-resolution box. A grid of an oriented geometry also carries it as
JSON (metadata ``haarvol_geometry``, :meth:`Geometry.to_dict` of full resolution).

The openvdb module is found, in order: an importable ``openvdb`` (or the older
``pyopenvdb``); inside Blender (``bpy`` imported), Blender's bundled one through
``bpy.utils.expose_bundled_modules()``; the bundled folder of an installed ``bpy`` wheel
(``bpy/5.x/python/lib/python3.X/site-packages``), loaded without importing ``bpy``.
Without any, :func:`write_vdb` writes with :mod:`haarvol.io.exports.vdb_file` (numpy
only, the same voxels and metadata); :func:`read_vdb` needs the module.
"""

from __future__ import annotations

import glob
import importlib
import importlib.util
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol._version import __version__
from haarvol.atomic import atomic_path
from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError, UnsupportedDtypeError
from haarvol.io.exports.vdb_file import FloatGrid, MetaValue, write_float_grids
from haarvol.io.exports.window import Window, checked_window, window_fraction
from haarvol.scene.frames import as_geometry, level_box, level_transform
from haarvol.volume.geometry import Geometry

__all__ = ["load_openvdb", "optional_openvdb", "openvdb_origin", "grid_names", "level_transform", "level_box",
           "level_file_name", "sequence_number", "write_vdb", "read_vdb", "VdbReport", "VdbGrid"]

_INSTALL = ("no openvdb Python module found: install Blender as a module (pip install 'haarvol[blender]', i.e. "
            "bpy, which bundles openvdb; bpy 5.0 for Python 3.11, 5.3 for Python 3.13), or put an openvdb "
            "build (module 'openvdb' or 'pyopenvdb') on sys.path")

_module: Any = None
_origin = ""


def _bundled_candidates(roots: Sequence[str | Path]) -> list[Path]:
    """openvdb extension modules inside bpy wheel folders, for this interpreter only."""
    tag = f"python{sys.version_info.major}.{sys.version_info.minor}"
    found: list[Path] = []
    for root in roots:
        # Linux and macOS: python/lib/python3.X/site-packages; Windows: python/lib/site-packages
        folders = glob.glob(os.path.join(str(root), "[0-9]*", "python", "lib", tag, "site-packages"))
        folders += glob.glob(os.path.join(str(root), "[0-9]*", "python", "lib", "site-packages"))
        for folder in sorted(folders, reverse=True):  # the newest Blender version first
            for stem in ("openvdb", "pyopenvdb"):
                found += [Path(p) for p in sorted(glob.glob(os.path.join(folder, f"{stem}.cpython-*.so")))
                          + sorted(glob.glob(os.path.join(folder, f"{stem}*.pyd")))]
    return found


def _bpy_roots() -> list[Path]:
    # find_spec of a top-level name locates the package without executing it: importing bpy
    # would start Blender (0.5 s, a user folder) just to find a file
    spec = importlib.util.find_spec("bpy")
    if spec is None:
        return []
    return [Path(p) for p in (spec.submodule_search_locations or [])] or (
        [Path(spec.origin).parent] if spec.origin else [])


def _load_file(path: Path) -> Any:
    name = "openvdb" if path.name.startswith("openvdb") else "pyopenvdb"
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path}: not a loadable extension module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # one copy per process: a second load of the same library would clash
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def load_openvdb(*, bpy_roots: Sequence[str | Path] | None = None) -> Any:
    """The openvdb module (see the module docstring for the search order).

    ``bpy_roots`` replaces the installed bpy package folders searched last (``[]``
    searches none). Raises :class:`MissingDependencyError` saying how to get one.
    """
    global _module, _origin
    if _module is not None:
        return _module
    tried = []
    for name in ("openvdb", "pyopenvdb"):
        try:
            _module, _origin = importlib.import_module(name), f"import {name}"
            return _module
        except ImportError as exc:
            tried.append(f"import {name}: {exc}")
    bpy = sys.modules.get("bpy")
    expose = getattr(getattr(bpy, "utils", None), "expose_bundled_modules", None)
    if expose is not None:  # inside Blender (or bpy imported as a module), Blender >= 4.4
        expose()
        try:
            _module, _origin = importlib.import_module("openvdb"), "Blender (bpy.utils.expose_bundled_modules)"
            return _module
        except ImportError as exc:
            tried.append(f"Blender's bundled modules: {exc}")
    roots = _bpy_roots() if bpy_roots is None else list(bpy_roots)
    candidates = _bundled_candidates(roots)
    if not roots:
        tried.append("no installed bpy package")
    elif not candidates:
        tried.append(f"no bundled openvdb for python{sys.version_info.major}.{sys.version_info.minor} under "
                     + ", ".join(str(r) for r in roots))
    for candidate in candidates:
        try:
            _module, _origin = _load_file(candidate), f"bpy wheel ({candidate})"
            return _module
        except ImportError as exc:
            tried.append(f"{candidate}: {exc}")
    raise MissingDependencyError(f"{_INSTALL} (tried: {'; '.join(tried)})")


def optional_openvdb() -> Any | None:
    """The openvdb module (:func:`load_openvdb`), or None where none is found: then
    :func:`write_vdb` writes with :mod:`haarvol.io.exports.vdb_file`."""
    try:
        return load_openvdb()
    except MissingDependencyError:
        return None


def openvdb_origin() -> str:
    """Where :func:`load_openvdb` found the module (empty before it has)."""
    return _origin


def grid_names(channels: int) -> list[str]:
    """The grid written for each channel (see the module docstring)."""
    if channels < 1:
        raise InvalidInputError(f"a volume needs at least one channel, got {channels}")
    if channels == 1:
        return ["density"]
    if channels == 4:
        return ["r", "g", "b", "density"]
    return ["density"] + [f"channel_{c}" for c in range(1, channels)]


def sequence_number(levels: int, level: int) -> int:
    """The frame/file number of ``level`` in a store of ``levels`` cycles: the coarsest
    is 1, full resolution ``levels + 1`` (so the sequence refines as it plays). Blender
    plays numbered files as a volume sequence, the number being the frame (also through
    a USD stage's time samples), so a ``.vdb`` is named by this number, not by its level;
    the level is in its grids' ``haarvol_level``."""
    if not 0 <= level <= levels:
        raise InvalidInputError(f"level {level} is outside 0..{levels}")
    return levels - level + 1


def level_file_name(name: str, number: int) -> str:
    """``name_0001.vdb``: Blender numbers sequences this way, and never reloads a file
    rewritten in place, so every level gets a file of its own."""
    if not name or any(c in name for c in "/\\\0"):
        raise InvalidInputError(f"file name stem {name!r} must be non-empty and contain no path separator")
    return f"{name}_{number:04d}.vdb"


@dataclass(frozen=True)
class VdbReport:
    """What :func:`write_vdb` wrote."""

    path: Path
    level: int
    grids: tuple[str, ...]
    active_voxels: int                       # all grids together
    active_per_grid: tuple[int, ...]
    dense_voxels: int                        # voxels in the block, per grid
    file_bytes: int
    seconds: float
    value_range: tuple[tuple[float, float], ...]  # per channel, of the values before any window


def _set_meta(grid: Any, key: str, value: object) -> None:
    # numpy scalars are taken for the wrong metadata type (np.float32 becomes an int): cast first
    if isinstance(value, (bool, np.bool_)):
        grid[key] = bool(value)
    elif isinstance(value, (int, np.integer)):
        grid[key] = int(value)
    elif isinstance(value, (float, np.floating)):
        grid[key] = float(value)
    elif isinstance(value, (tuple, list, np.ndarray)):
        grid[key] = tuple(float(v) for v in value)
    else:
        grid[key] = str(value)


def write_vdb(
    path: str | Path,
    data: ArrayLike,
    *,
    spacing: Sequence[float] | None = None,
    geometry: Geometry | None = None,
    level: int = 0,
    lo: Sequence[int] = (0, 0, 0),
    origin: Sequence[float] | None = None,
    window: Window | None = None,
    tolerance: float = 0.0,
    source: str = "",
    levels: int | None = None,
    backend: Literal["auto", "openvdb", "numpy"] = "auto",
) -> VdbReport:
    """Write a ``(z, y, x[, c])`` level block as a ``.vdb`` (see the module docstring).

    ``geometry`` is the full-resolution world frame, or ``spacing`` the full-resolution
    ``(dz, dy, dx)`` of an unknown frame (default 1, 1, 1; not both): the level's voxels are
    ``2**level`` times larger. ``origin`` (world ``(Z, Y, X)``) replaces the world centre of
    full-resolution voxel 0 (default: the geometry's). ``lo`` is the block's first voxel in
    level indices ``(z, y, x)`` (for a region). ``window=(low, high)`` maps values to
    ``(v - low) / (high - low)`` clipped to ``[0, 1]`` (:mod:`haarvol.io.exports.window`);
    without one the grid holds the values themselves (as float32). Voxels within ``tolerance`` of the
    background 0 (after the window) are left inactive, so they cost nothing; ``tolerance=0``
    keeps every nonzero value exactly. Written to a temporary name and renamed over ``path``.
    ``backend``: ``"openvdb"`` (the openvdb module, :func:`load_openvdb`: uniform leaves
    become tiles and the values are compressed), ``"numpy"``
    (:mod:`haarvol.io.exports.vdb_file`: no module needed, the same voxels and metadata, one
    leaf per occupied 8³ block), or ``"auto"``, the first of them that is installed.
    """
    started = time.perf_counter()
    path = Path(path)
    array = np.asarray(data)
    if array.ndim not in (3, 4) or 0 in array.shape:
        raise InvalidInputError(f"{path}: expected a non-empty (z, y, x) or (z, y, x, c) block, got {array.shape}")
    if array.dtype.kind not in "uifb":
        raise UnsupportedDtypeError(f"{path}: cannot write {array.dtype} voxels to a FloatGrid")
    if not math.isfinite(tolerance) or tolerance < 0:
        raise InvalidInputError(f"{path}: tolerance must be a finite number >= 0, got {tolerance}")
    if window is not None:
        window = checked_window(window, str(path))
    if len(lo) != 3 or any(int(v) != v or v < 0 for v in lo):
        raise InvalidInputError(f"{path}: lo must be three level indices >= 0 (z, y, x), got {tuple(lo)}")
    if spacing is not None and geometry is not None:
        raise InvalidInputError(f"{path}: give the spacing or the geometry, not both")
    frame = as_geometry(geometry if geometry is not None else spacing if spacing is not None else (1.0, 1.0, 1.0))
    matrix = level_transform(frame, level, origin)
    placed = tuple(float(o) for o in (origin if origin is not None else frame.origin[::-1]))
    if backend not in ("auto", "openvdb", "numpy"):
        raise InvalidInputError(f"{path}: backend must be 'auto', 'openvdb' or 'numpy', got {backend!r}")
    openvdb = None if backend == "numpy" else load_openvdb() if backend == "openvdb" else optional_openvdb()
    channels = array.shape[3] if array.ndim == 4 else 1
    names = grid_names(channels)
    z0, y0, x0 = (int(v) for v in lo)
    ijk = (x0, y0, z0)
    grids: list[Any] = []
    ranges: list[tuple[float, float]] = []
    for c, name in enumerate(names):
        values = array if array.ndim == 3 else array[..., c]
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            raise InvalidInputError(f"{path}: grid {name!r} (channel {c}) has NaN or infinite values, "
                                    "which a fog volume cannot hold")
        v_min, v_max = float(values.min()), float(values.max())
        ranges.append((v_min, v_max))
        dense = values.astype(np.float32) if window is None else window_fraction(values, window)
        if tolerance > 0:
            # thresholded here: copyFromArray's own tolerance also merges any leaf whose values are
            # within tolerance of each other into one tile, changing kept values by up to tolerance
            dense[np.abs(dense) <= np.float32(tolerance)] = 0.0
        # copyFromArray reads the raw buffer (strides are ignored): C-contiguous (x, y, z) only
        dense = np.ascontiguousarray(dense.transpose(2, 1, 0))
        metadata: dict[str, MetaValue] = {
            "source": source,
            "haarvol_version": __version__,
            "haarvol_level": int(level),
            "haarvol_channel": c,
            "haarvol_channels": channels,
            "haarvol_dtype": str(array.dtype),
            "haarvol_spacing_zyx": frame.spacing,
            "haarvol_origin_zyx": placed,
            "haarvol_lo_zyx": tuple(int(v) for v in lo),
            "haarvol_shape_zyx": tuple(array.shape[:3]),
            "value_min": v_min,
            "value_max": v_max,
            "haarvol_tolerance": float(tolerance),
        }
        if levels is not None:
            metadata["haarvol_levels"] = int(levels)
        if window is not None:
            metadata["haarvol_window"] = tuple(float(v) for v in window)
        if frame.frame != "unknown":  # the unknown frame writes what it always did
            metadata["haarvol_geometry"] = json.dumps(frame.to_dict())
        if openvdb is None:
            grids.append(FloatGrid(name, dense, ijk, matrix.tolist(), metadata))
            continue
        grid = openvdb.FloatGrid(0.0)
        grid.copyFromArray(dense, ijk=ijk, tolerance=0.0)  # exact zeros become inactive background
        del dense
        grid.prune(0.0)  # merges uniform blocks into tiles; values stay exact
        grid.name = name
        grid.gridClass = openvdb.GridClass.FOG_VOLUME
        grid.transform = openvdb.createLinearTransform(matrix.tolist())
        for key, value in metadata.items():
            _set_meta(grid, key, value)
        grids.append(grid)
    if openvdb is None:
        active = write_float_grids(path, grids)
    else:
        with atomic_path(path) as temp:
            try:
                openvdb.write(str(temp), grids=grids)
            except (OSError, RuntimeError, ValueError) as exc:
                raise FormatError(f"{path}: writing the VDB failed: {exc}") from exc
        active = tuple(int(g.activeVoxelCount()) for g in grids)
    return VdbReport(path, int(level), tuple(names), sum(active), active, int(math.prod(array.shape[:3])),
                     path.stat().st_size, time.perf_counter() - started, tuple(ranges))


@dataclass
class VdbGrid:
    """A grid read back: its voxels as the dense ``(z, y, x)`` block that was written."""

    name: str
    data: NDArray[np.float32]
    lo: tuple[int, int, int]                 # level indices (z, y, x) of data[0, 0, 0]
    grid_class: str
    active_voxels: int
    voxel_size: tuple[float, float, float]   # (x, y, z)
    metadata: dict[str, Any] = field(default_factory=dict)
    grid: Any = None                         # the openvdb grid, for its transform

    def index_to_world(self, index_xyz: Sequence[float]) -> tuple[float, float, float]:
        return tuple(self.grid.transform.indexToWorld(tuple(float(v) for v in index_xyz)))


def read_vdb(path: str | Path, name: str | None = None) -> dict[str, VdbGrid]:
    """Read a haarvol ``.vdb`` back (all grids, or grid ``name``), each as the dense
    ``(z, y, x)`` block its metadata describes (else its active bounding box)."""
    path = Path(path)
    openvdb = load_openvdb()
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    try:
        if name is None:
            grids, _ = openvdb.readAll(str(path))
        else:
            grids = [openvdb.read(str(path), name)]
    except KeyError:
        raise FormatError(f"{path}: no grid named {name!r}") from None
    except (OSError, RuntimeError, ValueError) as exc:
        raise FormatError(f"{path}: not a readable VDB file: {exc}") from None
    out: dict[str, VdbGrid] = {}
    for grid in grids:
        meta = dict(grid.metadata)
        if "haarvol_shape_zyx" in meta and "haarvol_lo_zyx" in meta:
            shape = tuple(int(v) for v in meta["haarvol_shape_zyx"])
            z0, y0, x0 = (int(v) for v in meta["haarvol_lo_zyx"])
            lo = z0, y0, x0
        else:
            (x0, y0, z0), (x1, y1, z1) = grid.evalActiveVoxelBoundingBox()
            lo, shape = (z0, y0, x0), (z1 - z0 + 1, y1 - y0 + 1, x1 - x0 + 1)
        dense = np.zeros(shape[::-1], np.float32)
        grid.copyToArray(dense, ijk=lo[::-1])
        out[grid.name] = VdbGrid(grid.name, np.ascontiguousarray(dense.transpose(2, 1, 0)), lo,
                                 str(grid.gridClass), int(grid.activeVoxelCount()),
                                 tuple(grid.transform.voxelSize()), meta, grid)
    return out

"""OME-Zarr multiscale images (OME-NGFF 0.4 on Zarr v2, 0.5 on Zarr v3), local or over HTTP.

The source is the finest dataset (the first listed) of the first multiscale, read through
zarr-python box by box: a read fetches only the chunks it covers, whatever their shape and
codecs. Axes are taken by name and type, in any order: the space axes ``z``, ``y``, ``x``
(a 2-D image is refused), at most one channel axis (``type: channel``, or named ``c``),
which becomes the trailing channel axis, and a time axis (``type: time``, or named ``t``)
of a single time point. The world frame is the dataset's ``scale`` then ``translation``,
followed by the multiscale's own (NGFF's order), converted to millimetres from each space
axis's ``unit`` (UDUNITS-2 lengths; an axis without one is taken as in mm). NGFF maps the
centre of a voxel, as haarvol does, and names no anatomy: the frame is ``unknown``
(docs/FORMATS.md, "OME-Zarr").

A local OME-Zarr is a folder (a Zarr v2 group, or a Zarr v3 ``zarr.json`` with
``attributes.ome``); a remote one is ``zarr://`` and its ``http(s)://`` URL, neuroglancer's
spelling, since a bare URL names a haarvol store.
"""

from __future__ import annotations

import itertools
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError, NetworkError
from haarvol.io.sources.base import Format, checked_spacing
from haarvol.volume.geometry import Geometry

__all__ = ["OmeZarrSource", "open_ome_zarr", "is_ome_zarr", "MM_PER_UNIT", "PREFIX", "FORMAT"]

# neuroglancer's name for a Zarr source; haarvol.store.bytes.is_store knows it is no store
PREFIX = "zarr://"

# the UDUNITS-2 lengths that NGFF lists for space axes: a length in one is ``value * times / over``
# millimetres, the smaller units divided so that 0.5 micrometer is exactly the double nearest 0.0005 mm
MM_PER_UNIT: dict[str, tuple[float, float]] = {
    "yoctometer": (1.0, 1e21), "zeptometer": (1.0, 1e18), "attometer": (1.0, 1e15), "femtometer": (1.0, 1e12),
    "picometer": (1.0, 1e9), "angstrom": (1.0, 1e7), "nanometer": (1.0, 1e6), "micrometer": (1.0, 1e3),
    "millimeter": (1.0, 1.0), "centimeter": (10.0, 1.0), "decimeter": (100.0, 1.0), "meter": (1e3, 1.0),
    "hectometer": (1e5, 1.0), "kilometer": (1e6, 1.0), "megameter": (1e9, 1.0), "gigameter": (1e12, 1.0),
    "terameter": (1e15, 1.0), "petameter": (1e18, 1.0), "exameter": (1e21, 1.0), "zettameter": (1e24, 1.0),
    "yottameter": (1e27, 1.0), "inch": (25.4, 1.0), "foot": (304.8, 1.0), "yard": (914.4, 1.0),
    "mile": (1609344.0, 1.0), "parsec": (3.0856775814913673e19, 1.0),
}
_SPACE = ("z", "y", "x")


def is_ome_zarr(path: Path) -> bool:
    """Whether ``path`` is ``zarr://...`` or a folder that is a Zarr v2 group (``.zattrs`` or
    ``.zgroup``) or a Zarr v3 group whose ``zarr.json`` has ``attributes.ome``; a haarvol
    store (a v3 group without them) is not."""
    if str(path).startswith(PREFIX.rstrip("/")):  # a Path collapses the prefix's "//"
        return True
    if (path / ".zattrs").is_file() or (path / ".zgroup").is_file():
        return True
    if not (path / "zarr.json").is_file():
        return False
    from haarvol.store.bytes import is_ome_zarr_group  # only for a Zarr v3 folder: a volume file's info stays light

    return is_ome_zarr_group(path)


@dataclass(frozen=True)
class _Axes:
    """Where each haarvol axis lies in the dataset's axes, and the units of z, y, x."""

    space: tuple[int, int, int]      # the dataset axes of z, y, x
    channel: int | None
    time: int | None
    units: tuple[str | None, str | None, str | None]


class OmeZarrSource:
    """The finest dataset of an OME-Zarr multiscale image, read box by box through zarr."""

    format = "ome-zarr"

    def __init__(self, location: str, array: Any, axes: _Axes, geometry: Geometry, dataset: str) -> None:
        self.name = location
        self.dataset = dataset          # the dataset's path in the group
        self._array: Any = array        # a zarr.Array (zarr is untyped here)
        self._axes = axes
        self.geometry = geometry
        self.spacing = geometry.spacing
        self.dtype: np.dtype[Any] = np.dtype(array.dtype).newbyteorder("=")
        spatial = tuple(int(array.shape[a]) for a in axes.space)
        self.channels = 1 if axes.channel is None else int(array.shape[axes.channel])
        self.shape: tuple[int, ...] = spatial + ((self.channels,) if self.channels > 1 else ())

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        if self._array is None:
            raise InvalidInputError(f"{self.name}: the OME-Zarr source is closed")
        axes = self._axes
        selection: list[int | slice] = [0] * len(self._array.shape)
        for axis, lo, hi in zip(axes.space, start, stop):
            selection[axis] = slice(int(lo), int(hi))
        if axes.channel is not None:
            selection[axes.channel] = slice(None)
        try:
            box = np.asarray(self._array[tuple(selection)])
        except Exception as exc:  # a codec's own error on a damaged chunk: one clear error naming the chunk
            where = "/".join(filter(None, (self.name, self.dataset, self._damaged_chunk(selection))))
            raise FormatError(f"{where}: cannot read box {tuple(start)}..{tuple(stop)}: "
                              f"{type(exc).__name__}: {exc}") from exc
        # the axes left after the integer (time) index, in dataset order -> z, y, x[, c]
        kept = [a for a in range(len(selection)) if a != axes.time]
        order = [kept.index(a) for a in axes.space]
        if axes.channel is not None:
            order.append(kept.index(axes.channel))
        out = box.transpose(order)
        if self.channels == 1 and axes.channel is not None:
            out = out[..., 0]
        return np.ascontiguousarray(out, dtype=self.dtype)

    def _damaged_chunk(self, selection: list[int | slice]) -> str | None:
        """The key of the first stored chunk (or shard) of ``selection`` that does not read, read one by one."""
        array = self._array
        grid = array.shards or array.chunks
        ranges = []
        for item, edge, n in zip(selection, grid, array.shape):
            lo, hi = (item, item + 1) if isinstance(item, int) else (item.start or 0, n if item.stop is None
                                                                      else item.stop)
            ranges.append(range(lo // edge, -(-hi // edge)))
        for coords in itertools.product(*ranges):
            try:
                array[tuple(slice(c * edge, (c + 1) * edge) for c, edge in zip(coords, grid))]
            except Exception:  # the damaged one
                key: str = array.metadata.encode_chunk_key(coords)
                return key
        return None

    def close(self) -> None:
        self._array = None


def open_ome_zarr(source: str | Path) -> OmeZarrSource:
    """Open the finest level of an OME-Zarr image: a folder, ``zarr://`` a URL or a folder."""
    try:
        import zarr
        from zarr.storage import FsspecStore, LocalStore
    except ImportError as exc:
        raise MissingDependencyError(f"{source}: OME-Zarr needs zarr ({exc}): pip install haarvol[io]") from None
    location = str(source).removeprefix(PREFIX)
    remote = "://" in location and not location.startswith("file://")
    try:
        store = (FsspecStore.from_url(location, read_only=True) if remote
                 else LocalStore(location.removeprefix("file://"), read_only=True))
        group = zarr.open_group(store, mode="r")
    except ImportError as exc:  # fsspec's HTTP filesystem needs aiohttp
        raise MissingDependencyError(f"{location}: remote OME-Zarr needs {exc.name}: pip install haarvol[io]") \
            from None
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, NotADirectoryError) as exc:
        raise FormatError(f"{location}: no Zarr group there ({type(exc).__name__}: {exc})") from None
    except (OSError, ValueError, TypeError) as exc:  # unreachable host, malformed JSON
        error = NetworkError if remote and isinstance(exc, OSError) else FormatError
        raise error(f"{location}: cannot open the Zarr group: {type(exc).__name__}: {exc}") from None
    version, multiscale = _multiscale(location, group.attrs.asdict())
    datasets = multiscale.get("datasets")
    if not isinstance(datasets, list) or not datasets or not isinstance(datasets[0], Mapping):
        raise FormatError(f"{location}: multiscales[0].datasets: expected a non-empty list of datasets, "
                          f"found {datasets!r}")
    finest = datasets[0]
    path = finest.get("path")
    if not isinstance(path, str) or not path:
        raise FormatError(f"{location}: multiscales[0].datasets[0].path: expected a path, found {path!r}")
    try:
        array = group[path]
    except KeyError:
        raise FormatError(f"{location}: multiscales[0].datasets[0].path {path!r}: no such array in the group") \
            from None
    if not isinstance(array, zarr.Array):
        raise FormatError(f"{location}/{path}: expected an array (the finest dataset), found a group")
    axes = _read_axes(location, multiscale.get("axes"), tuple(int(n) for n in array.shape))
    scale, translation = _transforms(location, "multiscales[0].datasets[0]", finest, array.ndim)
    if multiscale.get("coordinateTransformations") is not None:
        outer_scale, outer_translation = _transforms(location, "multiscales[0]", multiscale, array.ndim)
        translation = [s * t + u for s, t, u in zip(outer_scale, translation, outer_translation)]
        scale = [s * t for s, t in zip(outer_scale, scale)]
    geometry = _geometry(location, version, axes, scale, translation)
    return OmeZarrSource(location, array, axes, geometry, path)


def _multiscale(location: str, attributes: Mapping[str, Any]) -> tuple[str, Mapping[str, Any]]:
    """``(version, the first multiscale)`` of a group's attributes: 0.5's ``ome`` or 0.4's own."""
    ome = attributes.get("ome", attributes)
    where = "attributes.ome" if "ome" in attributes else "attributes"
    multiscales = ome.get("multiscales") if isinstance(ome, Mapping) else None
    if not isinstance(multiscales, list) or not multiscales or not isinstance(multiscales[0], Mapping):
        found = sorted(ome) if isinstance(ome, Mapping) else ome
        raise FormatError(f"{location}: not an OME-Zarr multiscale image: {where}.multiscales missing or empty "
                          f"(found {where} keys {found!r})")
    first = multiscales[0]
    version = ome.get("version", first.get("version", "unversioned"))
    return str(version), first


def _read_axes(location: str, axes: object, shape: tuple[int, ...]) -> _Axes:
    where = f"{location}: multiscales[0].axes"
    if not isinstance(axes, list) or not all(isinstance(a, Mapping) and isinstance(a.get("name"), str)
                                             for a in axes):
        raise FormatError(f"{where}: expected a list of objects with a name, found {axes!r}")
    if len(axes) != len(shape):
        raise FormatError(f"{where}: {len(axes)} axes for the finest dataset's {len(shape)} dimensions {shape}")
    space: dict[str, int] = {}
    channel = time = None
    for index, axis in enumerate(axes):
        name, kind = axis["name"], axis.get("type")
        if kind == "time" or (kind is None and name == "t"):
            if time is not None or shape[index] != 1:
                raise FormatError(f"{where}: axis {name!r} (time) holds {shape[index]} time points; haarvol reads "
                                  "a volume at a single time point")
            time = index
        elif kind == "channel" or (kind is None and name == "c"):
            if channel is not None:
                raise FormatError(f"{where}: a second channel axis {name!r}; haarvol reads one")
            channel = index
        elif name in _SPACE and kind in ("space", None) and name not in space:
            space[name] = index
        else:
            raise FormatError(f"{where}: axis {name!r} (type {kind!r}): haarvol reads the axes t, c, z, y, x")
    if len(space) < 3:
        missing = ", ".join(n for n in _SPACE if n not in space)
        raise FormatError(f"{where}: a {len(space)}-D image (no space axis {missing}); haarvol reads 3-D volumes")
    units = []
    for name in _SPACE:
        unit = axes[space[name]].get("unit")
        if unit is not None and unit not in MM_PER_UNIT:
            raise FormatError(f"{where}: axis {name!r}: unit {unit!r} is not a length NGFF names "
                              "(micrometer, nanometer, millimeter...)")
        units.append(unit)
    z, y, x = (space[n] for n in _SPACE)
    return _Axes((z, y, x), channel, time, (units[0], units[1], units[2]))


def _transforms(location: str, where: str, node: Mapping[str, Any], ndim: int) -> tuple[list[float], list[float]]:
    """The ``scale`` (required) and ``translation`` (default 0) of ``node``'s
    ``coordinateTransformations``: NGFF allows a scale, then at most one translation."""
    transforms = node.get("coordinateTransformations")
    field = f"{location}: {where}.coordinateTransformations"
    if not isinstance(transforms, list) or not 1 <= len(transforms) <= 2 or \
            not all(isinstance(t, Mapping) for t in transforms):
        raise FormatError(f"{field}: expected a scale and an optional translation, found {transforms!r}")
    kinds = [t.get("type") for t in transforms]
    if kinds not in (["scale"], ["scale", "translation"]):
        raise FormatError(f"{field}: expected the types ['scale'] or ['scale', 'translation'], found {kinds}")
    scale = _numbers(transforms[0].get("scale"), ndim, f"{field}[0].scale")
    translation = (_numbers(transforms[1].get("translation"), ndim, f"{field}[1].translation")
                   if len(transforms) == 2 else [0.0] * ndim)
    return scale, translation


def _numbers(values: object, ndim: int, field: str) -> list[float]:
    numbers_found = values if isinstance(values, list) else []
    good = [float(v) for v in numbers_found if isinstance(v, numbers.Real) and not isinstance(v, bool)]
    if len(good) != len(numbers_found) or len(good) != ndim or not all(map(math.isfinite, good)):
        raise FormatError(f"{field}: expected {ndim} finite numbers (one per axis), found {values!r}")
    return good


def _geometry(location: str, version: str, axes: _Axes, scale: list[float], translation: list[float]) -> Geometry:
    factors = [MM_PER_UNIT[u] if u is not None else (1.0, 1.0) for u in axes.units]
    dz, dy, dx = checked_spacing([scale[a] * times / over for a, (times, over) in zip(axes.space, factors)],
                                 f"{location}: the finest dataset's voxel size in mm (scale of z, y, x)")
    tz, ty, tx = (translation[a] * times / over for a, (times, over) in zip(axes.space, factors))
    named = sorted({u for u in axes.units if u is not None})
    words = ", ".join(named) if named else "no unit (taken as mm)"
    return Geometry(((0.0, 0.0, dx, tx), (0.0, dy, 0.0, ty), (dz, 0.0, 0.0, tz), (0.0, 0.0, 0.0, 1.0)),
                    "unknown", f"OME-Zarr {version} (scale and translation in {words}; NGFF names no anatomy)")


FORMAT: Format = Format(
    name="ome-zarr", description=f"OME-Zarr 0.4/0.5 image: a folder, or {PREFIX} and its URL",
    suffixes=(), detect=is_ome_zarr, extra="io", keeps=("spacing", "frame"),
    open=lambda path, budget: open_ome_zarr(path),
)

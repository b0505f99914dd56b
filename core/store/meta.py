"""A store's metadata (``docs/FORMAT.md``): the group's, the ``haarvol`` attribute of its
root ``zarr.json`` (:class:`StoreMeta` with a :class:`LevelInfo` per level, written by
:meth:`StoreMeta.to_attrs` and read back by :meth:`StoreMeta.from_attrs`), and what the
reader relies on in each array's ``zarr.json`` (:class:`ArrayMeta`). Each checks its own
fields wherever it is built, so an encoder cannot write what a reader refuses.

The world frame is the ``geometry`` field (:class:`~haarvol.volume.geometry.Geometry`); a
store written before it existed reads as the unknown frame of its spacing. Derived from it,
for tools that read OME-NGFF-style metadata, ``coordinateTransformations`` lists each
level's scale, translation (axis-aligned frames) and full affine; a reader ignores them.

``values`` (:class:`~haarvol.volume.stats.ValueStats`) and ``modality``
(:class:`~haarvol.volume.stats.Modality`) are what the encoder found in the source, for
``auto`` transfer presets; a store written before them reads both as None.

A sealed store (``docs/FORMAT.md``, "Integrity: manifests and generations") adds
``generation``, ``manifests`` (each array's ``zarr.json`` hash) and ``root_checksum``
(:func:`canonical_hash` of the attribute without it), checked by :meth:`StoreMeta.from_attrs`
after the fields; a store written before them reads with ``generation`` None."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from haarvol.codecs.base import Codec, ValueTransform
from haarvol.codecs.registry import codec_for_chain, codec_from_dict, transform_from_dict
from haarvol.errors import FormatError, InvalidInputError
from haarvol.transform.plan import MODES, Mode, Plan, plan
from haarvol.volume.geometry import Geometry
from haarvol.volume.stats import Modality, ValueStats

FORMAT_VERSION = 2  # the newest this haarvol reads and writes
# the version of a store whose details are narrowed by a value span (``detail_span``): a
# version-1 reader would plan the default detail type and misread them; other stores stay 1
NARROW_DETAILS_VERSION = 2


ATTRIBUTE = "haarvol"
# the fields of a sealed store's integrity, all present or all absent
INTEGRITY_FIELDS = ("generation", "manifests", "root_checksum")
# the default of StoreMeta.geometry, replaced by the unknown frame of the store's spacing
_NO_GEOMETRY = Geometry.from_spacing((1.0, 1.0, 1.0), source_frame="(not given)")


def array_path(level: int, key: str | None) -> str:
    """Name of the approximation (``key=None``) or of a detail subband inside the group."""
    return "approx" if key is None else f"levels/{level}/{key}"


@dataclass(frozen=True)
class LevelInfo:
    """A level's stored bytes and its error against the full-resolution data."""

    level: int
    shape: tuple[int, ...]
    stored_bytes: int
    max_abs: float
    rmse: float
    psnr: float

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["shape"] = list(self.shape)
        # JSON has no infinities: "inf" (an exact level) and "-inf" (a constant reference
        # with a non-zero error) are written as strings
        out["psnr"] = ("inf" if self.psnr > 0 else "-inf") if math.isinf(self.psnr) else self.psnr
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LevelInfo:
        psnr = data["psnr"]
        if psnr is None:  # written by the first encoders of format 1 for an exact level
            psnr = "inf"
        if isinstance(psnr, str) and psnr not in ("inf", "-inf"):
            raise ValueError(f"psnr {psnr!r} is neither a number nor 'inf' / '-inf'")
        return cls(int(data["level"]), tuple(int(n) for n in data["shape"]), int(data["stored_bytes"]),
                   float(data["max_abs"]), float(data["rmse"]), float(psnr))


@dataclass(frozen=True)
class StoreMeta:
    """Everything the ``haarvol`` attribute of a store's root group says."""

    shape: tuple[int, ...]
    dtype: np.dtype[Any]
    channels: int
    spacing: tuple[float, float, float]
    levels: int
    mode: Mode
    approx_dtype: np.dtype[Any]
    detail_dtype: np.dtype[Any]
    codec: Codec
    brick: int
    chunks: tuple[tuple[int, ...], ...]  # chunk shape of level k's subbands at [k - 1]; approx last
    level_info: tuple[LevelInfo, ...] = ()  # coarsest first
    complete: bool = False
    source: str = ""
    format_version: int = 1  # NARROW_DETAILS_VERSION where detail_span is set; else 1, which every reader reads
    quantizer: ValueTransform | None = None  # error-bounded lossy store: the coefficients code its indices
    geometry: Geometry = _NO_GEOMETRY  # the world frame; not given: the unknown frame of ``spacing``
    values: ValueStats | None = None  # the source's value statistics; None: written before they were recorded
    modality: Modality | None = None  # CT, MR or unknown, and why; None as for ``values``
    generation: str | None = None  # the sealed content's id; None: not sealed (incomplete, or written before)
    manifests: tuple[tuple[str, str], ...] = ()  # (array path, hash of its zarr.json) of a sealed store
    # the width of the interval the coded values lie in, when it narrows the detail dtype
    # (haarvol.transform.plan.coefficient_dtypes); None: the dtype's own width
    detail_span: int | None = None

    def manifest_hash(self, path: str) -> str | None:
        """The hash the root records for the array ``path``'s ``zarr.json``; None if unsealed or unknown."""
        return dict(self.manifests).get(path)

    @property
    def plan(self) -> Plan:
        coded = self.dtype if self.quantizer is None else self.quantizer.index_dtype
        return plan(self.shape, self.levels, coded, mode=self.mode,
                    channel_axis=-1 if self.channels > 1 else None, span=self.detail_span)

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        return self.shape[0], self.shape[1], self.shape[2]

    def stored_dtype(self, key: str | None) -> np.dtype[Any]:
        if key is None or not self.codec.zigzag or self.mode != "lossless":
            return self.approx_dtype if key is None else self.detail_dtype
        return np.dtype(f"u{self.detail_dtype.itemsize}")

    def chunk_shape(self, level: int, key: str | None) -> tuple[int, ...]:
        return self.chunks[-1] if key is None else self.chunks[level - 1]

    def to_attrs(self) -> dict[str, Any]:
        lossy = {} if self.quantizer is None else {"quantizer": self.quantizer.to_dict()}
        recorded = {} if self.values is None else {"values": self.values.to_dict()}
        if self.modality is not None:
            recorded["modality"] = self.modality.to_dict()
        attrs = {
            "format_version": self.format_version,
            "source": self.source,
            "shape": list(self.shape),
            "dtype": self.dtype.str,
            "channels": self.channels,
            "spacing": list(self.spacing),
            "levels": self.levels,
            "mode": self.mode,
            "approx_dtype": self.approx_dtype.str,
            "detail_dtype": self.detail_dtype.str,
            "codec": self.codec.to_dict(),
            "brick": self.brick,
            "chunks": [list(c) for c in self.chunks],
            "level_info": [i.to_dict() for i in self.level_info],
            "complete": self.complete,
            "geometry": self.geometry.to_dict(),
            "coordinateTransformations": [self._level_transforms(k) for k in range(self.levels + 1)],
            **lossy,
            **recorded,
        }
        if self.detail_span is not None:
            attrs["detail_span"] = self.detail_span
        if self.generation is not None:
            attrs.update(generation=self.generation, manifests=dict(self.manifests))
            attrs["root_checksum"] = canonical_hash(attrs)
        return attrs

    def _level_transforms(self, level: int) -> dict[str, Any]:
        """Level ``level``'s OME-NGFF-style transforms of its array axes (z, y, x[, c]):
        ``scale`` its spacing; ``translation``, for an axis-aligned frame, where its voxel 0
        lies along the world axis each index axis runs along, signed in the index's
        direction (for +X/+Y/+Z index directions, the world coordinates of its origin);
        ``affine`` the level's full affine, for every frame."""
        geometry = self.geometry.level(level)
        channel = [1.0] if self.channels > 1 else []
        transforms: list[dict[str, Any]] = [{"type": "scale", "scale": [*geometry.spacing, *channel]}]
        if not geometry.oblique:
            matrix = geometry.matrix
            translation = []
            for column in matrix[:3, :3].T:  # index axis z, y, x: the world axis it runs along, and which way
                world = int(np.argmax(np.abs(column)))
                translation.append(float(np.sign(column[world]) * matrix[world, 3]))
            transforms.append({"type": "translation", "translation": translation + [0.0] * len(channel)})
        return {"level": level, "coordinateTransformations": transforms, "affine": geometry.to_dict()["affine"]}

    @classmethod
    def from_attrs(cls, attrs: Any, where: str) -> StoreMeta:
        if not isinstance(attrs, dict) or ATTRIBUTE not in attrs:
            raise FormatError(f"{where}: not a haarvol store (no '{ATTRIBUTE}' attribute in zarr.json)")
        data = attrs[ATTRIBUTE]
        version = data.get("format_version") if isinstance(data, dict) else None
        if not isinstance(version, int):
            raise FormatError(f"{where}: field format_version: expected an integer, found {version!r}")
        if version > FORMAT_VERSION:
            raise FormatError(f"{where}: field format_version: store format {version} is newer than this "
                              f"haarvol reads ({FORMAT_VERSION}); upgrade haarvol")
        try:
            meta = cls(
                shape=_int_tuple(data["shape"], "shape"),
                dtype=_dtype(data["dtype"], "dtype"),
                channels=_int(data["channels"], "channels"),
                spacing=_spacing(data["spacing"]),
                levels=_int(data["levels"], "levels"),
                mode=_mode(data["mode"]),
                approx_dtype=_dtype(data["approx_dtype"], "approx_dtype"),
                detail_dtype=_dtype(data["detail_dtype"], "detail_dtype"),
                codec=codec_from_dict(data["codec"]),
                brick=_int(data["brick"], "brick"),
                chunks=tuple(_int_tuple(c, "chunks") for c in data["chunks"]),
                level_info=_level_infos(data["level_info"]),
                complete=_bool(data["complete"], "complete"),
                source=str(data.get("source", "")),
                format_version=version,
                quantizer=transform_from_dict(data["quantizer"]) if "quantizer" in data else None,
                geometry=Geometry.from_dict(data["geometry"], "field geometry") if "geometry" in data else _NO_GEOMETRY,
                values=ValueStats.from_dict(data["values"]) if "values" in data else None,
                modality=Modality.from_dict(data["modality"]) if "modality" in data else None,
                detail_span=_int(data["detail_span"], "detail_span") if "detail_span" in data else None,
            )
            integrity = _integrity(data)  # after every field's and rule's own check: those name the field
            return replace(meta, **integrity) if integrity else meta
        except KeyError as exc:
            raise FormatError(f"{where}: field {exc.args[0]} is missing") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, (FormatError, InvalidInputError)):  # a field's own check, or __post_init__'s
                raise FormatError(f"{where}: {exc}") from None
            raise FormatError(f"{where}: malformed haarvol attributes: {exc}") from None

    def __post_init__(self) -> None:
        """The rules between the fields (a store that breaks one is refused by every
        reader): an :class:`InvalidInputError` naming the field."""
        if len(self.shape) not in (3, 4) or any(n <= 0 for n in self.shape):
            raise InvalidInputError(f"field shape: expected 3 or 4 positive lengths, found {list(self.shape)}")
        if (self.shape[3] if len(self.shape) == 4 else 1) != self.channels:
            raise InvalidInputError(f"field channels: {self.channels} does not match shape {list(self.shape)}")
        if len(self.spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in self.spacing):
            raise InvalidInputError(f"field spacing: expected three positive numbers, found {self.spacing}")
        if self.geometry is _NO_GEOMETRY:
            object.__setattr__(self, "geometry", Geometry.from_spacing(self.spacing))
        elif not isinstance(self.geometry, Geometry):
            raise InvalidInputError(f"field geometry: expected a Geometry, found {type(self.geometry).__name__}")
        q = self.quantizer
        if q is not None and (q.source_dtype != self.dtype.newbyteorder("=") or self.mode != "lossless"):
            raise InvalidInputError(f"field quantizer: source dtype {q.source_dtype} in {self.mode} mode; "
                                    f"expected the store's dtype {self.dtype} in lossless mode")
        if self.detail_span is not None and (self.detail_span < 0 or self.format_version < NARROW_DETAILS_VERSION):
            raise InvalidInputError(f"field detail_span: {self.detail_span} in a format {self.format_version} store; "
                                    f"expected a non-negative width in format {NARROW_DETAILS_VERSION} or later")
        try:
            p = self.plan
        except (InvalidInputError, ValueError) as exc:
            raise InvalidInputError(f"fields shape/dtype/levels/mode are inconsistent: {exc}") from None
        if (p.approx_dtype, p.detail_dtype) != (self.approx_dtype, self.detail_dtype):
            raise InvalidInputError(
                f"fields approx_dtype/detail_dtype: expected {p.approx_dtype}/{p.detail_dtype} for "
                f"{self.dtype} in {self.mode} mode, found {self.approx_dtype}/{self.detail_dtype}"
            )
        if len(self.chunks) != self.levels + 1 or any(len(c) != len(self.shape) or min(c) < 1 for c in self.chunks):
            raise InvalidInputError(f"field chunks: expected {self.levels + 1} chunk shapes of "
                                    f"{len(self.shape)} positive lengths, found {[list(c) for c in self.chunks]}")
        if self.complete and [i.level for i in self.level_info] != list(range(self.levels, -1, -1)):
            raise InvalidInputError(f"field level_info: expected levels {self.levels}..0, "
                                    f"found {[i.level for i in self.level_info]}")


@dataclass(frozen=True)
class ArrayMeta:
    """What the reader relies on in an array's ``zarr.json``, checked (:meth:`from_document`)."""

    shape: tuple[int, ...]
    chunks: tuple[int, ...]  # the regular grid's chunk shape
    dtype: np.dtype[Any]  # in the byte order of the stored values
    zigzag: bool  # attribute zigzag: the values are zigzag-mapped details
    codec: Codec  # what decodes the chunks
    codecs: tuple[dict[str, Any], ...]  # the codec chain as the document lists it

    def __post_init__(self) -> None:
        if any(n < 0 for n in self.shape):
            raise InvalidInputError(f"field shape: expected non-negative lengths, found {list(self.shape)}")
        if len(self.chunks) != len(self.shape) or min(self.chunks, default=1) < 1:
            raise InvalidInputError(f"field chunk_grid: expected a regular grid of {len(self.shape)} positive "
                                    f"lengths, found {list(self.chunks)}")

    @classmethod
    def from_document(cls, document: Any, where: str) -> ArrayMeta:
        """The array metadata of the parsed ``zarr.json`` ``document``; a
        :class:`FormatError` naming ``where`` for anything else."""
        try:
            if document["zarr_format"] != 3 or document["node_type"] != "array":
                raise FormatError(f"{where}: expected a zarr v3 array")
            grid = document["chunk_grid"]
            if grid.get("name") != "regular":
                raise FormatError(f"{where}: field chunk_grid: expected a regular grid, found {grid.get('name')!r}")
            encoding = document.get("chunk_key_encoding", {"name": "default"})
            separator = encoding.get("configuration", {}).get("separator", "/")
            if encoding.get("name") != "default" or separator != "/":
                raise FormatError(f"{where}: field chunk_key_encoding: expected default with '/' separator")
            codecs = tuple(document["codecs"])
            codec = codec_for_chain(list(codecs), where)
            # zarr's bytes codec says the byte order; a codec serializing the array itself writes little-endian
            serializer = (codecs[0].get("configuration") or {}) if codecs[0].get("name") == "bytes" else {}
            endian = serializer.get("endian", "little")
            return cls(tuple(int(n) for n in document["shape"]),
                       tuple(int(n) for n in grid["configuration"]["chunk_shape"]),
                       np.dtype(document["data_type"]).newbyteorder("<" if endian == "little" else ">"),
                       bool((document.get("attributes") or {}).get("zigzag", False)), codec, codecs)
        except FormatError:
            raise
        except InvalidInputError as exc:  # __post_init__
            raise FormatError(f"{where}: {exc}") from None
        except (AttributeError, TypeError, ValueError, KeyError, IndexError, OverflowError) as exc:
            # a field missing or of the wrong JSON type (null, a number for an object, Infinity for a length)
            raise FormatError(f"{where}: malformed array metadata: {type(exc).__name__}: {exc}") from None


def canonical_hash(data: dict[str, Any]) -> str:
    """``sha256:`` and the hex digest of ``data``'s canonical JSON (sorted keys, no spaces,
    shortest float forms, UTF-8): what was written and what is parsed back hash alike."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()


def _integrity(data: dict[str, Any]) -> dict[str, Any]:
    """The generation and manifest hashes of a sealed root, its checksum verified (after the
    other fields: a malformed field is named, a well-formed but changed one fails here)."""
    present = [name for name in INTEGRITY_FIELDS if name in data]
    if not present:
        return {}
    if len(present) != len(INTEGRITY_FIELDS):
        missing = [name for name in INTEGRITY_FIELDS if name not in data]
        raise FormatError(f"field {missing[0]}: missing from a sealed root (it has {', '.join(present)})")
    stored, generation, manifests = data["root_checksum"], data["generation"], data["manifests"]
    computed = canonical_hash({name: value for name, value in data.items() if name != "root_checksum"})
    if stored != computed:
        raise FormatError(f"the root zarr.json fails its checksum: expected {stored}, computed {computed}")
    if not isinstance(generation, str) or not generation:
        raise FormatError(f"field generation: expected a string, found {generation!r}")
    if not isinstance(manifests, dict) or not all(isinstance(v, str) for v in manifests.values()):
        raise FormatError(f"field manifests: expected an object of hash strings, found {manifests!r}")
    return {"generation": generation, "manifests": tuple(sorted(manifests.items()))}


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise FormatError(f"field {name}: expected true or false, found {value!r}")
    return value


def _spacing(value: Any) -> tuple[float, float, float]:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise FormatError(f"field spacing: expected a list of numbers, found {value!r}")
    spacing = tuple(float(v) for v in value)
    if len(spacing) != 3:
        raise FormatError(f"field spacing: expected three positive numbers, found {spacing}")
    return spacing


def _mode(value: Any) -> Mode:
    if not isinstance(value, str) or value not in MODES:
        raise FormatError(f"field mode: expected one of {MODES}, found {value!r}")
    return value


def _level_infos(value: Any) -> tuple[LevelInfo, ...]:
    if not isinstance(value, list):
        raise FormatError(f"field level_info: expected a list, found {value!r}")
    infos = []
    for i, entry in enumerate(value):
        try:
            infos.append(LevelInfo.from_dict(entry))
        except KeyError as exc:
            raise FormatError(f"field level_info: entry {i} has no {exc.args[0]!r}") from None
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: int(Infinity)
            raise FormatError(f"field level_info: entry {i} is malformed: {exc}") from None
    return tuple(infos)


def _int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise FormatError(f"field {name}: expected a non-negative integer, found {value!r}")
    return value


def _int_tuple(value: Any, name: str) -> tuple[int, ...]:
    if not isinstance(value, list):
        raise FormatError(f"field {name}: expected a list of integers, found {value!r}")
    return tuple(_int(v, name) for v in value)


def _dtype(value: Any, name: str) -> np.dtype[Any]:
    if not isinstance(value, str):  # np.dtype(None) would be float64
        raise FormatError(f"field {name}: {value!r} is not a dtype string")
    try:
        dt = np.dtype(value)
    except TypeError:
        raise FormatError(f"field {name}: {value!r} is not a dtype") from None
    if dt.kind not in "iuf":
        raise FormatError(f"field {name}: {dt} is not an integer or float dtype")
    return dt

"""The two kinds of plug-in a store names in its group metadata: the :class:`Codec`
that codes its chunks (field ``codec``) and the :class:`ValueTransform` of a lossy store
(field ``quantizer``). :mod:`haarvol.codecs.registry` finds them by name."""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError
from haarvol.transform.haar import compiled_kernel


def refuse_unknown_parameters(data: dict[str, Any], known: Sequence[str], field: str = "codec") -> None:
    """A parameter of the metadata field ``field`` this haarvol does not know may change
    the bit stream or the values (as the codec's ``predict`` did): refuse the store rather
    than read it wrong."""
    unknown = sorted(set(data) - {"name", *known})
    if unknown:
        raise FormatError(f"{field} {data!r}: field(s) {', '.join(unknown)} unknown to this haarvol (it knows "
                          f"{', '.join(known)}); the store was written by a newer version: upgrade haarvol")


def zigzag(detail: NDArray[Any]) -> NDArray[Any]:
    """Signed detail coefficients -> unsigned of the same width (0, -1, 1, -2 -> 0, 1, 2, 3):
    the map of the detail arrays of a codec whose :attr:`Codec.zigzag` is true."""
    bits = detail.dtype.itemsize * 8
    mapped: NDArray[Any] = ((detail << 1) ^ (detail >> (bits - 1))).view(f"u{detail.dtype.itemsize}")
    return mapped


def zigzag_as(detail: NDArray[Any], stored: np.dtype[Any]) -> NDArray[Any]:
    """:func:`zigzag` of ``detail`` cast to the unsigned ``stored`` dtype (truncating as
    numpy's unsafe cast does: exact for narrowed details), C-contiguous: in one pass of
    the C kernel where it is built."""
    kernel = compiled_kernel()
    if kernel is None or not detail.flags.c_contiguous or not detail.dtype.isnative or not stored.isnative:
        return np.ascontiguousarray(zigzag(detail), stored)
    out = np.empty(detail.shape, stored)
    kernel.zigzag(detail, detail.dtype.itemsize, out, stored.itemsize)
    return out


def unzigzag(stored: NDArray[Any], detail_dtype: np.dtype[Any]) -> NDArray[Any]:
    """The inverse of :func:`zigzag`."""
    signed = stored.view(detail_dtype)
    detail: NDArray[Any] = ((stored >> 1).view(detail_dtype)) ^ -(signed & 1)
    return detail


def unzigzag_in_place(stored: NDArray[Any], detail_dtype: np.dtype[Any]) -> NDArray[Any]:
    """:func:`unzigzag` overwriting ``stored`` (C-contiguous, writable, native byte order), in
    the C kernel where it is built; the values, viewed as ``detail_dtype``."""
    kernel = compiled_kernel()
    if kernel is not None and stored.flags.c_contiguous:
        kernel.unzigzag(stored, stored.dtype.itemsize)
    else:
        stored[...] = unzigzag(stored, detail_dtype).view(stored.dtype)
    detail: NDArray[Any] = stored.view(detail_dtype)
    return detail


def little_endian(chunk: NDArray[Any]) -> NDArray[Any]:
    """``chunk`` C-contiguous and little-endian (the byte order of every store): itself
    where it already is."""
    ordered: NDArray[Any] = np.ascontiguousarray(chunk).astype(chunk.dtype.newbyteorder("<"), copy=False)
    return ordered


def little_endian_bytes(chunk: NDArray[Any]) -> bytes:
    """The values of ``chunk`` in C order, little-endian."""
    return little_endian(chunk).tobytes()


def array_from_bytes(raw: bytes, shape: tuple[int, ...], dtype: np.dtype[Any], where: str,
                     what: str = "decoded chunk") -> NDArray[Any]:
    """``raw`` as a chunk of ``shape`` and ``dtype`` (in its byte order), returned in native
    byte order; a :class:`FormatError` naming ``where`` unless ``raw`` is exactly that size."""
    expected = math.prod(shape) * dtype.itemsize
    if len(raw) != expected:
        raise FormatError(f"{where}: {what} is {len(raw)} bytes, expected {expected} "
                          f"({list(shape)} x {dtype.newbyteorder('=')})")
    return np.frombuffer(raw, dtype).reshape(shape).astype(dtype.newbyteorder("="))


def to_native_in_place(chunk: NDArray[Any], stored: np.dtype[Any]) -> NDArray[Any]:
    """``chunk``, whose bytes hold values of ``stored`` (a little- or big-endian dtype), as
    values in native byte order, swapped in place where the orders differ."""
    native = stored.newbyteorder("=")
    if stored != native:
        chunk.view(stored).byteswap(inplace=True)
    return chunk.view(native)


class Codec(ABC):
    """How a store's chunks are coded, one codec per store (in the style of zarr-python's
    ``zarr.abc.codec``): zarr-python writes the chunks through :meth:`zarr_serializer`
    and :meth:`zarr_compressors`, haarvol's reader recognises the chain in each array's
    ``zarr.json`` (:attr:`zarr_chain`, :meth:`from_chain`), checks the chunk's crc32c
    and decodes the rest with :meth:`decode_chunk`.

    A codec codes every coefficient dtype a store holds (signed and unsigned integers of
    1, 2, 4 and 8 bytes, float32 and float64) and every chunk shape, an edge chunk of one
    voxel included; it is constructible without arguments (its defaults: what
    ``haarvol encode --codec`` writes). The defaults of :meth:`to_dict` and :meth:`from_dict`
    serve a frozen dataclass whose fields are its parameters; register a subclass with
    :func:`haarvol.codecs.registry.register_codec`.
    """

    name: ClassVar[str]  # the group metadata's codec name
    cli_name: ClassVar[str]  # the ``haarvol encode --codec`` choice
    cli_help: ClassVar[str]  # what ``haarvol encode --help`` says of it
    zarr_chain: ClassVar[tuple[str, ...]]  # the zarr codec names in every array's zarr.json, crc32c last

    @property
    def zigzag(self) -> bool:
        """Whether the detail arrays of a lossless store hold zigzag-mapped (unsigned) coefficients."""
        return False

    @property
    def predict(self) -> bool:
        """Whether the detail arrays of a lossless store hold cross-level prediction residuals."""
        return False

    def to_dict(self) -> dict[str, Any]:
        """The group metadata's ``codec`` field."""
        if not dataclasses.is_dataclass(self):
            raise TypeError(f"{type(self).__qualname__} is not a dataclass: it must define to_dict itself")
        return {"name": self.name, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, data: Any) -> Self:
        """The codec a ``codec`` field describes; missing parameters take their defaults,
        unknown ones are refused (:func:`refuse_unknown_parameters`)."""
        if not isinstance(data, dict) or data.get("name") != cls.name:
            raise FormatError(f"codec {data!r}: expected name {cls.name!r}")
        if not dataclasses.is_dataclass(cls):
            raise TypeError(f"{cls.__qualname__} is not a dataclass: it must define from_dict itself")
        known = tuple(f.name for f in dataclasses.fields(cls))
        refuse_unknown_parameters(data, known)
        try:
            return cls(**{k: data[k] for k in known if k in data})
        except (TypeError, InvalidInputError) as exc:
            raise FormatError(f"codec {data!r}: {exc}") from None

    @abstractmethod
    def encode_chunk(self, chunk: NDArray[Any]) -> bytes:
        """The bytes zarr-python's chain stores for a whole chunk, without the crc32c."""

    @abstractmethod
    def decode_chunk(self, body: bytes, shape: tuple[int, ...], dtype: np.dtype[Any], where: str) -> NDArray[Any]:
        """The chunk of ``shape`` and ``dtype`` (the array's, in the byte order its chain
        gives) that ``body`` (the chunk without its crc32c) codes, in native byte order; a
        :class:`FormatError` naming ``where`` for any malformed body, never a wrong size."""

    @abstractmethod
    def zarr_serializer(self) -> Any:
        """The array -> bytes codec zarr-python writes with (``"auto"``: its ``bytes``)."""

    @abstractmethod
    def zarr_compressors(self, itemsize: int) -> list[Any]:
        """The bytes -> bytes codecs after the serializer for values of ``itemsize`` bytes, a
        ``zarr.codecs.Crc32cCodec`` last (the reader checks every chunk's checksum)."""

    @classmethod
    @abstractmethod
    def from_chain(cls, codecs: list[dict[str, Any]], where: str) -> Self:
        """The codec that decodes the chunks of an array whose ``zarr.json`` lists ``codecs``
        (their names are :attr:`zarr_chain`); a :class:`FormatError` naming ``where`` for a
        configuration it cannot decode."""


class ValueTransform(ABC):
    """A lossy store's map of source values to the integers its Haar transform codes
    exactly, and back, each voxel within :attr:`max_error` (group metadata field
    ``quantizer``). Voxels the map cannot bring within the bound are stored exactly, as
    *exceptions* (the array ``exceptions``). Register a subclass with
    :func:`haarvol.codecs.registry.register_transform`."""

    name: ClassVar[str]  # the quantizer field's name
    source_dtype: np.dtype[Any]  # of the values (the store's dtype)
    index_dtype: np.dtype[Any]  # of the integers the transform codes
    max_error: float  # the bound every voxel read back keeps
    exceptions: int  # voxels stored exactly

    @classmethod
    @abstractmethod
    def for_source(cls, dtype: np.dtype[Any] | str, max_error: float,
                   value_range: tuple[float, float] | None = None) -> Self | None:
        """The transform of values of ``dtype`` (whose finite minimum and maximum are
        ``value_range``, if known) within ``max_error``; ``None`` when only the exact
        reconstruction is within it (the store is then lossless)."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """The group metadata's ``quantizer`` field."""

    @classmethod
    @abstractmethod
    def from_dict(cls, data: Any) -> Self:
        """The transform a ``quantizer`` field describes; a :class:`FormatError` for anything
        else, a parameter it does not know included (:func:`refuse_unknown_parameters`)."""

    @abstractmethod
    def with_exceptions(self, count: int) -> Self:
        """The same map, recording ``count`` exceptions."""

    @abstractmethod
    def describe(self) -> str:
        """Its parameters in a few words, for ``haarvol info`` and the encode summary."""

    @abstractmethod
    def quantize(self, data: NDArray[Any]) -> tuple[NDArray[Any], NDArray[Any], NDArray[Any]]:
        """``(indices, positions, bits)``: the index of every voxel, and the flat positions
        and unsigned bit patterns of the exceptions."""

    @abstractmethod
    def dequantize(self, indices: NDArray[Any]) -> NDArray[Any]:
        """Values in the source dtype for indices (or floor averages of indices: coarse levels)."""

    @abstractmethod
    def reconstruct(self, indices: NDArray[Any], positions: NDArray[Any], bits: NDArray[Any]) -> NDArray[Any]:
        """Full-resolution values: dequantised indices with the exceptions put back."""

    @abstractmethod
    def check_exceptions(self, count: int, voxels: int, where: str) -> None:
        """Refuse a brick whose ``count`` exceptions of ``voxels`` show the bound is too tight."""

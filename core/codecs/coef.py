"""The ``haarvol-coef`` chunk codec: context-adaptive range coding of coefficients.

Each chunk is coded on its own (region-of-interest reading fetches arbitrary chunks):
a causal predictor chosen per chunk (none, a median edge detector in one axis plane, or
the previous voxel along one axis), then every residual's bit length in an adaptive
unary code whose probabilities depend on the magnitudes of its already-coded 3-D
neighbours, its mantissa and its sign, through a binary range coder (the compiled
:mod:`haarvol.codecs._coder`). Integers of every width code exactly; float coefficients (the
``average`` mode) and chunks that would grow are stored by a fallback inside the same
codec. With ``predict`` the detail arrays hold residuals of a cross-level prediction
(:func:`prediction`) instead of the details. ``docs/FORMAT.md`` ("The haarvol-coef codec")
specifies the bytes.
"""


from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs import _coder_ref
from haarvol.codecs.base import Codec, array_from_bytes, little_endian_bytes
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.registry import register_codec
from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError

try:  # the compiled coder; without it stores of this codec are read by the slow reference decoder
    import haarvol.codecs._coder as _coder
except ImportError:  # pragma: no cover - exercised where no compiler was available
    _coder = None




CODEC_NAME = "haarvol-coef"


# version 2: interleaved rANS (written); version 1: the binary range coder (still read)
CHUNK_VERSION = 2
CHUNK_VERSIONS = (1, 2)


# the chunk's second byte: how its payload is stored
METHOD_CODED, METHOD_RAW, METHOD_BLOSC = 0, 1, 2


_PREDICTORS = 7


# chunks of at most this many values are also range-coded (version 1), the smaller kept
_SMALL_CHUNK = 32 ** 3


# method 2: Blosc of the values' bytes as one-byte items (docs/FORMAT.md; the shuffle of
# one-byte items moves nothing), its parameters the format's, not the Blosc codec's defaults
_FLOAT_FALLBACK = StoreCodec(cname="zstd", clevel=5, shuffle="shuffle")


@register_codec
@dataclass(frozen=True)
class CoefCodec(Codec):
    """The ``haarvol-coef`` codec's parameters: the two adaptation rates of every
    probability (each bin's estimate is the mean of one moving ``1/2**rate_fast`` and one
    ``1/2**rate_slow`` of the way to each coded bit; the defaults' measurements:
    ``docs/FORMAT.md``, "Why these defaults"). Detail coefficients are coded signed
    (``zigzag`` is false: the map would only hide their sign from the sign contexts).
    ``predict``: the detail arrays of a lossless-mode store hold ``detail - P``
    (:mod:`haarvol.transform.prediction`), which the reader adds back. Stores written
    before the field existed read as ``predict=False``."""

    name: ClassVar[str] = CODEC_NAME
    cli_name: ClassVar[str] = "coef"
    cli_help: ClassVar[str] = ("entropy coding (rANS): 5-30% smaller, about 5x slower to decode; "
                               "docs/BENCHMARKS.md section 7")
    zarr_chain: ClassVar[tuple[str, ...]] = (CODEC_NAME, "crc32c")

    rate_fast: int = 5
    rate_slow: int = 8
    predict: bool = True

    def __post_init__(self) -> None:
        for name in ("rate_fast", "rate_slow"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 15:
                raise InvalidInputError(f"codec {name} {value!r} is not an integer in 1..15")
        if not isinstance(self.predict, bool):
            raise InvalidInputError(f"codec predict {self.predict!r} is not true or false")

    @classmethod
    def from_dict(cls, data: Any) -> CoefCodec:
        """No ``predict`` key: a store written before prediction existed."""
        codec = super().from_dict(data)
        return codec if "predict" in data else replace(codec, predict=False)

    def encode_chunk(self, chunk: NDArray[Any]) -> bytes:
        """The coded bytes of a whole chunk (without the crc32c the store appends)."""
        data = np.ascontiguousarray(chunk, dtype=chunk.dtype.newbyteorder("="))
        if data.size == 0:
            raise InvalidInputError("an empty chunk cannot be coded")
        raw = little_endian_bytes(data)
        if data.dtype.kind == "f":
            return bytes([CHUNK_VERSION, METHOD_BLOSC]) + _FLOAT_FALLBACK.encode_chunk(np.frombuffer(raw, np.uint8))
        if data.dtype.kind not in "iu":
            raise InvalidInputError(f"{CODEC_NAME} codes integer or float chunks, not {data.dtype}")
        coder, dims, signed = _require_coder(), _as_3d(data.shape), data.dtype.kind == "i"
        predictor, rans = coder.encode_rans(data, dims, data.dtype.itemsize, signed)
        coded: bytes = bytes(rans)
        version = CHUNK_VERSION
        if data.size <= _SMALL_CHUNK:  # the rANS tables' few hundred bytes can outweigh what they save
            _, old = coder.encode(data, dims, data.dtype.itemsize, signed, self.rate_fast, self.rate_slow,
                                  predictor)
            if len(old) < len(coded):
                version, coded = 1, bytes(old)
        if len(coded) + 1 >= len(raw):  # incompressible (e.g. full-range noise): stored as it is
            return bytes([CHUNK_VERSION, METHOD_RAW]) + raw
        return bytes([version, METHOD_CODED, predictor]) + coded

    def decode_chunk(self, body: bytes, shape: tuple[int, ...], dtype: np.dtype[Any], where: str) -> NDArray[Any]:
        """The chunk of ``shape`` and ``dtype`` coded in ``body``; a :class:`FormatError`
        naming ``where`` for any malformed byte string, never a crash or a wrong size."""
        dtype = np.dtype(dtype).newbyteorder("=")
        if len(body) < 2 or body[0] not in CHUNK_VERSIONS:
            found = body[0] if body else "nothing"
            raise FormatError(f"{where}: {CODEC_NAME} chunk header: expected version 1 or 2, found {found}")
        method = body[1]
        if method == METHOD_BLOSC:
            return _FLOAT_FALLBACK.decode_chunk(body[2:], shape, dtype.newbyteorder("<"), where)
        if method == METHOD_RAW:
            return array_from_bytes(body[2:], shape, dtype.newbyteorder("<"), where, "chunk payload")
        if method != METHOD_CODED:
            raise FormatError(f"{where}: {CODEC_NAME} chunk header: unknown method {method} (expected 0, 1 or 2)")
        if dtype.kind not in "iu":
            raise FormatError(f"{where}: a range-coded chunk cannot hold {dtype}")
        if len(body) < 3 or body[2] >= _PREDICTORS:
            found = body[2] if len(body) > 2 else "nothing"
            raise FormatError(f"{where}: {CODEC_NAME} chunk header: predictor expected in 0..{_PREDICTORS - 1}, "
                              f"found {found}")
        out = np.empty(shape, dtype)
        coder = _coder_ref if _coder is None else _coder
        dims, payload = _as_3d(tuple(shape)), memoryview(body)[3:]
        try:
            if body[0] == 1:
                coder.decode(payload, out, dims, dtype.itemsize, dtype.kind == "i", body[2], self.rate_fast,
                             self.rate_slow)
            else:
                coder.decode_rans(payload, out, dims, dtype.itemsize, dtype.kind == "i", body[2])
        except ValueError as exc:
            raise FormatError(f"{where}: corrupt {CODEC_NAME} chunk: {exc}") from None
        return out

    def zarr_serializer(self) -> Any:
        return _zarr_codec_class()(rate_fast=self.rate_fast, rate_slow=self.rate_slow)

    def zarr_compressors(self, itemsize: int) -> list[Any]:
        """After the serializer: only the checksum (the serializer compresses)."""
        from zarr.codecs import Crc32cCodec

        return [Crc32cCodec()]

    @classmethod
    def from_chain(cls, codecs: list[dict[str, Any]], where: str) -> CoefCodec:
        """The chain's rates (``predict`` is the group's: it changes what the reader adds, not the bytes)."""
        try:
            return cls(**(codecs[0].get("configuration") or {}))
        except (TypeError, InvalidInputError) as exc:
            raise FormatError(f"{where}: field codecs: {CODEC_NAME} configuration: {exc}") from None


def _require_coder() -> Any:
    if _coder is None:
        raise MissingDependencyError(f"writing {CODEC_NAME} chunks needs the compiled extension haarvol.codecs._coder; "
                                     "reinstall haarvol where a C compiler is available")
    return _coder


def _as_3d(shape: tuple[int, ...]) -> tuple[int, int, int]:
    """A chunk's ``(z, y, x[, c])`` shape as the coder's ``(nz, ny, nx)``: channels are
    interleaved along x (one channel per chunk in haarvol stores)."""
    dims = (1,) * (3 - len(shape)) + tuple(shape)
    return dims[0], dims[1], math.prod(dims[2:])


@functools.cache
def _zarr_codec_class() -> type:
    """The zarr v3 array -> bytes codec, registered with zarr-python under
    :data:`CODEC_NAME` (also reachable through the ``zarr.codecs`` entry point)."""
    try:
        from zarr.abc.codec import ArrayBytesCodec
        from zarr.registry import register_codec
    except ImportError:
        raise MissingDependencyError(f"writing {CODEC_NAME} stores needs zarr; pip install haarvol[io]") from None

    @dataclass(frozen=True)
    class CoefZarrCodec(ArrayBytesCodec):
        """``haarvol-coef`` inside zarr-python: chunk arrays <-> :meth:`CoefCodec.encode_chunk` bytes."""

        is_fixed_size = False
        rate_fast: int = 5
        rate_slow: int = 8

        @classmethod
        def from_dict(cls, data: dict[str, Any]) -> CoefZarrCodec:
            config = data.get("configuration") or {}
            codec = CoefCodec(**{k: config[k] for k in ("rate_fast", "rate_slow") if k in config})
            return cls(rate_fast=codec.rate_fast, rate_slow=codec.rate_slow)

        def to_dict(self) -> dict[str, Any]:
            return {"name": CODEC_NAME, "configuration": {"rate_fast": self.rate_fast, "rate_slow": self.rate_slow}}

        async def _decode_single(self, chunk_bytes: Any, chunk_spec: Any) -> Any:
            dtype = chunk_spec.dtype.to_native_dtype()
            data = CoefCodec(self.rate_fast, self.rate_slow).decode_chunk(chunk_bytes.to_bytes(),
                                                                          tuple(chunk_spec.shape), dtype, "zarr chunk")
            return chunk_spec.prototype.nd_buffer.from_ndarray_like(data)

        async def _encode_single(self, chunk_array: Any, chunk_spec: Any) -> Any:
            coded = CoefCodec(self.rate_fast, self.rate_slow).encode_chunk(np.asarray(chunk_array.as_ndarray_like()))
            return chunk_spec.prototype.buffer.from_bytes(coded)

        def compute_encoded_size(self, input_byte_length: int, chunk_spec: Any) -> int:
            raise NotImplementedError  # variable-size output, like every compressor

    CoefZarrCodec.__module__ = __name__
    register_codec(CODEC_NAME, CoefZarrCodec)
    return CoefZarrCodec


def __getattr__(name: str) -> Any:
    # zarr is imported only when the codec class is asked for (PEP 562)
    if name == "CoefZarrCodec":
        return _zarr_codec_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""The default chunk codec: Blosc (zstd, byte shuffle) of the zigzag-mapped coefficients,
then a crc32c checksum."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import Codec, array_from_bytes, little_endian_bytes
from haarvol.codecs.registry import register_codec
from haarvol.errors import FormatError, InvalidInputError

BloscName = Literal["zstd", "lz4", "lz4hc", "blosclz", "zlib"]
Shuffle = Literal["noshuffle", "shuffle", "bitshuffle"]
_SHUFFLES: tuple[Shuffle, ...] = ("noshuffle", "shuffle", "bitshuffle")  # in numcodecs' numbering


@register_codec
@dataclass(frozen=True)
class StoreCodec(Codec):
    """How chunks are compressed: Blosc (zstd, byte shuffle) then a crc32c checksum (the
    defaults' measurements: ``docs/FORMAT.md``, "Why these defaults")."""

    name: ClassVar[str] = "blosc+crc32c"
    cli_name: ClassVar[str] = "blosc"
    cli_help: ClassVar[str] = "Blosc zstd, fast to decode"
    zarr_chain: ClassVar[tuple[str, ...]] = ("bytes", "blosc", "crc32c")

    cname: BloscName = "zstd"
    clevel: int = 5
    shuffle: Shuffle = "shuffle"
    zigzag: bool = True

    def __post_init__(self) -> None:
        if self.cname not in get_args(BloscName):
            raise InvalidInputError(f"codec cname {self.cname!r} is not a Blosc compressor")
        if not 0 <= self.clevel <= 9:
            raise InvalidInputError(f"codec clevel {self.clevel} is outside 0..9")
        if self.shuffle not in _SHUFFLES:
            raise InvalidInputError(f"codec shuffle {self.shuffle!r} is not noshuffle, shuffle or bitshuffle")

    def encode_chunk(self, chunk: NDArray[Any]) -> bytes:
        """As zarr's ``blosc`` codec compresses the ``bytes`` codec's output (typesize: the dtype's size)."""
        import numcodecs

        blosc = numcodecs.Blosc(cname=self.cname, clevel=self.clevel, shuffle=_SHUFFLES.index(self.shuffle),
                                typesize=chunk.dtype.itemsize)
        return bytes(blosc.encode(little_endian_bytes(chunk)))

    def decode_chunk(self, body: bytes, shape: tuple[int, ...], dtype: np.dtype[Any], where: str) -> NDArray[Any]:
        import numcodecs

        try:  # a Blosc frame names its own compressor and shuffle
            decoded = numcodecs.Blosc().decode(body)
        except Exception as exc:  # blosc raises RuntimeError/ValueError variants
            raise FormatError(f"{where}: cannot decompress the chunk: {exc}") from None
        return array_from_bytes(bytes(decoded), shape, dtype, where)

    def zarr_compressors(self, itemsize: int) -> list[Any]:
        from zarr.codecs import BloscCodec, Crc32cCodec

        return [BloscCodec(cname=self.cname, clevel=self.clevel, shuffle=self.shuffle, typesize=itemsize),
                Crc32cCodec()]

    def zarr_serializer(self) -> Any:
        return "auto"  # zarr's bytes codec, little-endian

    @classmethod
    def from_chain(cls, codecs: list[dict[str, Any]], where: str) -> StoreCodec:
        """The chain's Blosc parameters (``zigzag`` is each array's own attribute)."""
        config = codecs[1].get("configuration") or {}
        try:
            return cls(**{k: config[k] for k in ("cname", "clevel", "shuffle") if k in config})
        except (TypeError, InvalidInputError) as exc:
            raise FormatError(f"{where}: field codecs: blosc configuration: {exc}") from None

"""The default chunk codec: Blosc (zstd, byte shuffle) of the zigzag-mapped coefficients,
then a crc32c checksum."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import Codec, little_endian, to_native_in_place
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
    clevel: int = 1  # zstd level 1: as small as level 5 on coefficients, 5-7x faster (docs/FORMAT.md)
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
        return bytes(blosc.encode(little_endian(chunk)))  # from the array's buffer: no copy to bytes first

    def decode_chunk(self, body: bytes, shape: tuple[int, ...], dtype: np.dtype[Any], where: str) -> NDArray[Any]:
        """Decompressed straight into the returned array (no copy of the values on the way)."""
        from numcodecs import blosc

        out = np.empty(shape, dtype.newbyteorder("="))
        # a Blosc frame names its own compressor and shuffle, and in its 16-byte header
        # the decompressed size (bytes 4..7, little-endian)
        if len(body) < 16:
            raise FormatError(f"{where}: cannot decompress the chunk: {len(body)} bytes, fewer than a Blosc "
                              "header's 16")
        size = int.from_bytes(body[4:8], "little")
        if size != out.nbytes:
            raise FormatError(f"{where}: decoded chunk is {size} bytes, expected {out.nbytes} "
                              f"({list(shape)} x {dtype.newbyteorder('=')})")
        try:
            blosc.decompress(body, out)
        except Exception as exc:  # blosc raises RuntimeError/ValueError/TypeError variants
            raise FormatError(f"{where}: cannot decompress the chunk: {exc}") from None
        return to_native_in_place(out, dtype)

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

"""TODO docstring."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np
from haarvol.codecs.base import refuse_unknown_parameters
from haarvol.codecs.registry import register_codec
from haarvol.errors import FormatError, InvalidInputError


def zigzag(detail: np.ndarray) -> np.ndarray:
    """Signed detail coefficients -> unsigned of the same width (0, -1, 1, -2 -> 0, 1, 2, 3)."""
    bits = detail.dtype.itemsize * 8
    return ((detail << 1) ^ (detail >> (bits - 1))).view(f"u{detail.dtype.itemsize}")


def unzigzag(stored: np.ndarray, detail_dtype: np.dtype) -> np.ndarray:
    """The inverse of :func:`zigzag`."""
    signed = stored.view(detail_dtype)
    return ((stored >> 1).view(detail_dtype)) ^ -(signed & 1)


@register_codec
@dataclass(frozen=True)
class StoreCodec:
    """How chunks are compressed: Blosc (zstd, byte shuffle) then a crc32c checksum.

    Chosen by measurement on the Colin27 MRI (now ``docs/BENCHMARKS.md``, section 1): with the
    zigzag map of detail coefficients, Blosc-zstd with byte shuffle made the whole
    store 17% smaller than the same codec on the raw volume; plain zstd, bit shuffle
    and lz4 did worse.
    """

    name: ClassVar[str] = "blosc+crc32c"

    cname: str = "zstd"
    clevel: int = 5
    shuffle: str = "shuffle"
    zigzag: bool = True

    def __post_init__(self) -> None:
        if self.cname not in ("zstd", "lz4", "lz4hc", "blosclz", "zlib"):
            raise InvalidInputError(f"codec cname {self.cname!r} is not a Blosc compressor")
        if not 0 <= self.clevel <= 9:
            raise InvalidInputError(f"codec clevel {self.clevel} is outside 0..9")
        if self.shuffle not in ("noshuffle", "shuffle", "bitshuffle"):
            raise InvalidInputError(f"codec shuffle {self.shuffle!r} is not noshuffle, shuffle or bitshuffle")

    def to_dict(self) -> dict[str, Any]:
        return {"name": "blosc+crc32c", **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StoreCodec:
        if not isinstance(data, dict) or data.get("name") != "blosc+crc32c":
            raise FormatError(f"codec {data!r}: expected name 'blosc+crc32c'")
        known = ("cname", "clevel", "shuffle", "zigzag")
        refuse_unknown_parameters(data, known)
        fields = {k: data[k] for k in known if k in data}
        try:
            return cls(**fields)
        except (TypeError, InvalidInputError) as exc:
            raise FormatError(f"codec {data!r}: {exc}") from None

    def zarr_compressors(self, itemsize: int) -> list[Any]:
        from zarr.codecs import BloscCodec, Crc32cCodec

        return [BloscCodec(cname=self.cname, clevel=self.clevel, shuffle=self.shuffle, typesize=itemsize),
                Crc32cCodec()]

    def zarr_serializer(self) -> Any:
        return "auto"  # zarr's bytes codec, little-endian

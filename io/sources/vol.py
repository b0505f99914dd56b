"""SDSC VOL version 1 (``.vols``, ``.volb``, ``.volc``): read and write.

Layout (``docs/FORMATS.md``): an ASCII magic (``VOLS\\n``, ``VOLB\\n``, ``VOLC\\n`` or
``#VOLC\\n``), three big-endian int32 ``width height depth``, then exactly
``width * height * depth`` voxels stored X slowest, Z fastest. VOLS is one uint8, VOLB
four uint8 (R, G, B, A), VOLC two big-endian 32-bit words per voxel: R10 G12 B10 and A16
B16. haarvol exposes VOLC as five uint16 channels ``(r, g, b, alpha, beta)`` with bit
depths :data:`VOLC_BITS`. A ``.hdr`` beside a VOL file (same stem, naming it as its
``Datafile``) supplies the spacing that V1 cannot store. Version 2 is refused.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.base import Format
from haarvol.io.sources.hdr import VOL_AXES, MeshHeader, header_for, read_hdr
from haarvol.io.sources.raw import RawVolumeWriter
from haarvol.volume.geometry import Geometry
from haarvol.volume.paged import LocalFile, PagedFile
from haarvol.volume.source import RawLayout, RawVolume

__all__ = ["VolFlavour", "FLAVOURS", "VOLC_BITS", "VolVolume", "open_vol", "create_vol", "decode_volc", "encode_volc",
           "volc_to_rgb8", "flavour_for_path", "FORMAT"]

VOLC_BITS = (10, 12, 10, 16, 16)
_VOLC_NAMES = ("red", "green", "blue", "alpha", "beta")


@dataclass(frozen=True)
class VolFlavour:
    name: str
    suffix: str
    sample: str     # dtype of one stored sample
    samples: int    # stored samples per voxel
    channels: int   # channels exposed
    dtype: str      # dtype exposed


FLAVOURS = {
    "VOLS": VolFlavour("VOLS", ".vols", "u1", 1, 1, "u1"),
    "VOLB": VolFlavour("VOLB", ".volb", "u1", 4, 4, "u1"),
    "VOLC": VolFlavour("VOLC", ".volc", ">u4", 2, 5, "u2"),
}
_MAGICS = {b"VOLS\n": "VOLS", b"VOLB\n": "VOLB", b"VOLC\n": "VOLC", b"#VOLC\n": "VOLC"}
_HEADER_INTS = 12


def decode_volc(words: NDArray[Any]) -> NDArray[Any]:
    """``(..., 2)`` VOLC words -> ``(..., 5)`` uint16 channels r, g, b, alpha, beta."""
    w0 = words[..., 0].astype(np.uint32)
    w1 = words[..., 1].astype(np.uint32)
    out = np.empty(words.shape[:-1] + (5,), np.uint16)
    out[..., 0] = w0 >> 22
    out[..., 1] = (w0 >> 10) & 0xFFF
    out[..., 2] = w0 & 0x3FF
    out[..., 3] = w1 >> 16
    out[..., 4] = w1 & 0xFFFF
    return out


def encode_volc(channels: NDArray[Any]) -> NDArray[Any]:
    """``(..., 5)`` channels -> ``(..., 2)`` big-endian VOLC words; out-of-range values are refused."""
    channels = np.asarray(channels)
    if channels.shape[-1] != 5:
        raise InvalidInputError(f"VOLC needs 5 channels (r, g, b, alpha, beta), got {channels.shape[-1]}")
    c = channels.astype(np.int64)
    for index, bits in enumerate(VOLC_BITS):
        band = c[..., index]
        if band.size and (band.min() < 0 or band.max() >= 1 << bits):
            raise InvalidInputError(
                f"VOLC {_VOLC_NAMES[index]} channel holds {bits} bits (0..{(1 << bits) - 1}); "
                f"found values {band.min()}..{band.max()}"
            )
    words = np.empty(channels.shape[:-1] + (2,), ">u4")
    words[..., 0] = (c[..., 0] << 22) | (c[..., 1] << 10) | c[..., 2]
    words[..., 1] = (c[..., 3] << 16) | c[..., 4]
    return words


def volc_to_rgb8(channels: NDArray[Any]) -> NDArray[Any]:
    """The thesis' reduction of VOLC colour to 8-bit RGB: shift r, g, b right by 2, 4, 2."""
    channels = np.asarray(channels)
    rgb = np.empty(channels.shape[:-1] + (3,), np.uint8)
    rgb[..., 0] = channels[..., 0] >> 2
    rgb[..., 1] = channels[..., 1] >> 4
    rgb[..., 2] = channels[..., 2] >> 2
    return rgb


def _parse_header(path: Path, head: bytes) -> tuple[str, int, tuple[int, int, int]]:
    magic = next((m for m in _MAGICS if head.startswith(m)), None)
    if magic is None:
        if head.startswith((b"VOL", b"#VOL")):
            raise FormatError(
                f"{path}: offset 0: magic {head[:6]!r} is not a VOL version 1 magic "
                "(VOLS, VOLB, VOLC or #VOLC + newline); VOL version 2 is not supported"
            )
        raise FormatError(f"{path}: offset 0: magic {head[:6]!r}, expected VOLS, VOLB, VOLC or #VOLC and a newline")
    ints = head[len(magic) : len(magic) + _HEADER_INTS]
    if len(ints) < _HEADER_INTS:
        raise FormatError(f"{path}: offset {len(magic)}: header holds {len(ints)} bytes, expected {_HEADER_INTS}")
    if all(32 <= b < 127 for b in ints) and any(chr(b).isalpha() for b in ints):
        raise FormatError(
            f"{path}: offset {len(magic)}: the header is text ({ints!r}), not three binary int32 sizes; "
            "this looks like VOL version 2, which is not supported"
        )
    dims = struct.unpack(">3i", ints)
    if any(n <= 0 for n in dims):
        raise FormatError(f"{path}: offset {len(magic)}: width, height, depth {dims} must all be positive")
    return _MAGICS[magic], len(magic) + _HEADER_INTS, dims


def _sidecar(path: Path) -> MeshHeader | None:
    """The ``.hdr`` beside ``path`` that names it as its ``Datafile``, if there is one."""
    sidecar = path.with_suffix(".hdr")
    if not sidecar.exists():
        return None
    header = read_hdr(sidecar)
    return header if Path(header.datafile).name == path.name else None


class VolVolume(RawVolume):
    """A VOL v1 file; ``bit_depths`` are the bits each channel holds (VOLC's :data:`VOLC_BITS`,
    else empty: every bit of the dtype); spacing and ``geometry`` are its ``.hdr`` sidecar's
    (:meth:`MeshHeader.geometry`), else (1, 1, 1) and the unknown frame."""

    def __init__(self, paged: PagedFile, layout: RawLayout, flavour: VolFlavour, sidecar: MeshHeader | None) -> None:
        volc = flavour.name == "VOLC"
        spacing = (1.0, 1.0, 1.0) if sidecar is None else sidecar.zyx_spacing
        super().__init__(paged, layout, dtype=np.dtype(flavour.dtype), channels=flavour.channels, spacing=spacing,
                         format=flavour.name.lower(), decode=decode_volc if volc else None)
        self.bit_depths: tuple[int, ...] = VOLC_BITS if volc else ()
        self.geometry = Geometry.from_spacing(spacing) if sidecar is None else sidecar.geometry


def open_vol(path: str | Path, *, budget: int | None = None, page_size: int | None = None) -> VolVolume:
    """Open a VOL v1 file lazily as a ``(z, y, x[, c])`` source."""
    path = Path(path)
    file = LocalFile(path)
    try:
        head = file.read_at(0, 6 + _HEADER_INTS)
        name, offset, dims = _parse_header(path, head)
        flavour = FLAVOURS[name]
        layout = RawLayout(offset, dims, VOL_AXES, np.dtype(flavour.sample), flavour.samples)
        layout.check_fits(str(path), file.size(), exact=True)
        sidecar = _sidecar(path)
    except BaseException:
        file.close()
        raise
    return VolVolume(PagedFile(file, budget=budget, page_size=page_size), layout, flavour, sidecar)


def flavour_for_path(path: str | Path) -> VolFlavour | None:
    suffix = Path(path).suffix.lower()
    return next((f for f in FLAVOURS.values() if f.suffix == suffix), None)


def create_vol(
    path: str | Path,
    shape: tuple[int, ...],
    flavour: str | None = None,
    *,
    spacing: tuple[float, float, float] | None = None,
    hash_magic: bool = False,
    budget: int | None = None,
    geometry: Geometry | None = None,
) -> RawVolumeWriter:
    """A writer for a VOL v1 file of haarvol ``shape`` ``(z, y, x[, c])``.

    The flavour follows the suffix unless given. ``spacing`` (dz, dy, dx) writes a
    ``.hdr`` sidecar as well, with the handedness of ``geometry``; ``hash_magic`` writes
    ``#VOLC\\n`` instead of ``VOLC\\n``.
    """
    path = Path(path)
    chosen = FLAVOURS.get((flavour or "").upper()) or flavour_for_path(path)
    if chosen is None:
        raise InvalidInputError(f"{path}: cannot tell the VOL flavour; use .vols, .volb or .volc or name it")
    channels = shape[3] if len(shape) == 4 else 1
    if len(shape) not in (3, 4) or channels != chosen.channels or any(n <= 0 for n in shape):
        raise InvalidInputError(
            f"{path}: {chosen.name} holds shape (z, y, x{', ' + str(chosen.channels) if chosen.channels > 1 else ''}), "
            f"got {shape}"
        )
    z, y, x = shape[:3]
    if max(x, y, z) > 2**31 - 1:
        raise InvalidInputError(f"{path}: VOL sizes are int32; {shape} is too large")
    magic = b"#VOLC\n" if hash_magic and chosen.name == "VOLC" else f"{chosen.name}\n".encode()
    prefix = magic + struct.pack(">3i", x, y, z)
    layout = RawLayout(len(prefix), (x, y, z), VOL_AXES, np.dtype(chosen.sample), chosen.samples)
    sidecar = None
    if spacing is not None:
        # the sidecar describes the stored samples: VOLC words as two big-endian INTs
        stored = (z, y, x) + ((chosen.samples,) if chosen.samples > 1 else ())
        sample = np.dtype(">i4") if chosen.name == "VOLC" else np.dtype(chosen.sample)
        header = header_for(path.name, stored, sample, spacing, skip_bytes=len(prefix), geometry=geometry)
        sidecar = (path.with_suffix(".hdr"), header.to_text())
    return RawVolumeWriter(
        path, layout, prefix, dtype=np.dtype(chosen.dtype), channels=chosen.channels,
        encode=encode_volc if chosen.name == "VOLC" else None, budget=budget, format=chosen.name.lower(),
        sidecar=sidecar,
    )


def _writer(path: Path, shape: tuple[int, ...], dtype: np.dtype[Any], spacing: tuple[float, float, float],
            budget: int | None, geometry: Geometry) -> RawVolumeWriter:
    """The table's VOL writer: refuses a volume the suffix's flavour cannot hold."""
    flavour = flavour_for_path(path)
    assert flavour is not None, path  # the table gives this writer VOL suffixes only
    channels = shape[3] if len(shape) == 4 else 1
    if dtype != np.dtype(flavour.dtype) or channels != flavour.channels:
        raise InvalidInputError(
            f"{path}: {flavour.name} holds {flavour.channels} channel(s) of {np.dtype(flavour.dtype)}; "
            f"the volume has {channels} of {dtype} (write .hdr, .npy or .nii instead)"
        )
    # V1 cannot store spacing or handedness; a .hdr sidecar carries them when there are any to keep
    plain = spacing == (1.0, 1.0, 1.0) and geometry.right_handed
    return create_vol(path, shape, spacing=None if plain else spacing, budget=budget, geometry=geometry)


FORMAT: Format = Format(
    name="vol", description="SDSC VOL v1", suffixes=tuple(f.suffix for f in FLAVOURS.values()),
    open=lambda path, budget: open_vol(path, budget=budget),
    writer=_writer, writes=tuple(f.suffix for f in FLAVOURS.values()),
)

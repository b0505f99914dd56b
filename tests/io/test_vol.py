"""VOL v1: round trips, byte-identity with an independent writer of the spec, bad files."""

from __future__ import annotations

import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io import open_volume
from haarvol.io.sources.vol import VOLC_BITS, create_vol, decode_volc, encode_volc, open_vol, volc_to_rgb8

SHAPE = (5, 6, 7)  # (z, y, x): three different lengths so any axis swap shows


def _spec_bytes(magic: bytes, zyx: np.ndarray, payload_per_voxel) -> bytes:
    """An independent writer of the VOL v1 note: magic, '>3i' width height depth,
    then voxel (x, y, z) at index (x*height + y)*depth + z."""
    depth, height, width = zyx.shape[:3]
    out = bytearray(magic + struct.pack(">3i", width, height, depth))
    for x in range(width):
        for y in range(height):
            for z in range(depth):
                out += payload_per_voxel(zyx[z, y, x])
    return bytes(out)


def _random_volc(rng: np.random.Generator, shape: tuple[int, int, int]) -> np.ndarray:
    return np.stack([rng.integers(0, 1 << bits, shape) for bits in VOLC_BITS], axis=-1).astype(np.uint16)


@pytest.mark.parametrize("flavour", ["vols", "volb", "volc", "#volc"])
def test_written_files_match_an_independent_writer_byte_for_byte(tmp_path: Path, flavour: str) -> None:
    rng = np.random.default_rng(7)
    if flavour == "vols":
        data = rng.integers(0, 256, SHAPE, dtype=np.uint8)
        magic, pack = b"VOLS\n", lambda v: bytes([int(v)])
    elif flavour == "volb":
        data = rng.integers(0, 256, SHAPE + (4,), dtype=np.uint8)
        magic, pack = b"VOLB\n", lambda v: bytes(int(c) for c in v)
    else:
        data = _random_volc(rng, SHAPE)
        magic = b"#VOLC\n" if flavour == "#volc" else b"VOLC\n"

        def pack(v: np.ndarray) -> bytes:
            r, g, b, a, beta = (int(c) for c in v)
            return struct.pack(">II", (r << 22) | (g << 10) | b, (a << 16) | beta)

    path = tmp_path / f"v.{flavour.lstrip('#')}"
    with create_vol(path, data.shape, hash_magic=flavour.startswith("#")) as writer:
        writer.write_box((0, 0, 0), data)
    assert path.read_bytes() == _spec_bytes(magic, data, pack)
    volume = open_volume(path)
    assert volume.shape == data.shape and volume.dtype == data.dtype
    assert open_vol(path).bit_depths == (VOLC_BITS if flavour.endswith("volc") else ())
    np.testing.assert_array_equal(volume[...], data)
    np.testing.assert_array_equal(volume[4, 1:5, ::2], data[4, 1:5, ::2])


def test_streamed_boxes_equal_one_write(tmp_path: Path) -> None:
    data = np.random.default_rng(1).integers(0, 256, (9, 10, 11), dtype=np.uint8)
    whole, boxes = tmp_path / "whole.vols", tmp_path / "boxes.vols"
    with create_vol(whole, data.shape) as writer:
        writer.write_box((0, 0, 0), data)
    with create_vol(boxes, data.shape, budget=4096 * 2) as writer:
        for z in range(0, 9, 4):
            for x in range(0, 11, 3):
                writer.write_box((z, 0, x), data[z : z + 4, :, x : x + 3])
    assert whole.read_bytes() == boxes.read_bytes()


def test_volc_channels_and_the_thesis_rgb_reduction() -> None:
    channels = np.array([[1023, 4095, 1023, 65535, 0], [4, 16, 4, 1, 2]], np.uint16)
    words = encode_volc(channels)
    assert words.dtype == np.dtype(">u4")
    assert [int(w) for w in words[0]] == [0xFFFFFFFF, 0xFFFF0000]
    np.testing.assert_array_equal(decode_volc(words), channels)
    np.testing.assert_array_equal(volc_to_rgb8(channels), [[255, 255, 255], [1, 1, 1]])
    with pytest.raises(InvalidInputError, match="green channel holds 12 bits"):
        encode_volc(np.array([[0, 4096, 0, 0, 0]]))


def test_spacing_comes_from_the_sidecar(tmp_path: Path) -> None:
    path = tmp_path / "s.vols"
    with create_vol(path, SHAPE, spacing=(2.5, 1.0, 0.5)) as writer:
        writer.write_box((0, 0, 0), np.zeros(SHAPE, np.uint8))
    assert open_vol(path).spacing == (2.5, 1.0, 0.5)
    assert "Spacing: 0.5 1.0 2.5" in (tmp_path / "s.hdr").read_text()
    assert "SkipBytes: 17" in (tmp_path / "s.hdr").read_text()


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    path = tmp_path / "broken.vols"
    with pytest.raises(RuntimeError):
        with create_vol(path, SHAPE) as writer:
            writer.write_box((0, 0, 0), np.ones((1, 6, 7), np.uint8))
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def _vols(tmp_path: Path, head: bytes, payload: int) -> Path:
    path = tmp_path / "bad.vols"
    path.write_bytes(head + bytes(payload))
    return path


@pytest.mark.parametrize(
    ("head", "payload", "message"),
    [
        (b"VOLX\n" + struct.pack(">3i", 2, 2, 2), 8, r"offset 0: magic b'VOLX\\n.*not a VOL version 1 magic"),
        (b"HELLO!" + struct.pack(">3i", 2, 2, 2), 8, r"offset 0: magic b'HELLO!', expected VOLS"),
        (b"VOLS\nx=256 y=256 ", 8, "looks like VOL version 2, which is not supported"),
        (b"VOLS\n" + struct.pack(">3i", 2, 2, 2), 5, r"truncated payload at offset 17: expected 8 bytes .* found 5"),
        (b"VOLS\n" + struct.pack(">3i", 2, 2, 2), 9, "1 bytes after the payload"),
        (b"VOLS\n" + struct.pack(">3i", 0, 2, 2), 8, r"width, height, depth \(0, 2, 2\) must all be positive"),
        (b"VOLS\n" + struct.pack(">3i", -4, 2, 2), 8, r"\(-4, 2, 2\) must all be positive"),
        (b"VOLS\n" + struct.pack(">3i", 2**31 - 1, 2**31 - 1, 2**31 - 1), 8, "truncated payload"),
        (b"VOLS\n" + struct.pack(">2i", 2, 2), 0, "header holds 8 bytes, expected 12"),
        (b"VOLB\n" + struct.pack(">3i", 2, 2, 2), 8, r"expected 32 bytes for dimensions \(2, 2, 2\) x 4 bytes"),
    ],
)
def test_bad_files_are_refused_without_allocating(tmp_path: Path, head: bytes, payload: int, message: str) -> None:
    path = _vols(tmp_path, head, payload)
    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match=message) as info:
            open_vol(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert str(path) in str(info.value)
    assert peak < 64 * 1024  # far below any claimed payload: nothing was allocated for it


def test_writer_refuses_shapes_its_flavour_cannot_hold(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"VOLB holds shape \(z, y, x, 4\)"):
        create_vol(tmp_path / "a.volb", SHAPE)
    with pytest.raises(InvalidInputError, match="cannot tell the VOL flavour"):
        create_vol(tmp_path / "a.vol", SHAPE)
    assert list(tmp_path.iterdir()) == []

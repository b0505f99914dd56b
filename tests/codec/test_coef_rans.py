"""The haarvol-coef version-2 coder (interleaved rANS): exact round trips for every dtype,
the compiled decoder against the reference written from docs/FORMAT.md, version-1 chunks
still read, threads give the serial result, and damaged version-2 chunks are FormatErrors."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from haarvol.codecs import _coder, _coder_ref
from haarvol.codecs.coef import METHOD_CODED, CoefCodec
from haarvol.errors import FormatError

INTEGERS = ("i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8")
CODEC = CoefCodec()


def cases(dtype: str, rng: np.random.Generator) -> list[np.ndarray]:
    info = np.iinfo(dtype)
    extremes = np.array([info.min, info.max, 0, info.min, info.max, 1, info.min], dtype)
    return [np.zeros((2, 3, 4), dtype), np.full((2, 3, 4), info.min, dtype), np.full((1, 1, 1), info.max, dtype),
            np.tile(extremes, 6).reshape(2, 3, 7),
            rng.integers(info.min, info.max, (3, 4, 5), dtype=dtype, endpoint=True),
            rng.laplace(0, 6, (4, 5, 6)).astype(dtype),
            np.pad(rng.integers(0, 9, (1, 2, 6)), ((0, 1), (1, 2), (0, 0))).astype(dtype)]


@pytest.mark.parametrize("dtype", INTEGERS)
def test_the_compiled_and_the_reference_decoder_agree_bit_for_bit(dtype: str) -> None:
    rng = np.random.default_rng(11)
    signed = np.dtype(dtype).kind == "i"
    for chunk in cases(dtype, rng):
        for predictor in range(7):
            chosen, coded = _coder.encode_rans(chunk, chunk.shape, chunk.itemsize, signed, predictor)
            assert chosen == predictor
            for coder in (_coder, _coder_ref):
                out = np.empty_like(chunk)
                coder.decode_rans(coded, out, chunk.shape, chunk.itemsize, signed, predictor)
                assert out.tobytes() == chunk.tobytes()
                with pytest.raises(ValueError, match="the coded stream"):
                    coder.decode_rans(coded[:-1], out, chunk.shape, chunk.itemsize, signed, predictor)


def big_chunk(seed: int, dtype: str = "i2") -> np.ndarray:
    """Large enough to be written as version 2 (smoothed Laplacian noise, a zero margin)."""
    rng = np.random.default_rng(seed)
    inner = np.cumsum(rng.laplace(0, 4, (36, 30, 40)), axis=2).astype(dtype)
    return np.pad(inner, ((2, 2), (3, 3), (0, 4)))


@pytest.mark.parametrize("dtype", INTEGERS)
def test_large_chunks_are_written_as_version_2_and_round_trip(dtype: str) -> None:
    chunk = big_chunk(12, dtype)
    body = CODEC.encode_chunk(chunk)
    assert body[:2] == bytes([2, METHOD_CODED])
    assert CODEC.decode_chunk(body, chunk.shape, chunk.dtype, "c").tobytes() == chunk.tobytes()


def test_version_1_chunks_still_decode_exactly() -> None:
    for dtype in INTEGERS:
        chunk = big_chunk(13, dtype)
        predictor, coded = _coder.encode(chunk, chunk.shape, chunk.itemsize, chunk.dtype.kind == "i", 5, 8)
        body = bytes([1, METHOD_CODED, predictor]) + coded
        assert CODEC.decode_chunk(body, chunk.shape, chunk.dtype, "c").tobytes() == chunk.tobytes()


def test_two_threads_over_chunks_give_the_serial_bytes_and_values() -> None:
    chunks = [big_chunk(seed, dtype) for seed in range(4) for dtype in ("i2", "i4")]
    serial = [CODEC.encode_chunk(c) for c in chunks]
    with ThreadPoolExecutor(2) as pool:
        assert list(pool.map(CODEC.encode_chunk, chunks)) == serial
        decoded = list(pool.map(lambda b, c: CODEC.decode_chunk(b, c.shape, c.dtype, "c"), serial, chunks))
    assert [d.tobytes() for d in decoded] == [c.tobytes() for c in chunks]


def test_damaged_version_2_chunks_are_format_errors_naming_the_chunk() -> None:
    chunk = big_chunk(14)
    body = CODEC.encode_chunk(chunk)
    assert body[0] == 2
    for length in [*range(0, 40), *range(40, len(body), 97)]:
        with pytest.raises(FormatError, match="levels/1/aad/c/0/0/0"):
            CODEC.decode_chunk(body[:length], chunk.shape, chunk.dtype, "levels/1/aad/c/0/0/0")
    with pytest.raises(FormatError, match="after its last coefficient"):
        CODEC.decode_chunk(body + b"\0", chunk.shape, chunk.dtype, "c")
    rng = np.random.default_rng(15)
    errors = 0
    for _ in range(200):  # flipped bytes: some array of the right shape, or a FormatError, never a crash
        damaged = bytearray(body)
        for i in rng.integers(3, len(body), 2):
            damaged[i] ^= int(rng.integers(1, 256))
        try:
            assert CODEC.decode_chunk(bytes(damaged), chunk.shape, chunk.dtype, "c/1").shape == chunk.shape
        except FormatError as exc:
            assert "c/1" in str(exc)
            errors += 1
    assert errors > 100

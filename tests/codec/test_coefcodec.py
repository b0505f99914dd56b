"""The haarvol-coef chunk codec on its own: exact round trips for every coefficient
dtype and the hard cases, and malformed chunk bytes -> FormatError, never a crash."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from haarvol.codecs import _coder, _coder_ref
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CODEC_NAME, METHOD_CODED, METHOD_RAW, CoefCodec
from haarvol.codecs.registry import codec_from_dict
from haarvol.errors import FormatError, InvalidInputError
from haarvol.transform.plan import coefficient_dtypes

INTEGERS = ("i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8")
CODEC = CoefCodec()  # the default parameters


def round_trip(chunk: np.ndarray, codec: CoefCodec = CoefCodec()) -> bytes:
    body = codec.encode_chunk(chunk)
    back = codec.decode_chunk(body, chunk.shape, chunk.dtype, "test chunk")
    assert back.dtype == chunk.dtype.newbyteorder("=") and back.shape == chunk.shape
    # bit for bit, NaN payloads included
    assert back.tobytes() == np.ascontiguousarray(chunk, chunk.dtype.newbyteorder("=")).tobytes()
    return body


def hard_cases(dtype: str, rng: np.random.Generator) -> list[np.ndarray]:
    info = np.iinfo(dtype)
    extremes = np.array([info.min, info.max, 0, info.min, info.max, info.max, info.min], dtype)
    return [
        np.zeros((4, 5, 6), dtype),
        np.full((3, 4, 5), info.max, dtype),
        np.full((3, 4, 5), info.min, dtype),
        np.full((1, 1, 1), info.max, dtype),
        np.zeros((1, 1, 1), dtype),
        extremes.reshape(1, 1, 7),
        np.tile(extremes, 9).reshape(3, 3, 7),
        rng.integers(info.min, info.max, (5, 7, 9), dtype=dtype, endpoint=True),  # full-range noise
        rng.integers(-3, 4, (7, 1, 13)).astype(dtype),  # small values, wrapping for unsigned
        np.cumsum(rng.integers(0, 3, (6, 9, 11)), axis=2).astype(dtype),  # smooth: the predictors' case
        rng.integers(0, 5, (2, 3, 4, 1)).astype(dtype),  # a channel chunk
        rng.integers(0, 5, (9,)).astype(dtype),
    ]


@pytest.mark.parametrize("dtype", INTEGERS)
def test_every_integer_dtype_round_trips_exactly(dtype: str) -> None:
    rng = np.random.default_rng(int(np.dtype(dtype).itemsize))
    for chunk in hard_cases(dtype, rng):
        round_trip(chunk)


def test_the_store_coefficient_dtypes_are_range_coded_and_compress() -> None:
    rng = np.random.default_rng(1)
    seen = set()
    for source in ("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8"):
        approx, detail = coefficient_dtypes(source, "lossless", 3)
        seen |= {approx.str, detail.str}
        for dtype in (approx, detail):
            chunk = rng.laplace(0, 2, (8, 8, 8)).astype(dtype)
            body = round_trip(chunk)
            assert body[1] == METHOD_CODED
            assert len(body) < chunk.nbytes / 2  # about 3 bits of 8..64 per coefficient
    assert seen >= {"|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8"}


def test_incompressible_chunks_are_stored_raw_and_never_grow_by_more_than_the_header() -> None:
    rng = np.random.default_rng(2)
    for dtype in INTEGERS:
        info = np.iinfo(dtype)
        chunk = rng.integers(info.min, info.max, (16, 16, 16), dtype=dtype, endpoint=True)
        body = round_trip(chunk)
        assert body[1] == METHOD_RAW and len(body) == chunk.nbytes + 2


def test_float_chunks_of_the_average_mode_round_trip_bit_exactly() -> None:
    values = np.array([np.nan, -0.0, 0.0, np.inf, -np.inf, 5e-324, 1.5, -2.25], np.float64)
    nan_payload = np.array([0x7FF8_0000_0000_1234], np.uint64).view(np.float64)
    for chunk in (np.tile(values, 8).reshape(4, 4, 4), np.concatenate([values, nan_payload]).reshape(1, 3, 3),
                  np.random.default_rng(3).normal(size=(5, 6, 7)).astype(np.float32)):
        round_trip(chunk)


def test_big_endian_input_codes_the_same_values() -> None:
    chunk = np.arange(-30, 30, dtype=">i4").reshape(3, 4, 5)
    assert CODEC.encode_chunk(chunk) == CODEC.encode_chunk(chunk.astype("<i4"))
    assert np.array_equal(CODEC.decode_chunk(CODEC.encode_chunk(chunk), chunk.shape, chunk.dtype, "x"), chunk)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_random_chunks_round_trip(data: st.DataObject) -> None:
    dtype = np.dtype(data.draw(st.sampled_from(INTEGERS)))
    shape = data.draw(hnp.array_shapes(min_dims=3, max_dims=4, min_side=1, max_side=9))
    info = np.iinfo(dtype)
    small = st.integers(max(info.min, -40), min(info.max, 40))
    elements = data.draw(st.sampled_from([small, st.integers(info.min, info.max)]))
    chunk = data.draw(hnp.arrays(dtype, shape, elements=elements))
    rates = data.draw(st.tuples(st.integers(1, 15), st.integers(1, 15)))
    round_trip(chunk, CoefCodec(*rates))


def coded_chunk() -> tuple[np.ndarray, bytes]:
    rng = np.random.default_rng(4)
    chunk = np.cumsum(rng.laplace(0, 3, (6, 10, 12)), axis=1).astype(np.int16)
    body = CODEC.encode_chunk(chunk)
    assert body[1] == METHOD_CODED
    return chunk, body


def test_every_truncation_is_a_format_error_naming_the_chunk() -> None:
    chunk, body = coded_chunk()
    for length in range(len(body)):
        with pytest.raises(FormatError, match="levels/1/aad/c/0/0/0"):
            CODEC.decode_chunk(body[:length], chunk.shape, chunk.dtype, "levels/1/aad/c/0/0/0")


def test_trailing_bytes_and_bad_headers_are_format_errors() -> None:
    chunk, body = coded_chunk()
    cases = {
        body + b"\0": "after its last coefficient",
        bytes([3]) + body[1:]: "expected version 1 or 2, found 3",
        body[:1] + bytes([7]) + body[2:]: "unknown method 7",
        body[:2] + bytes([9]) + body[3:]: "predictor expected in 0..6, found 9",
        body[:3] + b"\x01" + body[4:]: "does not start with 0",
        bytes([1, METHOD_RAW]) + b"\0" * 5: "payload is 5 bytes, expected 1440",
        bytes([1, 2]) + b"not blosc": "cannot decompress",
    }
    for damaged, message in cases.items():
        with pytest.raises(FormatError, match=message):
            CODEC.decode_chunk(damaged, chunk.shape, chunk.dtype, "c/0/0/0")


def test_garbage_never_crashes_the_decoder() -> None:
    """Random payloads decode to some array or fail cleanly: every read is bounds-checked
    (a crash here would take the interpreter down, not fail the test)."""
    rng = np.random.default_rng(5)
    chunk, body = coded_chunk()
    outcomes = set()
    for trial in range(300):
        if trial % 2:
            damaged = bytearray(body)
            for i in rng.integers(3, len(body), 3):
                damaged[i] ^= int(rng.integers(1, 256))
            payload = bytes(damaged)
        else:
            payload = bytes([1, 0, trial % 7, 0]) + rng.bytes(int(rng.integers(4, 400)))
        for dtype in ("i2", "u1", "i8"):
            try:
                out = CODEC.decode_chunk(payload, chunk.shape, np.dtype(dtype), "c/1/2/3")
                assert out.shape == chunk.shape
                outcomes.add("decoded")
            except FormatError as exc:
                assert "c/1/2/3" in str(exc)
                outcomes.add("error")
    assert "error" in outcomes  # almost always: a damaged stream rarely ends exactly at its last byte


def test_codec_parameters_are_validated_and_round_trip_through_the_metadata() -> None:
    codec = CoefCodec(4, 9)
    assert codec_from_dict(codec.to_dict()) == codec
    assert codec_from_dict(StoreCodec().to_dict()) == StoreCodec()
    assert codec.to_dict() == {"name": CODEC_NAME, "rate_fast": 4, "rate_slow": 9, "predict": True}
    for bad in (0, 16, 2.0, True):
        with pytest.raises(InvalidInputError, match="rate_fast"):
            CoefCodec(rate_fast=bad)  # type: ignore[arg-type]
    with pytest.raises(FormatError, match="rate_slow"):
        codec_from_dict({"name": CODEC_NAME, "rate_slow": 99})
    with pytest.raises(FormatError, match="expected name"):
        codec_from_dict({"name": "gzip"})
    # the parameters are part of the bit stream: decoding with others is detected or differs
    chunk, body = coded_chunk()
    assert CoefCodec(4, 9).encode_chunk(chunk) != body


# --- the bit stream as docs/FORMAT.md specifies it -------------------------------------------


@pytest.mark.parametrize("dtype", INTEGERS)
def test_the_reference_decoder_written_from_the_format_note_agrees_with_the_compiled_coder(dtype: str) -> None:
    """haarvol.codecs._coder_ref follows docs/FORMAT.md line by line; it must decode what the C
    encoder writes, with every predictor, zero rows and wrap-around included."""
    rng = np.random.default_rng(6)
    info = np.iinfo(dtype)
    chunks = [np.cumsum(rng.integers(-2, 3, (3, 5, 6)), axis=1).astype(dtype),
              rng.integers(info.min, info.max, (2, 3, 5), dtype=dtype, endpoint=True),
              np.pad(rng.integers(0, 9, (1, 2, 6)), ((0, 1), (1, 2), (0, 0))).astype(dtype)]
    for chunk in chunks:
        for predictor in range(7):
            signed = chunk.dtype.kind == "i"
            chosen, coded = _coder.encode(chunk, chunk.shape, chunk.dtype.itemsize, signed, 5, 8, predictor)
            assert chosen == predictor
            out = np.empty_like(chunk)
            _coder_ref.decode(coded, out, chunk.shape, chunk.dtype.itemsize, signed, predictor, 5, 8)
            np.testing.assert_array_equal(out, chunk)
            with pytest.raises(ValueError, match="ends before its last coefficient|does not start with 0"):
                _coder_ref.decode(coded[:-1], out, chunk.shape, chunk.dtype.itemsize, signed, predictor, 5, 8)


def test_the_encoder_picks_the_predictor_that_fits_the_data() -> None:
    rng = np.random.default_rng(7)
    ramp_x = np.cumsum(rng.integers(-3, 4, (8, 8, 32)), axis=2).astype(np.int32)  # random walks along x only
    assert CODEC.encode_chunk(ramp_x)[2] == 4  # the previous voxel along x (W)
    assert CODEC.encode_chunk(rng.integers(-3, 4, (8, 8, 8)).astype(np.int16))[2] == 0  # noise: no predictor
    with pytest.raises(ValueError, match="predictor 7"):
        _coder.encode(ramp_x, ramp_x.shape, 4, 1, 5, 8, 7)


def test_without_the_compiled_coder_chunks_still_decode_and_encoding_says_why(monkeypatch) -> None:
    from haarvol.codecs import coef as coefcodec
    from haarvol.errors import MissingDependencyError

    chunk, body = coded_chunk()
    monkeypatch.setattr(coefcodec, "_coder", None)  # as on a machine where the extension did not build
    np.testing.assert_array_equal(CODEC.decode_chunk(body, chunk.shape, chunk.dtype, "c/0/0/0"), chunk)
    with pytest.raises(FormatError, match="c/0/0/0: corrupt haarvol-coef chunk: the coded stream"):
        CODEC.decode_chunk(body[:-2], chunk.shape, chunk.dtype, "c/0/0/0")
    with pytest.raises(MissingDependencyError, match="haarvol.codecs._coder"):
        CODEC.encode_chunk(chunk)


def test_a_codec_parameter_from_a_newer_haarvol_is_refused_not_ignored() -> None:
    """An unknown parameter may change the bit stream (as ``predict`` did): refuse the store."""
    for codec in (CoefCodec(), StoreCodec()):
        document = {**codec.to_dict(), "future_transform": 1}
        with pytest.raises(FormatError, match="future_transform unknown to this haarvol"):
            codec_from_dict(document)
    old = {k: v for k, v in CoefCodec().to_dict().items() if k != "predict"}  # written before prediction
    assert codec_from_dict(old) == CoefCodec(predict=False)

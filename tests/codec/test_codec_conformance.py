"""The codec extension point (:mod:`haarvol.codecs.base`, :mod:`haarvol.codecs.registry`):
one conformance suite that every registered codec runs (it is parametrised over the
registry itself), plus a toy gzip codec defined here, registered from outside haarvol
through the registry alone, that then works end to end: ``haarvol encode --codec``, its
``--help``, reading and ``haarvol verify``."""

from __future__ import annotations

import dataclasses
import gzip
import json
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest

import haarvol
import haarvol.cli
from haarvol.codecs.base import Codec, array_from_bytes, little_endian_bytes
from haarvol.codecs.registry import (
    codec_classes,
    codec_for_chain,
    codec_for_cli,
    codec_from_dict,
    codec_names,
    register_codec,
    transform_from_dict,
    unregister_codec,
)
from haarvol.errors import FormatError, InvalidInputError
from haarvol.store.bytes import ByteStore
from haarvol.store.checksum import crc32c
from haarvol.store.chunks import read_chunk
from haarvol.store.meta import ArrayMeta
from haarvol.volume.phantom import shepp_logan

DTYPES = ["u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f4", "f8"]
WHERE = "store.zarr/levels/1/ddd/c/0/1/2"


@dataclasses.dataclass(frozen=True)
class ToyGzipCodec(Codec):
    """A codec from outside haarvol: zarr's bytes, gzip and crc32c codecs."""

    name: ClassVar[str] = "toy-gzip+crc32c"
    cli_name: ClassVar[str] = "toy-gzip"
    cli_help: ClassVar[str] = "gzip, a test's toy codec"
    zarr_chain: ClassVar[tuple[str, ...]] = ("bytes", "gzip", "crc32c")

    level: int = 6

    def encode_chunk(self, chunk: np.ndarray) -> bytes:
        return gzip.compress(little_endian_bytes(chunk), self.level, mtime=0)

    def decode_chunk(self, body: bytes, shape: tuple[int, ...], dtype: np.dtype, where: str) -> np.ndarray:
        try:
            raw = gzip.decompress(body)
        except (OSError, EOFError, zlib.error) as exc:
            raise FormatError(f"{where}: not a gzip stream: {exc}") from None
        return array_from_bytes(raw, shape, dtype, where)

    def zarr_serializer(self) -> Any:
        return "auto"

    def zarr_compressors(self, itemsize: int) -> list[Any]:
        from zarr.codecs import Crc32cCodec, GzipCodec

        return [GzipCodec(level=self.level), Crc32cCodec()]

    @classmethod
    def from_chain(cls, codecs: list[dict[str, Any]], where: str) -> ToyGzipCodec:
        return cls(level=(codecs[1].get("configuration") or {}).get("level", 6))


@pytest.fixture
def toy_codec() -> Iterator[type[Codec]]:
    """The toy codec, registered for one test only."""
    register_codec(ToyGzipCodec)
    yield ToyGzipCodec
    unregister_codec(ToyGzipCodec)
    assert ToyGzipCodec.cli_name not in codec_names()


def chunk_of(dtype: str, shape: tuple[int, ...], seed: int = 0) -> np.ndarray:
    """Full-range values with their extremes, a smooth (compressible) half and, for
    floats, every special value."""
    rng = np.random.default_rng(seed)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        data = rng.normal(0, 100, shape).astype(dt)
        specials = np.array([np.nan, np.inf, -np.inf, -0.0, np.finfo(dt).smallest_subnormal, np.finfo(dt).max], dt)
        data.flat[: min(data.size, specials.size)] = specials[: data.size]
        return data
    info = np.iinfo(dt)
    data = rng.integers(info.min, info.max, shape, dtype=dt, endpoint=True)
    half = data.reshape(-1)[: data.size // 2]
    half[:] = np.cumsum(rng.integers(0, 3, half.size)).astype(dt)
    data.flat[[0, -1]] = [info.min, info.max]
    return data


def exact(got: np.ndarray, want: np.ndarray) -> bool:
    return got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes()


# every registered codec, and the toy codec (registered by the fixture for its tests)
CODECS = [*codec_classes(), ToyGzipCodec]


@pytest.fixture(params=CODECS, ids=[c.name for c in CODECS])
def codec(request: pytest.FixtureRequest) -> Iterator[Codec]:
    """One codec with its default parameters, registered while the test runs."""
    cls: type[Codec] = request.param
    outside = cls not in codec_classes()
    if outside:
        register_codec(cls)
    yield cls()
    if outside:
        unregister_codec(cls)


class TestConformance:
    """What every store codec must do; a failure here means a store of it could be written
    that does not read back, or read back wrong."""

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_every_coefficient_dtype_round_trips_bit_exactly(self, codec: Codec, dtype: str) -> None:
        chunk = chunk_of(dtype, (6, 7, 9), seed=len(dtype))
        body = codec.encode_chunk(chunk)
        # the reader passes the array's dtype in its stored (little-endian) byte order
        assert exact(codec.decode_chunk(body, chunk.shape, chunk.dtype.newbyteorder("<"), WHERE), chunk)
        assert exact(codec.decode_chunk(body, chunk.shape, chunk.dtype, WHERE), chunk)

    @pytest.mark.parametrize("shape", [(1, 1, 1), (1, 1, 1, 1), (3, 1, 7), (1, 17, 2), (5, 3, 4, 1), (2, 2, 129)])
    @pytest.mark.parametrize("dtype", ["i2", "u8", "f8"])
    def test_edge_chunks_of_odd_shapes_and_one_voxel(self, codec: Codec, shape: tuple[int, ...],
                                                     dtype: str) -> None:
        chunk = chunk_of(dtype, shape, seed=sum(shape))
        assert exact(codec.decode_chunk(codec.encode_chunk(chunk), shape, chunk.dtype, WHERE), chunk)
        # a non-contiguous view (a band cut out of a brick) codes its values, not its memory
        strided = chunk_of(dtype, tuple(2 * n for n in shape), seed=3)[tuple(slice(None, None, 2) for _ in shape)]
        assert exact(codec.decode_chunk(codec.encode_chunk(strided), shape, chunk.dtype, WHERE),
                     np.ascontiguousarray(strided))

    def test_a_damaged_body_is_a_format_error_naming_the_chunk(self, codec: Codec) -> None:
        chunk = chunk_of("i2", (8, 8, 8), seed=4)
        body = codec.encode_chunk(chunk)
        damaged = {"empty": b"", "one byte": body[:1], "half": body[: len(body) // 2], "junk": b"\xa5" * len(body),
                   "another chunk's": codec.encode_chunk(chunk_of("i2", (4, 4, 4), seed=5))}
        for what, bad in damaged.items():
            with pytest.raises(FormatError, match=WHERE):
                codec.decode_chunk(bad, chunk.shape, chunk.dtype, WHERE)
                pytest.fail(f"the {what} body decoded")

    def test_the_metadata_round_trips_through_the_registry(self, codec: Codec) -> None:
        document = json.loads(json.dumps(codec.to_dict()))
        assert document["name"] == type(codec).name
        assert codec_from_dict(document) == codec and type(codec).from_dict(document) == codec
        assert codec_for_cli(type(codec).cli_name) == codec

    def test_an_unknown_parameter_is_refused(self, codec: Codec) -> None:
        document = {**codec.to_dict(), "from_a_newer_haarvol": 1}
        for parse in (codec_from_dict, type(codec).from_dict):
            with pytest.raises(FormatError, match="from_a_newer_haarvol unknown to this haarvol"):
                parse(document)
        with pytest.raises(FormatError, match="expected name"):
            type(codec).from_dict({**codec.to_dict(), "name": "not-this-codec"})

    def test_a_store_of_it_reads_exactly_verifies_and_its_chain_is_recognised(self, codec: Codec,
                                                                             tmp_path: Path) -> None:
        import zarr

        data = shepp_logan((21, 18, 19), noise_hu=5.0)
        np.save(tmp_path / "ct.npy", data)
        store = tmp_path / "ct.zarr"
        haarvol.encode(tmp_path / "ct.npy", store, levels=2, chunk=8, codec=codec)
        opened = haarvol.open(str(store))
        assert opened.meta.codec == codec and exact(opened.read(0), data)
        assert haarvol.verify(str(store)).ok
        array = json.loads((store / "levels/1/ddd/zarr.json").read_text())
        assert tuple(c["name"] for c in array["codecs"]) == type(codec).zarr_chain
        assert type(codec_for_chain(array["codecs"], "x")) is type(codec)
        # encode_chunk writes what the zarr chain reads: zarr-python decodes it as its own chunk
        key = "levels/1/ddd/c/0/0/0"
        _, whole = read_chunk(ByteStore(str(store)), key, ArrayMeta.from_document(array, key))  # padding included
        before = zarr.open_array(store, path="levels/1/ddd", mode="r")[...]
        body = codec.encode_chunk(whole)
        (store / key).write_bytes(body + crc32c(body).to_bytes(4, "little"))
        assert exact(zarr.open_array(store, path="levels/1/ddd", mode="r")[...], before)
        assert exact(haarvol.open(str(store)).read(0), data) and haarvol.verify(str(store)).ok


# --- the registry ----------------------------------------------------------------------------


def test_the_registry_refuses_a_codec_that_clashes_or_skips_the_checksum(toy_codec: type[Codec]) -> None:
    @dataclasses.dataclass(frozen=True)
    class Clash(ToyGzipCodec):
        name: ClassVar[str] = "clash"

    for changes, message in [({"name": "haarvol-coef", "cli_name": "x", "zarr_chain": ("x", "crc32c")}, "taken"),
                             ({"name": "x", "cli_name": "coef", "zarr_chain": ("x", "crc32c")}, "--codec 'coef'"),
                             ({"name": "x", "cli_name": "x", "zarr_chain": toy_codec.zarr_chain}, "chain"),
                             ({"name": "x", "cli_name": "x", "zarr_chain": ("bytes", "gzip")}, "crc32c")]:
        for key, value in changes.items():
            setattr(Clash, key, value)
        with pytest.raises(InvalidInputError, match=message):
            register_codec(Clash)
    with pytest.raises(InvalidInputError, match="not a subclass of Codec"):
        register_codec(dict)  # type: ignore[arg-type]
    assert "clash" not in [c.name for c in codec_classes()]


def test_unknown_names_and_chains_say_what_is_registered() -> None:
    with pytest.raises(FormatError, match="field codec .*expected name 'blosc\\+crc32c' or 'haarvol-coef'"):
        codec_from_dict({"name": "gzip"})
    with pytest.raises(FormatError, match="field quantizer .*expected name 'uniform'"):
        transform_from_dict({"name": "logarithmic"})
    with pytest.raises(FormatError, match=r"x/zarr.json: field codecs: expected bytes, blosc, crc32c or "
                                          r"haarvol-coef, crc32c, found \['bytes', 'gzip', 'crc32c'\]"):
        codec_for_chain([{"name": "bytes"}, {"name": "gzip"}, {"name": "crc32c"}], "x/zarr.json")
    with pytest.raises(InvalidInputError, match="--codec 'zstd': expected one of blosc, coef"):
        codec_for_cli("zstd")


# --- a codec from outside, end to end through the command line -------------------------------------


def test_a_codec_registered_from_outside_works_through_the_cli(toy_codec: type[Codec], tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    data = shepp_logan((20, 17, 18), noise_hu=5.0)
    np.save(tmp_path / "ct.npy", data)
    store = tmp_path / "ct.zarr"
    with pytest.raises(SystemExit) as done:
        haarvol.cli.main(["encode", "--help"])
    assert done.value.code == 0
    assert "toy-gzip (gzip, a test's toy codec)" in " ".join(capsys.readouterr().out.split())
    assert haarvol.cli.main(["encode", str(tmp_path / "ct.npy"), str(store), "--codec", "toy-gzip",
                             "--levels", "2", "--chunk", "8"]) == 0
    group = json.loads((store / "zarr.json").read_text())["attributes"]["haarvol"]
    assert group["codec"] == {"name": "toy-gzip+crc32c", "level": 6}
    assert exact(haarvol.open(str(store)).read(0), data)
    capsys.readouterr()
    assert haarvol.cli.main(["verify", str(store)]) == 0
    assert f"{store}: ok:" in capsys.readouterr().out
    # without the codec registered, the store is refused by name, never misread
    unregister_codec(toy_codec)
    with pytest.raises(FormatError, match="field codec .*'toy-gzip\\+crc32c'.*expected name"):
        haarvol.open(str(store))
    assert haarvol.cli.main(["verify", str(store)]) == 1

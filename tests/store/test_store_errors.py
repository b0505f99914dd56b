"""Damaged and malformed stores: a clear FormatError naming the field or the chunk,
never a crash and never wrong voxels. Plus the codec description and the zigzag map."""

from __future__ import annotations

import copy
import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import haarvol
from haarvol.codecs.base import unzigzag, zigzag
from haarvol.codecs.blosc import StoreCodec
from haarvol.errors import FormatError, HaarvolError, InvalidInputError
from haarvol.store.meta import INTEGRITY_FIELDS, ArrayMeta, LevelInfo, StoreMeta

pytest.importorskip("zarr")

SHAPE = (21, 18, 13)


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> tuple[Path, np.ndarray]:
    tmp = tmp_path_factory.mktemp("errors")
    data = np.random.default_rng(1).integers(0, 256, SHAPE, dtype=np.uint8)
    np.save(tmp / "a.npy", data)
    haarvol.encode(tmp / "a.npy", tmp / "good.zarr", levels=2, chunk=8)  # bricks of 16: all coarse, 1 chunk each
    return tmp / "good.zarr", data


@pytest.fixture
def store(template, tmp_path) -> tuple[Path, np.ndarray]:
    path = tmp_path / "s.zarr"
    shutil.copytree(template[0], path)
    return path, template[1]


def edit_attrs(path: Path, change) -> None:
    document = json.loads((path / "zarr.json").read_text())
    change(document["attributes"]["haarvol"])
    (path / "zarr.json").write_text(json.dumps(document))


def setter(field, value):
    def change(attrs):
        attrs[field] = value
    return change


def deleter(field):
    return lambda attrs: attrs.pop(field)


# --- metadata -------------------------------------------------------------------------


BAD_METADATA = [
    # (what, change, the text the message must hold)
    ("future version", setter("format_version", 3), r"format_version.*newer.*upgrade"),
    ("version a string", setter("format_version", "1"), "format_version"),
    ("version missing", deleter("format_version"), "format_version"),
    ("dtype not a dtype", setter("dtype", "not-a-dtype"), "field dtype"),
    ("dtype complex", setter("dtype", "<c8"), "field dtype"),
    ("dtype a string dtype", setter("dtype", "<U4"), "field dtype"),
    ("dtype a number", setter("dtype", 5), "field dtype"),
    ("dtype null", setter("dtype", None), "field dtype"),  # np.dtype(None) is float64
    ("approx_dtype null", setter("approx_dtype", None), "field approx_dtype"),
    ("approx_dtype a bad string", setter("approx_dtype", "x9"), "field approx_dtype"),
    ("channels vs 3-D shape", setter("channels", 4), "field channels"),
    ("4-D shape vs channels 1", setter("shape", [21, 18, 13, 4]), "field channels"),
    ("shape of 2 lengths", setter("shape", [21, 18]), "field shape"),
    ("shape with a zero", setter("shape", [21, 0, 13]), "field shape"),
    ("shape negative", setter("shape", [21, -18, 13]), "field shape"),
    ("shape not a list", setter("shape", "21x18x13"), "field shape"),
    ("levels a bool", setter("levels", True), "field levels"),
    ("levels too many", setter("levels", 9), "levels"),
    ("chunks one short", lambda a: a["chunks"].pop(), "field chunks"),
    ("chunks one too many", lambda a: a["chunks"].append([8, 8, 8]), "field chunks"),
    ("chunk of 2 lengths", lambda a: a["chunks"].__setitem__(0, [8, 8]), "field chunks"),
    ("chunk of zero", lambda a: a["chunks"].__setitem__(1, [4, 0, 4]), "field chunks"),
    ("chunk not a list", lambda a: a["chunks"].__setitem__(1, 4), "field chunks"),
    ("approx_dtype vs dtype", setter("approx_dtype", "<i2"), "approx_dtype"),
    ("detail_dtype vs dtype", setter("detail_dtype", "<i4"), "detail_dtype"),
    ("dtype vs coefficient dtypes", setter("dtype", "<u2"), "approx_dtype"),
    ("mode unknown", setter("mode", "lossy"), "mode"),
    ("spacing negative", setter("spacing", [1.0, -1.0, 1.0]), "field spacing"),
    ("spacing two numbers", setter("spacing", [1.0, 1.0]), "field spacing"),
    ("spacing not numbers", setter("spacing", ["a", "b", "c"]), "field spacing"),
    ("spacing null", setter("spacing", None), "field spacing"),
    ("spacing a string", setter("spacing", "1,1,1"), "field spacing"),
    ("codec unknown", setter("codec", {"name": "gzip"}), "codec"),
    ("codec bad level", lambda a: a["codec"].__setitem__("clevel", 12), r"codec.*clevel"),
    ("codec null", setter("codec", None), "codec"),
    ("level_info short", lambda a: a["level_info"].pop(), "field level_info"),
    ("level_info null", setter("level_info", None), "field level_info"),
    ("level_info entry empty", lambda a: a["level_info"].__setitem__(0, {}), "field level_info: entry 0"),
    ("level_info entry bad number", lambda a: a["level_info"][1].__setitem__("rmse", "x"), "field level_info: entry 1"),
    ("brick negative", setter("brick", -16), "field brick"),
]
REQUIRED = ["shape", "dtype", "channels", "spacing", "levels", "mode", "approx_dtype", "detail_dtype", "codec",
            "brick", "chunks", "level_info", "complete"]


@pytest.mark.parametrize("what, change, message", BAD_METADATA, ids=[b[0] for b in BAD_METADATA])
def test_bad_metadata_is_a_format_error_naming_the_field(store, what, change, message) -> None:
    path, _ = store
    edit_attrs(path, change)
    with pytest.raises(FormatError, match=message) as info:
        haarvol.open(str(path))
    assert "zarr.json" in str(info.value)


@pytest.mark.parametrize("field", REQUIRED)
def test_a_missing_field_is_named(store, field: str) -> None:
    path, _ = store
    edit_attrs(path, deleter(field))
    with pytest.raises(FormatError, match=rf"field {field} is missing"):
        haarvol.open(str(path))


def test_not_a_haarvol_group(store, tmp_path: Path) -> None:
    import zarr

    path, _ = store
    document = json.loads((path / "zarr.json").read_text())
    del document["attributes"]["haarvol"]
    (path / "zarr.json").write_text(json.dumps(document))
    with pytest.raises(FormatError, match="not a haarvol store"):
        haarvol.open(str(path))
    zarr.open_group(str(tmp_path / "plain.zarr"), mode="w").attrs["other"] = 1
    with pytest.raises(FormatError, match="not a haarvol store"):
        haarvol.open(str(tmp_path / "plain.zarr"))
    zarr.create_array(str(tmp_path / "array.zarr"), shape=(4,), dtype="u1")
    with pytest.raises(FormatError, match="zarr v3 group"):
        haarvol.open(str(tmp_path / "array.zarr"))
    with pytest.raises(FormatError, match="missing; not a zarr v3 store"):
        haarvol.open(str(tmp_path / "nothing-here"))
    (path / "zarr.json").write_text('{"zarr_format": 2, "node_type": "group"}')
    with pytest.raises(FormatError, match="zarr v3 group"):
        haarvol.open(str(path))
    (path / "zarr.json").write_text("[1, 2, 3]")
    with pytest.raises(FormatError, match="zarr v3 group"):
        haarvol.open(str(path))


@pytest.mark.parametrize("text", [b"{not json", b"", b"\xff\xfe\x00garbage", b'{"zarr_format": 3,'])
def test_zarr_json_that_is_not_json(store, text: bytes) -> None:
    path, _ = store
    (path / "zarr.json").write_bytes(text)
    with pytest.raises(FormatError, match=r"zarr\.json: not valid JSON"):
        haarvol.open(str(path))


def test_an_incomplete_store_is_refused(store) -> None:
    path, _ = store
    edit_attrs(path, setter("complete", False))
    with pytest.raises(HaarvolError, match="incomplete"):
        haarvol.open(str(path))
    edit_attrs(path, lambda a: (a.__setitem__("complete", False), a.__setitem__("level_info", [])))
    with pytest.raises(HaarvolError, match="incomplete"):  # as an interrupted encode leaves it
        haarvol.open(str(path))


@pytest.mark.parametrize("value", ["false", "yes", 1, None])
def test_complete_must_be_a_boolean(store, value) -> None:
    """A string "false" (or any non-boolean) must not pass for a complete store."""
    path, _ = store
    edit_attrs(path, setter("complete", value))
    with pytest.raises(FormatError, match="field complete"):
        haarvol.open(str(path))


def test_array_metadata_damage_names_the_array(store) -> None:
    path, _ = store
    (path / "levels/2/dad/zarr.json").unlink()
    with pytest.raises(FormatError, match=r"levels/2/dad/zarr\.json: missing"):
        haarvol.open(str(path)).read(1)
    (path / "levels/2/dad/zarr.json").write_text("{oops")
    with pytest.raises(FormatError, match=r"levels/2/dad/zarr\.json: not valid JSON"):
        haarvol.open(str(path)).read(1)
    good = json.loads((path / "levels/2/ddd/zarr.json").read_text())
    for change, message in [(lambda d: d["codecs"].pop(), "field codecs"),
                            (lambda d: d.__setitem__("chunk_key_encoding", {"name": "v2"}), "chunk_key_encoding"),
                            (lambda d: d.pop("shape"), "malformed array metadata")]:
        broken = copy.deepcopy(good)
        change(broken)
        (path / "levels/2/dad/zarr.json").write_text(json.dumps(broken))
        with pytest.raises(FormatError, match=message):
            haarvol.open(str(path)).read(1)


ARRAY_DAMAGE = [
    # (array, change, the field the message names): each would decode wrong voxels or a cropped
    # volume if the reader trusted it
    ("levels/2/add", lambda d: d.__setitem__("data_type", "uint32"), "data_type"),
    ("levels/1/aad", lambda d: d.__setitem__("data_type", "int16"), "data_type"),  # same size: decodes
    ("approx", lambda d: d.__setitem__("data_type", "int8"), "data_type"),
    ("levels/1/ddd", lambda d: d.__setitem__("shape", [10, 9, 5]), "shape"),  # still inside its chunks
    ("approx", lambda d: d.__setitem__("shape", [5, 5, 4]), "shape"),
    ("levels/1/aad", lambda d: d["attributes"].__setitem__("zigzag", False), "zigzag"),
    ("levels/2/ddd", lambda d: d["codecs"][0]["configuration"].__setitem__("endian", None), "little-endian"),
    ("levels/2/ddd", lambda d: d["codecs"][0]["configuration"].__setitem__("endian", "big"), "little-endian"),
    ("levels/2/ddd", lambda d: d.__setitem__("chunk_key_encoding", None), "malformed array metadata"),
    ("levels/2/ddd", lambda d: d.__setitem__("chunk_grid", []), "malformed array metadata"),
]


@pytest.mark.parametrize("array, change, field", ARRAY_DAMAGE, ids=[f"{a}-{f}" for a, _, f in ARRAY_DAMAGE])
def test_array_metadata_that_would_decode_wrong_voxels(store, array: str, change, field: str) -> None:
    path, _ = store
    document = json.loads((path / array / "zarr.json").read_text())
    change(document)
    (path / array / "zarr.json").write_text(json.dumps(document))
    with pytest.raises(FormatError, match=rf"{array}/zarr\.json: .*{field}"):
        haarvol.open(str(path)).read(0)


# --- chunks --------------------------------------------------------------------------------


def chunk_files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file() and p.name != "zarr.json")


def key_of(path: Path, file: Path) -> str:
    return str(file.relative_to(path))


def test_a_missing_chunk_names_the_chunk(store) -> None:
    path, data = store
    for file in [path / "approx/c/0/0/0", path / "levels/1/daa/c/0/0/0", path / "levels/2/ddd/c/0/0/0"]:
        saved = file.read_bytes()
        file.unlink()
        with pytest.raises(FormatError, match=rf"{key_of(path, file)}: chunk missing"):
            haarvol.open(str(path)).read(0)
        file.write_bytes(saved)
    np.testing.assert_array_equal(haarvol.open(str(path)).read(0), data)


def test_a_corrupt_chunk_is_never_decoded(store) -> None:
    """Flip every byte of some chunks (one at a time): each read is a FormatError naming
    the chunk, never wrong voxels."""
    path, data = store
    files = [path / "approx/c/0/0/0", path / "levels/1/ddd/c/0/0/0"]
    for file in files:
        original = file.read_bytes()
        key = key_of(path, file)
        positions = range(len(original)) if len(original) <= 400 else \
            sorted(set(range(0, len(original), 7)) | set(range(len(original) - 8, len(original))))
        for position in positions:
            for mask in (0x01, 0xFF):
                damaged = bytearray(original)
                damaged[position] ^= mask
                file.write_bytes(bytes(damaged))
                with pytest.raises(FormatError, match=rf"{key}: corrupt chunk"):
                    haarvol.open(str(path)).read(0)
        file.write_bytes(original)
    np.testing.assert_array_equal(haarvol.open(str(path)).read(0), data)


def test_a_truncated_chunk_names_the_chunk(store) -> None:
    path, data = store
    file = path / "levels/1/add/c/0/0/0"
    original = file.read_bytes()
    key = key_of(path, file)
    for length, message in [(len(original) - 1, "corrupt chunk"), (len(original) // 2, "corrupt chunk"),
                            (5, "corrupt chunk"), (3, "too short"), (0, "too short")]:
        file.write_bytes(original[:length])
        with pytest.raises(FormatError, match=rf"{key}: .*{message}"):
            haarvol.open(str(path)).read(0)
    file.write_bytes(original + b"\x00")  # one byte too many is damage too
    with pytest.raises(FormatError, match=rf"{key}: corrupt chunk"):
        haarvol.open(str(path)).read(0)
    file.write_bytes(original)
    np.testing.assert_array_equal(haarvol.open(str(path)).read(0), data)


def _with_crc(body: bytes) -> bytes:
    import google_crc32c

    return body + google_crc32c.value(body).to_bytes(4, "little")


def test_a_chunk_with_a_valid_checksum_but_wrong_contents(store) -> None:
    pytest.importorskip("google_crc32c")
    path, _ = store
    target = path / "levels/1/aad/c/0/0/0"
    key = key_of(path, target)
    # the decoder's own guards, behind the manifest's (tests/store/test_manifest.py): a root without it
    root = json.loads((path / "zarr.json").read_text())
    for name in INTEGRITY_FIELDS:
        del root["attributes"]["haarvol"][name]
    (path / "zarr.json").write_text(json.dumps(root))
    # the chunk of an array with a different chunk size: decodes to the wrong length
    target.write_bytes((path / "approx/c/0/0/0").read_bytes())
    with pytest.raises(FormatError, match=rf"{key}: decoded chunk is \d+ bytes, expected \d+"):
        haarvol.open(str(path)).read(0)
    # bytes that are not a Blosc frame at all
    target.write_bytes(_with_crc(b"this is not a blosc frame, not at all" * 3))
    with pytest.raises(FormatError, match=rf"{key}: (cannot decompress|decoded chunk)"):
        haarvol.open(str(path)).read(0)


def test_chunks_of_a_multi_chunk_store_fail_one_by_one(tmp_path: Path) -> None:
    """In a store of many chunks, damage to any one is caught when (and only when) a
    request needs that chunk: a ROI that avoids it still reads correctly."""
    data = haarvol.volume.phantom.shepp_logan((40, 36, 34), noise_hu=10.0)
    np.save(tmp_path / "ct.npy", data)
    path = tmp_path / "ct.zarr"
    haarvol.encode(tmp_path / "ct.npy", path, levels=1, chunk=16)  # level 1: 2x2x2 chunks of 16
    file = path / "levels/1/ddd/c/1/1/1"
    damaged = bytearray(file.read_bytes())
    damaged[len(damaged) // 2] ^= 0x10
    file.write_bytes(bytes(damaged))
    with pytest.raises(FormatError, match=r"levels/1/ddd/c/1/1/1: corrupt chunk"):
        haarvol.open(str(path)).read(0)
    near = haarvol.open(str(path)).read(0, roi=((0, 32), (0, 32), (0, 32)))  # chunk (0,0,0) of level 1 only
    np.testing.assert_array_equal(near, data[:32, :32, :32])
    assert haarvol.open(str(path)).read(1).shape == (20, 18, 17)  # the approximation is intact


# --- the codec and metadata round trips ------------------------------------------------------


def test_store_codec_validation() -> None:
    for kwargs, message in [({"cname": "gzip"}, "cname"), ({"clevel": 10}, "clevel"), ({"clevel": -1}, "clevel"),
                            ({"shuffle": "byte"}, "shuffle")]:
        with pytest.raises(InvalidInputError, match=message):
            StoreCodec(**kwargs)
    for cname in ("zstd", "lz4", "lz4hc", "blosclz", "zlib"):
        for shuffle in ("noshuffle", "shuffle", "bitshuffle"):
            codec = StoreCodec(cname, 3, shuffle, False)
            assert StoreCodec.from_dict(codec.to_dict()) == codec
    assert StoreCodec().to_dict() == {"name": "blosc+crc32c", "cname": "zstd", "clevel": 1, "shuffle": "shuffle",
                                      "zigzag": True}


@pytest.mark.parametrize("data, message", [
    (None, "expected name 'blosc\\+crc32c'"), ([], "expected name"), ({"name": "blosc"}, "expected name"),
    ({"cname": "zstd"}, "expected name"),
    ({"name": "blosc+crc32c", "cname": "brotli"}, "cname"),
    ({"name": "blosc+crc32c", "clevel": 99}, "clevel"),
    ({"name": "blosc+crc32c", "shuffle": 1}, "shuffle"),
    ({"name": "blosc+crc32c", "clevel": "5"}, "codec"),
])
def test_store_codec_from_dict_errors(data, message) -> None:
    with pytest.raises(FormatError, match=message):
        StoreCodec.from_dict(data)


def test_store_codec_from_dict_defaults_missing_fields_and_refuses_unknown_ones() -> None:
    assert StoreCodec.from_dict({"name": "blosc+crc32c"}) == StoreCodec()
    assert StoreCodec.from_dict({"name": "blosc+crc32c", "clevel": 1}) == StoreCodec(clevel=1)
    with pytest.raises(FormatError, match="field.s. extra unknown"):
        StoreCodec.from_dict({"name": "blosc+crc32c", "clevel": 1, "extra": 5})


def test_store_meta_round_trip(template) -> None:
    path, _ = template
    meta = haarvol.open(str(path)).meta
    attrs = json.loads(json.dumps(meta.to_attrs()))
    assert StoreMeta.from_attrs({"haarvol": attrs}, "x") == meta
    assert meta.level_info[-1].psnr == float("inf")
    assert json.loads((path / "zarr.json").read_text())["attributes"]["haarvol"]["level_info"][-1]["psnr"] == "inf"


BAD_FIELDS = [
    # (field, the value StoreMeta is built with, the text the message must hold): what from_attrs refuses
    ("spacing", (1.0, -2.0, 1.0), r"field spacing: .*-2\.0"),
    ("shape", (21, 0, 13), "field shape"),
    ("channels", 4, "field channels"),
    ("levels", 9, "fields shape/dtype/levels/mode"),
    ("approx_dtype", np.dtype("<i2"), "fields approx_dtype/detail_dtype"),
    ("chunks", ((8, 8, 8),), "field chunks"),
    ("level_info", (), "field level_info"),
]


@pytest.mark.parametrize("field, value, message", BAD_FIELDS, ids=[b[0] for b in BAD_FIELDS])
def test_store_meta_checks_itself_wherever_it_is_built(template, field: str, value, message: str) -> None:
    meta = haarvol.open(str(template[0])).meta
    with pytest.raises(InvalidInputError, match=message):
        replace(meta, **{field: value})


def test_encode_refuses_a_source_whose_metadata_a_reader_would_refuse(tmp_path: Path) -> None:
    """A source (of a format registered from outside haarvol) whose spacing is (1, -2, 1):
    the encoder refuses it, naming the source and the field, before writing anything."""
    from haarvol.io.sources.base import Format
    from haarvol.io.sources.formats import register_format, unregister_format
    from haarvol.volume.source import ArraySource

    source = tmp_path / "v.skewed"
    with source.open("wb") as file:
        np.save(file, np.zeros((8, 8, 8), np.uint8))
    register_format(Format(name="skewed", description="a .npy whose spacing is (1, -2, 1)", suffixes=(".skewed",),
                           open=lambda path, budget: ArraySource(np.load(path), spacing=(1.0, -2.0, 1.0))))
    try:
        with pytest.raises(InvalidInputError, match=r"v\.skewed: field spacing: expected three positive numbers, "
                                                    r"found \(1\.0, -2\.0, 1\.0\)"):
            haarvol.encode(source, tmp_path / "v.zarr")
    finally:
        unregister_format("skewed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.skewed"]  # no store, no temporary


def test_array_meta_checks_itself() -> None:
    codec = StoreCodec()
    chain = tuple({"name": name} for name in codec.zarr_chain)
    assert ArrayMeta((5, 4), (2, 4), np.dtype("<u2"), True, codec, chain).chunks == (2, 4)
    with pytest.raises(InvalidInputError, match=r"field chunk_grid: .* 2 positive lengths, found \[2\]"):
        ArrayMeta((5, 4), (2,), np.dtype("<u2"), True, codec, chain)
    with pytest.raises(InvalidInputError, match="field chunk_grid"):
        ArrayMeta((5, 4), (2, 0), np.dtype("<u2"), True, codec, chain)
    with pytest.raises(InvalidInputError, match="field shape"):
        ArrayMeta((5, -4), (2, 4), np.dtype("<u2"), True, codec, chain)


@pytest.mark.parametrize("psnr", [float("inf"), 41.5, 0.0, -3.25])
def test_level_info_round_trip(psnr: float) -> None:
    info = LevelInfo(1, (3, 4, 5), 123, 2.0, 0.0 if psnr == float("inf") else 1.5, psnr)
    assert LevelInfo.from_dict(json.loads(json.dumps(info.to_dict()))) == info


def test_level_info_round_trip_of_minus_infinity(tmp_path: Path) -> None:
    """error_stats gives -inf dB when the data's finite values are constant (peak 0) but
    the level differs from them; the store must not turn that into +inf ("exact")."""
    info = LevelInfo(1, (2, 2, 2), 10, 258043.0, 86014.3, float("-inf"))
    assert LevelInfo.from_dict(json.loads(json.dumps(info.to_dict()))).psnr == float("-inf")


# --- zigzag ---------------------------------------------------------------------------------


def _signed(dtype):
    info = np.iinfo(dtype)
    extremes = st.sampled_from([info.min, info.min + 1, -2, -1, 0, 1, 2, info.max - 1, info.max])
    return hnp.arrays(dtype, hnp.array_shapes(min_dims=1, max_dims=3, max_side=9),
                      elements=st.one_of(extremes, st.integers(info.min, info.max)))


@pytest.mark.parametrize("dtype", [np.int16, np.int32, np.int64])
def test_zigzag_matches_its_definition_and_round_trips(dtype) -> None:
    @settings(max_examples=150, deadline=None)
    @given(_signed(dtype))
    def check(values: np.ndarray) -> None:
        stored = zigzag(values)
        assert stored.dtype == np.dtype(f"u{np.dtype(dtype).itemsize}") and stored.shape == values.shape
        want = [2 * v if v >= 0 else -2 * v - 1 for v in values.reshape(-1).tolist()]  # Python integers
        assert stored.reshape(-1).tolist() == want
        back = unzigzag(stored, np.dtype(dtype))
        assert back.dtype == np.dtype(dtype)
        np.testing.assert_array_equal(back, values)

    check()


@pytest.mark.parametrize("dtype", [np.int16, np.int32, np.int64])
def test_unzigzag_is_a_bijection_on_the_unsigned_range(dtype) -> None:
    unsigned = np.dtype(f"u{np.dtype(dtype).itemsize}")
    top = np.iinfo(unsigned).max

    @settings(max_examples=100, deadline=None)
    @given(hnp.arrays(unsigned, st.integers(1, 50),
                      elements=st.one_of(st.sampled_from([0, 1, 2, 3, top - 1, top]), st.integers(0, top))))
    def check(stored: np.ndarray) -> None:
        signed = unzigzag(stored, np.dtype(dtype))
        want = [u >> 1 if u % 2 == 0 else -(u >> 1) - 1 for u in stored.tolist()]
        assert signed.tolist() == want
        np.testing.assert_array_equal(zigzag(signed), stored)

    check()
    small = np.array([0, -1, 1, -2, 2, -3], dtype)
    assert zigzag(small).tolist() == [0, 1, 2, 3, 4, 5]

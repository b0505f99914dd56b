"""The numpy ``.vdb`` writer, judged by real OpenVDB readers only: bpy's bundled openvdb 12
(``readAll``/``read`` then ``copyToArray``, bit for bit) and Debian's ``vdb_print``
(OpenVDB 10, an independent build). Where a choice is OpenVDB's own (metadata types, the
statistics metadata, which voxels are active), the expectation is what the real library
writes for the same data, not a constant restated here; the one byte-level reader below
(:func:`metadata_types`) only names the type strings the Python binding cannot show."""

from __future__ import annotations

import re
import shutil
import struct
import subprocess
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from haarvol.errors import InvalidInputError
from haarvol.io.exports import vdb_file
from haarvol.io.exports.openvdb import _set_meta, load_openvdb
from haarvol.io.exports.vdb_file import FloatGrid, write_float_grids

IDENTITY = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


@pytest.fixture(scope="module")
def openvdb() -> Any:
    return load_openvdb()


def random_block(shape: tuple[int, int, int], seed: int, zeros: float = 0.5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    values = rng.standard_normal(shape).astype(np.float32)
    values[rng.random(shape) < zeros] = 0.0
    return values


def affine() -> np.ndarray:
    """A rotation about a skew axis, an anisotropic scale and a translation (row vectors)."""
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    angle = 0.7
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rotation = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    m = np.eye(4)
    m[:3, :3] = np.diag([0.5, 2.0, 3.25]) @ rotation
    m[3, :3] = [10.0, -20.5, 300.125]
    return m


def read_dense(openvdb: Any, path: Path, name: str, shape: tuple[int, ...], ijk: tuple[int, int, int]) -> Any:
    grid = openvdb.read(str(path), name)
    dense = np.zeros(shape, np.float32)
    grid.copyToArray(dense, ijk=ijk)
    return grid, dense


def expected_bits(values: np.ndarray) -> np.ndarray:
    """The bits a reader gets back: every zero (of either sign) is the +0.0 background."""
    return np.where(values == 0, np.float32(0.0), values).view(np.uint32)


def active_box(values: np.ndarray, ijk: tuple[int, int, int]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    where = np.argwhere(values != 0)
    return tuple(int(v) for v in where.min(0) + ijk), tuple(int(v) for v in where.max(0) + ijk)


def reference_grid(openvdb: Any, values: np.ndarray, ijk: tuple[int, int, int], name: str = "density",
                   metadata: dict[str, Any] | None = None) -> Any:
    """The same grid built by OpenVDB itself, as haarvol's write_vdb builds it."""
    grid = openvdb.FloatGrid(0.0)
    grid.copyFromArray(np.ascontiguousarray(values), ijk=ijk, tolerance=0.0)  # it ignores strides
    grid.name = name
    grid.gridClass = openvdb.GridClass.FOG_VOLUME
    for key, value in (metadata or {}).items():
        _set_meta(grid, key, value)  # write_vdb's casts: the binding takes np.float32 for an int
    return grid


def metadata_types(path: Path) -> dict[str, dict[str, str]]:
    """Per grid, each metadata name's type string, read from the file's bytes."""
    data = path.read_bytes()
    at = 8 + 4 + 4 + 4 + 1 + 36  # magic, file version, library version, hasGridOffsets, uuid

    def u32() -> int:
        nonlocal at
        (value,) = struct.unpack_from("<I", data, at)
        at += 4
        return int(value)

    def string() -> str:
        nonlocal at
        size = u32()
        at += size
        return data[at - size:at].decode("utf-8", "replace")

    def metamap() -> dict[str, str]:
        nonlocal at
        types = {}
        for _ in range(u32()):
            name, type_name = string(), string()
            size = u32()  # not `at += u32()`: that would add to the offset from before the read
            at += size
            types[name] = type_name
        return types

    metamap()  # the file's own
    out = {}
    for _ in range(u32()):
        name, _type, _parent = string(), string(), string()
        grid_pos, _block, end = struct.unpack_from("<qqq", data, at)
        at = grid_pos + 4  # past the compression flags
        out[name] = metamap()
        at = end
    return out


def test_the_module_writes_the_format_it_says() -> None:
    assert vdb_file.FILE_VERSION == 224 and vdb_file.LIBRARY_VERSION == (12, 0)


CASES: dict[str, tuple[Callable[[], np.ndarray], tuple[int, int, int]]] = {
    "half zeros": (lambda: random_block((40, 48, 56), 1), (0, 0, 0)),
    # sides not multiples of 8, leaves straddled in x, internal-4 nodes in y, a root child boundary in z
    "odd sides and offset": (lambda: random_block((21, 37, 19), 2), (3, 130, 4097 - 5)),
    # eight root children around (4096, 4096, 4096): their order in the file is x, then y, then z
    "eight root children": (lambda: random_block((12, 9, 10), 3, zeros=0.3), (4090, 4091, 4089)),
    "sparse, far apart": (lambda: random_block((300, 20, 9), 4, zeros=0.999), (1, 4000, 8190)),
    "all zero": (lambda: np.zeros((9, 10, 11), np.float32), (5, 6, 7)),
    "one voxel": (lambda: np.pad(np.full((1, 1, 1), 3.5, np.float32), ((4, 2), (0, 6), (7, 0))), (8, 0, 123)),
    "full leaves": (lambda: random_block((16, 16, 8), 5, zeros=0.0), (0, 8, 16)),
    "a strided view": (lambda: random_block((16, 24, 32), 6)[:, ::-1].transpose(2, 1, 0), (32, 0, 8)),
}


@pytest.mark.parametrize("case", CASES)
def test_a_block_round_trips_bit_for_bit(tmp_path: Path, openvdb: Any, case: str) -> None:
    make, ijk = CASES[case]
    values = make()
    path = tmp_path / "a.vdb"
    write_float_grids(path, [FloatGrid("density", values, ijk, IDENTITY, {})])
    grids, file_meta = openvdb.readAll(str(path))
    assert [g.name for g in grids] == ["density"] and dict(file_meta) == {}
    grid, dense = read_dense(openvdb, path, "density", values.shape, ijk)
    assert np.array_equal(dense.view(np.uint32), expected_bits(values))
    assert grid.activeVoxelCount() == np.count_nonzero(values)
    assert grid.gridClass == openvdb.GridClass.FOG_VOLUME and grid.background == 0.0
    # the same tree as OpenVDB's own from the same block: leaves, internal nodes, no tiles
    reference = reference_grid(openvdb, values, ijk)
    assert (grid.leafCount(), grid.nonLeafCount()) == (reference.leafCount(), reference.nonLeafCount())
    assert grid.evalActiveVoxelBoundingBox() == reference.evalActiveVoxelBoundingBox()
    if np.count_nonzero(values):
        assert grid.evalActiveVoxelBoundingBox() == active_box(values, ijk)
    meta = dict(grid.metadata)
    assert meta["file_voxel_count"] == np.count_nonzero(values)
    assert (meta["file_bbox_min"], meta["file_bbox_max"]) == reference.evalActiveVoxelBoundingBox()
    assert meta["file_mem_bytes"] == reference.memUsage()


def test_extreme_floats_keep_their_bits_and_zeros_of_both_signs_are_background(tmp_path: Path,
                                                                             openvdb: Any) -> None:
    specials = np.array([0x00000001, 0x007FFFFF, 0x80000001, 0x00800000, 0x7F7FFFFF, 0xFF7FFFFF,
                         0x80000000, 0x00000000, 0xBF800000, 0x3F800001, 0x80800000], np.uint32).view(np.float32)
    values = np.zeros((11, 3, 20), np.float32)
    values[:, 1, 2] = specials
    values[3, 0, 19] = -0.0  # a negative zero alone in its leaf (z 24..31): no leaf for it
    path = tmp_path / "x.vdb"
    write_float_grids(path, [FloatGrid("density", values, (7, 8, 9), IDENTITY, {})])
    grid, dense = read_dense(openvdb, path, "density", values.shape, (7, 8, 9))
    assert np.array_equal(dense.view(np.uint32), expected_bits(values))
    assert dense[:, 1, 2].view(np.uint32)[0] == 1 and dense[:, 1, 2][4] == np.finfo(np.float32).max
    assert grid.activeVoxelCount() == np.count_nonzero(values) == 9  # the two zeros are inactive
    accessor = grid.getConstAccessor()
    assert not accessor.isValueOn((7 + 6, 9, 11)) and not accessor.isValueOn((10, 8, 28))  # +0.0 and -0.0
    assert accessor.isValueOn((7, 9, 11))  # the smallest subnormal is a value like any other
    # as OpenVDB's own copyFromArray(tolerance=0) decides, which haarvol's write_vdb uses
    reference = reference_grid(openvdb, values, (7, 8, 9))
    assert reference.activeVoxelCount() == 9 and grid.leafCount() == reference.leafCount() == 3


def test_several_grids_with_metadata_and_an_affine_transform(tmp_path: Path, openvdb: Any) -> None:
    matrix = affine()
    metadata: dict[str, Any] = {
        "flag": True, "off": False, "small": 42, "negative": -7, "int32_max": 2**31 - 1, "big": 2**40,
        "big_negative": -(2**63), "ratio": 0.1, "whole": 3.0, "text": "héllo wörld", "empty": "",
        "origin": (1.5, -2.25, 1e300), "window": (-1024.0, 0.25), "ints": (1, 2, 3), "numpy": np.float32(0.5),
        "np_int": np.int64(9),
    }
    blocks = {name: (random_block((20, 24, 28), seed), (seed * 3, seed * 50, seed * 100))
              for seed, name in enumerate(["r", "g", "b", "density"], start=1)}
    path = tmp_path / "rgba.vdb"
    write_float_grids(path, [FloatGrid(name, values, ijk, matrix.tolist(), {**metadata, "channel": name})
                             for name, (values, ijk) in blocks.items()])
    grids, _ = openvdb.readAll(str(path))
    assert sorted(g.name for g in grids) == ["b", "density", "g", "r"]
    # what the real binding and writer produce for the same grid and metadata
    reference_path = tmp_path / "reference.vdb"
    references = [reference_grid(openvdb, values, ijk, name, {**metadata, "channel": name})
                  for name, (values, ijk) in blocks.items()]
    for reference in references:
        reference.transform = openvdb.createLinearTransform(matrix.tolist())
    openvdb.write(str(reference_path), grids=references)
    ours, theirs = metadata_types(path), metadata_types(reference_path)
    for name, (values, ijk) in blocks.items():
        grid, dense = read_dense(openvdb, path, name, values.shape, ijk)
        assert np.array_equal(dense.view(np.uint32), expected_bits(values)), name
        assert grid.gridClass == openvdb.GridClass.FOG_VOLUME
        meta = dict(grid.metadata)
        reference = dict(openvdb.read(str(reference_path), name).metadata)
        assert meta.pop("file_compression") == "active values"
        reference.pop("file_compression")  # Blosc in this build of OpenVDB
        assert sorted(meta) == sorted(reference)
        for key in ["class", "name", "file_bbox_min", "file_bbox_max", "file_voxel_count", "file_mem_bytes"]:
            assert meta[key] == reference[key], key
        # the values exactly as given: the binding's grid[key] = 0.1 passes a float through a C
        # float first (its std::variant tries float before double), so the reference can't serve here
        for key, value in {**metadata, "channel": name}.items():
            given = tuple(float(v) for v in value) if isinstance(value, tuple) else value
            assert meta[key] == given and type(meta[key]) is type(reference[key]), key
        assert meta["ratio"] == 0.1 and meta["origin"] == (1.5, -2.25, 1e300) and meta["text"] == "héllo wörld"
        # the type strings themselves: int32 when it fits, else int64; double; vec3d; bool; string
        theirs[name].pop("file_delayed_load", None)  # an optional seek table, not written here
        assert list(ours[name].items()) == list(theirs[name].items())  # in OpenVDB's order too
        assert ours[name]["small"] == "int32" and ours[name]["big"] == "int64" and ours[name]["ratio"] == "double"
        assert ours[name]["origin"] == "vec3d" and ours[name]["file_bbox_min"] == "vec3i"
        assert ours[name]["window"] == "vec2d" and meta["window"] == (-1024.0, 0.25)
        for index in [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1), (17, -3, 250), (4096, 1, -9)]:
            world = np.array([*index, 1.0]) @ matrix
            got = np.array(grid.transform.indexToWorld(index))
            assert np.allclose(got, world[:3], rtol=1e-12, atol=1e-12 * np.abs(world[:3]).max()), index
        assert np.allclose(grid.transform.voxelSize(), np.linalg.norm(matrix[:3, :3], axis=1), rtol=1e-12)


def test_vdb_print_an_independent_reader_agrees(tmp_path: Path) -> None:
    vdb_print = shutil.which("vdb_print")
    assert vdb_print, "vdb_print is missing: apt-get install libopenvdb-tools"
    blocks = {"r": (random_block((30, 17, 9), 11), (0, 0, 0)),
              "g": (random_block((8, 8, 8), 12, zeros=0.9), (4093, 2, 130)),
              "b": (np.zeros((4, 4, 4), np.float32), (1, 2, 3)),
              "density": (random_block((64, 3, 70), 13, zeros=0.2), (100, 4095, 7))}
    path = tmp_path / "p.vdb"
    write_float_grids(path, [FloatGrid(n, v, ijk, affine().tolist(), {"note": n}) for n, (v, ijk) in blocks.items()])
    text = subprocess.run([vdb_print, "-l", "-m", str(path)], capture_output=True, text=True, timeout=60,
                          check=True).stdout
    assert text.startswith("VDB version: 12.0/224")
    sections = {m.group(1): m.group(2) for m in re.finditer(r"^Name: (\S+)\n(.*?)(?=^Name: |\Z)", text, re.M | re.S)}
    assert sorted(sections) == sorted(blocks)
    for name, (values, ijk) in blocks.items():
        section = sections[name]
        count = int(re.search(r"Number of active voxels:\s+([\d,]+)", section).group(1).replace(",", ""))
        assert count == np.count_nonzero(values), name
        assert "Type: Tree_float_5_4_3" in section and "class: fog volume" in section and f"note: {name}" in section
        if count:
            lo, hi = active_box(values, ijk)
            box = f"Bounding box of active voxels: [{lo[0]}, {lo[1]}, {lo[2]}] -> [{hi[0]}, {hi[1]}, {hi[2]}]"
            assert box in section, name
        else:
            assert "Tree is empty!" in section


def good_grid() -> FloatGrid:
    return FloatGrid("density", random_block((9, 9, 9), 21), (1, 2, 3), IDENTITY, {"a": 1})


def with_values(values: Any) -> Callable[[FloatGrid], FloatGrid]:
    return lambda g: replace(g, values=values)


BAD: dict[str, tuple[Callable[[FloatGrid], Any], str]] = {
    "2-d values": (with_values(np.ones((4, 4), np.float32)), "3-d block"),
    "4-d values": (with_values(np.ones((2, 2, 2, 2), np.float32)), "3-d block"),
    "empty block": (with_values(np.ones((0, 2, 2), np.float32)), "non-empty block"),
    "a list": (with_values([[[1.0]]]), "numpy array"),
    "float64": (with_values(np.ones((2, 2, 2))), "float32"),
    "uint16": (with_values(np.ones((2, 2, 2), np.uint16)), "float32"),
    "big-endian float32": (with_values(np.ones((2, 2, 2), ">f4")), "float32"),
    "NaN": (with_values(np.array([[[1.0, np.nan]]], np.float32)), "finite"),
    "infinity": (with_values(np.array([[[-np.inf]]], np.float32)), "finite"),
    "negative ijk": (lambda g: replace(g, ijk=(0, -1, 0)), "ijk >= 0"),
    "two ijk": (lambda g: replace(g, ijk=(0, 1)), "three integers"),
    "float ijk": (lambda g: replace(g, ijk=(0.0, 1, 2)), "three integers"),
    "past int32": (lambda g: replace(g, ijk=(0, 2**31 - 5, 0)), "int32"),
    "3x3 matrix": (lambda g: replace(g, matrix=np.eye(3).tolist()), "4x4"),
    "ragged matrix": (lambda g: replace(g, matrix=[[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "4x4"),
    "NaN matrix": (lambda g: replace(g, matrix=np.where(np.eye(4) == 1, np.nan, 0).tolist()), "finite"),
    "projective matrix": (lambda g: replace(g, matrix=[[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                          "affine"),
    "singular matrix": (lambda g: replace(g, matrix=[[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                        "invertible"),
    "empty name": (lambda g: replace(g, name=""), "non-empty name"),
    "name with the separator": (lambda g: replace(g, name="a\x1eb"), "non-empty name"),
    "single": (lambda g: replace(g, metadata={"v": (1.0,)}), "2 or 3 numbers"),
    "quadruple": (lambda g: replace(g, metadata={"v": (1.0, 2.0, 3.0, 4.0)}), "2 or 3 numbers"),
    "text in a tuple": (lambda g: replace(g, metadata={"v": (1.0, "2", 3.0)}), "2 or 3 numbers"),
    "list value": (lambda g: replace(g, metadata={"v": [1.0, 2.0, 3.0]}), "found list"),
    "None value": (lambda g: replace(g, metadata={"v": None}), "found NoneType"),
    "past int64": (lambda g: replace(g, metadata={"v": 2**63}), "int64"),
    "reserved name": (lambda g: replace(g, metadata={"class": "level set"}), "the writer sets"),
    "empty key": (lambda g: replace(g, metadata={"": 1}), "non-empty str"),
    "int key": (lambda g: replace(g, metadata={1: 1}), "non-empty str"),
    "duplicate names": (lambda g: [g, replace(g, values=np.ones((2, 2, 2), np.float32))], "unique"),
    "no grid": (lambda g: [], "at least one grid"),
    "a grid, not a list": (lambda g: g, "sequence of FloatGrid"),
    "not a grid": (lambda g: [g, {"name": "x"}], "expected a FloatGrid"),
}


# refused before a grid has a usable name: the message names the path (and the grid's position)
UNNAMED = {"empty name", "name with the separator", "no grid", "a grid, not a list", "not a grid"}


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_refused_and_leaves_the_file_alone(tmp_path: Path, case: str) -> None:
    change, expected = BAD[case]
    changed = change(good_grid())
    grids = changed if isinstance(changed, list) or case == "a grid, not a list" else [changed]
    fresh = tmp_path / "fresh.vdb"
    with pytest.raises(InvalidInputError) as caught:
        write_float_grids(fresh, grids)
    message = str(caught.value)
    assert str(fresh) in message and expected in message and "expected" in message, message
    if case not in UNNAMED:
        assert "grid 'density'" in message and "found" in message, message
    assert list(tmp_path.iterdir()) == []
    # an existing file stays as it was
    existing = tmp_path / "existing.vdb"
    write_float_grids(existing, [good_grid()])
    before = existing.read_bytes()
    with pytest.raises(InvalidInputError):
        write_float_grids(existing, grids)
    assert existing.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["existing.vdb"]


def test_a_write_that_fails_half_way_leaves_no_partial_file(tmp_path: Path, openvdb: Any,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    existing = tmp_path / "existing.vdb"
    write_float_grids(existing, [good_grid()])
    before = existing.read_bytes()
    real_tree = vdb_file._tree
    calls: list[int] = []

    def failing_tree(values: np.ndarray, ijk: tuple[int, ...]) -> Any:
        calls.append(1)
        if len(calls) == 2:  # the first grid is already in the temporary file
            raise MemoryError("out of memory in the second grid")
        return real_tree(values, ijk)

    monkeypatch.setattr(vdb_file, "_tree", failing_tree)
    for target in (existing, tmp_path / "new.vdb"):
        calls.clear()
        with pytest.raises(MemoryError):
            write_float_grids(target, [good_grid(), replace(good_grid(), name="second")])
    assert existing.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["existing.vdb"]
    assert openvdb.read(str(existing), "density").activeVoxelCount() == np.count_nonzero(good_grid().values)

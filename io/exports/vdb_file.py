"""OpenVDB ``.vdb`` files of float fog volumes, written with numpy alone (no openvdb module).

For Blender releases whose Python has no ``openvdb`` (bpy 4.2): the layout the real library
writes for a fog volume without Blosc; read back bit for bit by OpenVDB 12 and listed by
OpenVDB 10's ``vdb_print`` (``tests/io/test_vdb_file.py``).

Format choices, each from the OpenVDB sources (``openvdb/openvdb/...``):

- File format version 224 (``OPENVDB_FILE_VERSION_MULTIPASS_IO``, ``version.h.in``), the
  version of every release from 3.3 to 12.x; 225 (13.0, half grids) changes nothing a float
  grid needs, and an older reader warns about a newer version (``Archive::readHeader``).
  The library version written is 12.0, the OpenVDB these files are checked against.
- Per-grid compression flags ``COMPRESS_ACTIVE_MASK`` (0x2) only: ``Archive::setGridCompression``
  clears ``COMPRESS_ZIP`` for every fog volume, so ZIP would be a flag OpenVDB itself never
  writes for this grid class, and Blosc needs a codec numpy lacks. With ACTIVE_MASK alone a
  node writes its per-node metadata byte 0 (``NO_MASK_OR_INACTIVE_VALS``: every inactive
  value is the background, ``io/Compression.h`` ``MaskCompress``) and then only its active
  values, raw little-endian (``writeCompressedValues``): an internal node writes just the
  byte, a leaf its value mask, the byte and its active float32 values in offset order.
- A voxel whose value compares equal to 0.0 (+0.0 and -0.0) is inactive background, as
  ``copyFromArray(tolerance=0)`` makes it in :func:`haarvol.io.exports.openvdb.write_vdb`;
  a -0.0 therefore reads back as +0.0. Every other voxel is active with its exact bits.
- Tree ``Tree_float_5_4_3`` without tiles: a leaf (8^3) only where a voxel is active, an
  internal node (16^3 leaves, then 32^3 of those) only above a leaf; root children in
  ``std::map<Coord>`` order (x, then y, then z), node children in offset order (x slowest).
- Grid metadata as ``Archive::writeGrid`` with grid statistics on (its default): ``class``,
  ``name``, ``file_bbox_min``/``file_bbox_max`` (vec3i, ``CoordBBox()``'s inverted box for an
  empty grid), ``file_voxel_count`` and ``file_mem_bytes`` (int64), ``file_compression``
  (``compressionToString``: ``"active values"``); ``is_saved_as_half_float`` and
  ``file_delayed_load`` are left out, as OpenVDB leaves them out of a grid that never set
  them (the first) or when delayed loading is off (the second, an optional seek table).
- User metadata typed as pyopenvdb types a Python value (``python/pyTypeCasters.h``,
  ``grid[key] = value``): bool ``bool``, int ``int32`` when it fits else ``int64``, float
  ``double``, str ``string``, a 2- or 3-tuple of numbers ``vec2d`` or ``vec3d``.
- The transform is an ``AffineMap``: the 4x4 index-to-world matrix as 16 doubles, row by row
  (``math/Maps.h``, ``Mat4::write``; OpenVDB multiplies row vectors, translation last row).
"""

from __future__ import annotations

import os
import struct
import uuid
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from haarvol.atomic import atomic_path
from haarvol.errors import InvalidInputError

__all__ = ["FloatGrid", "MetaValue", "write_float_grids", "FILE_VERSION", "LIBRARY_VERSION"]

MetaValue = bool | int | float | str | tuple[float, ...]

FILE_VERSION = 224
LIBRARY_VERSION = (12, 0)

_MAGIC = 0x56444220
_TREE_TYPE = "Tree_float_5_4_3"
_COMPRESS_ACTIVE_MASK = 0x2
_NO_MASK_OR_INACTIVE_VALS = b"\x00"
_INT32 = (-(2**31), 2**31 - 1)
_INT64 = (-(2**63), 2**63 - 1)
# metadata the writer sets itself; a user value would silently shadow the grid's own
_RESERVED = frozenset({"name", "class", "file_bbox_min", "file_bbox_max", "file_voxel_count", "file_mem_bytes",
                       "file_compression", "file_delayed_load", "is_saved_as_half_float"})
# node memUsage() in OpenVDB 12 on x86-64, for the informational file_mem_bytes only:
# internal nodes NUM_VALUES * 8 + two masks + Coord (InternalNode::memUsage), a float
# leaf sizeof(LeafNode) + 512 floats, the root sizeof(RootNode) (measured)
_ROOT_BYTES = 1304
_INTERNAL5_BYTES = 32768 * 8 + 2 * 4096 + 12
_INTERNAL4_BYTES = 4096 * 8 + 2 * 512 + 12
_LEAF_BYTES = 96 + 512 * 4
# the grid descriptor's name separator (io/GridDescriptor.cc): a name holding it is cut there on read
_NAME_SEPARATOR = "\x1e"


@dataclass(frozen=True)
class FloatGrid:
    """One float fog-volume grid: a dense block in OpenVDB index order.

    ``values[i, j, k]`` is voxel ``(x0 + i, y0 + j, z0 + k)`` with ``ijk = (x0, y0, z0)``;
    ``matrix`` maps index to world with row vectors (``world = [i j k 1] @ matrix``).
    """

    name: str
    values: NDArray[np.float32]
    ijk: tuple[int, int, int]
    matrix: Sequence[Sequence[float]]
    metadata: Mapping[str, MetaValue]


@dataclass(frozen=True)
class _Tree:
    """A grid's leaves in file order and the nodes above them."""

    leaf_keys: NDArray[np.int64]      # per leaf: tree-order key (root rank, internal-4 slot, leaf slot)
    root_origins: NDArray[np.int64]   # per root child (internal-5 node): its origin, in file order
    masks: NDArray[np.uint8]          # per leaf: its value mask, 64 bytes
    counts: NDArray[np.int64]         # per leaf: active voxels
    active: NDArray[np.float32]       # every active value, leaf after leaf, each in offset order
    bbox: tuple[tuple[int, int, int], tuple[int, int, int]]


def write_float_grids(path: str | os.PathLike[str], grids: Sequence[FloatGrid]) -> tuple[int, ...]:
    """Write ``grids`` to the ``.vdb`` file ``path`` (see the module docstring); returns
    each grid's active voxel count.

    Every grid is checked before anything is written; the file is written to a
    temporary name and renamed over ``path``, so a failure leaves ``path`` as it was.
    Raises :class:`InvalidInputError` naming the path, the grid and what was wrong.
    """
    target = Path(path)
    checked = _checked(target, grids)
    with atomic_path(target) as temp, open(temp, "wb") as handle:
        _write_header(handle)
        handle.write(struct.pack("<I", 0))  # no file-level metadata
        handle.write(struct.pack("<i", len(checked)))
        return tuple(_write_grid(handle, grid, matrix, entries) for grid, matrix, entries in checked)


def _checked(path: Path, grids: Sequence[FloatGrid]) -> list[tuple[FloatGrid, NDArray[np.float64], list[bytes]]]:
    if isinstance(grids, FloatGrid) or not isinstance(grids, Sequence):
        raise InvalidInputError(f"{path}: expected a sequence of FloatGrid, found {type(grids).__name__}")
    if not grids:
        raise InvalidInputError(f"{path}: expected at least one grid, found none")
    seen: set[str] = set()
    out = []
    for n, grid in enumerate(grids):
        if not isinstance(grid, FloatGrid):
            raise InvalidInputError(f"{path}: grid {n}: expected a FloatGrid, found {type(grid).__name__}")
        name = grid.name
        if not isinstance(name, str) or not name or _NAME_SEPARATOR in name:
            raise InvalidInputError(f"{path}: grid {n}: expected a non-empty name without '\\x1e', found {name!r}")
        _utf8(path, f"grid {n}", "name", name)
        where = f"{path}: grid {name!r}"
        if name in seen:
            raise InvalidInputError(f"{where}: expected unique grid names, found {name!r} twice")
        seen.add(name)
        values = grid.values
        if not isinstance(values, np.ndarray):
            raise InvalidInputError(f"{where}: expected a numpy array of values, found {type(values).__name__}")
        if values.ndim != 3:
            raise InvalidInputError(f"{where}: expected a 3-d block of values, found {values.ndim} dimensions "
                                    f"{values.shape}")
        if 0 in values.shape:
            raise InvalidInputError(f"{where}: expected a non-empty block, found shape {values.shape}")
        if values.dtype != np.dtype(np.float32):
            raise InvalidInputError(f"{where}: expected float32 values (native byte order), found {values.dtype}")
        if not np.isfinite(values).all():
            raise InvalidInputError(f"{where}: expected finite values, found NaN or infinity "
                                    f"(at index {tuple(int(i) for i in np.argwhere(~np.isfinite(values))[0])})")
        ijk = grid.ijk
        if (not isinstance(ijk, Sequence) or len(ijk) != 3
                or not all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in ijk)):
            raise InvalidInputError(f"{where}: expected ijk as three integers, found {ijk!r}")
        if any(int(v) < 0 for v in ijk):
            raise InvalidInputError(f"{where}: expected ijk >= 0, found {tuple(int(v) for v in ijk)}")
        if any(int(v) + s - 1 > _INT32[1] for v, s in zip(ijk, values.shape)):
            raise InvalidInputError(f"{where}: expected the block to end at index <= {_INT32[1]} (int32), found "
                                    f"ijk {tuple(int(v) for v in ijk)} + shape {values.shape}")
        out.append((grid, _checked_matrix(where, grid.matrix), _meta_entries(where, grid.metadata)))
    return out


def _checked_matrix(where: str, matrix: Sequence[Sequence[float]]) -> NDArray[np.float64]:
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{where}: expected a 4x4 matrix of numbers, found {matrix!r} ({exc})") from None
    if m.shape != (4, 4):
        raise InvalidInputError(f"{where}: expected a 4x4 matrix, found shape {m.shape}")
    if not np.isfinite(m).all():
        raise InvalidInputError(f"{where}: expected a finite matrix, found {m.tolist()}")
    if m[:, 3].tolist() != [0.0, 0.0, 0.0, 1.0]:
        # AffineMap(Mat4d) refuses it (math/Maps.h isAffine: last column exactly 0, 0, 0, 1)
        raise InvalidInputError(f"{where}: expected an affine matrix (last column 0, 0, 0, 1; translation in the "
                                f"last row), found last column {m[:, 3].tolist()}")
    det = float(np.linalg.det(m[:3, :3]))
    if not abs(det) >= 3e-15:
        # AffineMap::updateAcceleration throws on read below 3 * Tolerance<double> (1e-15)
        raise InvalidInputError(f"{where}: expected an invertible matrix (|det| of the 3x3 part >= 3e-15, "
                                f"which OpenVDB requires), found det {det:g}")
    return m


def _utf8(path: Path, where: str, what: str, text: str) -> bytes:
    try:
        return text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise InvalidInputError(f"{path}: {where}: expected {what} encodable as UTF-8, "
                                f"found {text!r} ({exc})") from None


def _string(data: bytes) -> bytes:
    return struct.pack("<I", len(data)) + data


def _entry(name: str, type_name: str, payload: bytes) -> bytes:
    return _string(name.encode("utf-8")) + _string(type_name.encode("ascii")) + _string(payload)


def _meta_entries(where: str, metadata: Mapping[str, MetaValue]) -> list[bytes]:
    if not isinstance(metadata, Mapping):
        raise InvalidInputError(f"{where}: expected a mapping of metadata, found {type(metadata).__name__}")
    entries = []
    for key, value in metadata.items():
        if not isinstance(key, str) or not key:
            raise InvalidInputError(f"{where}: expected non-empty str metadata names, found {key!r}")
        try:
            key.encode("utf-8")
        except UnicodeEncodeError:
            raise InvalidInputError(f"{where}: expected metadata names encodable as UTF-8, found {key!r}") from None
        if key in _RESERVED:
            raise InvalidInputError(f"{where}: expected metadata names other than those the writer sets "
                                    f"({', '.join(sorted(_RESERVED))}), found {key!r}")
        entries.append(_entry(key, *_typed(f"{where}: metadata {key!r}", value)))
    return entries


def _typed(where: str, value: object) -> tuple[str, bytes]:
    # bool before int: a bool is an int to isinstance, and to pyopenvdb's own tests
    if isinstance(value, (bool, np.bool_)):
        return "bool", struct.pack("<?", bool(value))
    if isinstance(value, (int, np.integer)):
        n = int(value)
        if _INT32[0] <= n <= _INT32[1]:
            return "int32", struct.pack("<i", n)
        if _INT64[0] <= n <= _INT64[1]:
            return "int64", struct.pack("<q", n)
        raise InvalidInputError(f"{where}: expected an int within int64, found {n}")
    if isinstance(value, (float, np.floating)):
        return "double", struct.pack("<d", float(value))
    if isinstance(value, str):
        try:
            return "string", value.encode("utf-8")
        except UnicodeEncodeError:
            raise InvalidInputError(f"{where}: expected a string encodable as UTF-8, found {value!r}") from None
    if isinstance(value, tuple):
        if len(value) not in (2, 3) or not all(isinstance(v, (int, float, np.integer, np.floating))
                                               and not isinstance(v, (bool, np.bool_)) for v in value):
            raise InvalidInputError(f"{where}: expected a tuple of 2 or 3 numbers (vec2d, vec3d), found {value!r}")
        return f"vec{len(value)}d", struct.pack(f"<{len(value)}d", *(float(v) for v in value))
    raise InvalidInputError(f"{where}: expected bool, int, float, str or a 2- or 3-tuple of numbers, "
                            f"found {type(value).__name__}")


def _write_header(handle: BinaryIO) -> None:
    # Archive::writeHeader: int64 magic, uint32 file version, uint32 library major and
    # minor, char hasGridOffsets, 36 uuid characters (no length: a fixed-size field)
    handle.write(struct.pack("<qIIIB", _MAGIC, FILE_VERSION, *LIBRARY_VERSION, 1))
    handle.write(str(uuid.uuid4()).upper().encode("ascii"))


def _write_grid(handle: BinaryIO, grid: FloatGrid, matrix: NDArray[np.float64], entries: list[bytes]) -> int:
    tree = _tree(grid.values, tuple(int(v) for v in grid.ijk))
    # GridDescriptor::writeHeader then writeStreamPos (grid, block and end offsets, patched below)
    handle.write(_string(grid.name.encode("utf-8")) + _string(_TREE_TYPE.encode("ascii")) + _string(b""))
    offsets_at = handle.tell()
    handle.write(bytes(24))
    grid_pos = handle.tell()
    handle.write(struct.pack("<I", _COMPRESS_ACTIVE_MASK))
    n4 = int(np.unique(tree.leaf_keys >> 12).size)
    (lo, hi), count = tree.bbox, int(tree.counts.sum())
    mem = (_ROOT_BYTES + _INTERNAL5_BYTES * len(tree.root_origins) + _INTERNAL4_BYTES * n4
           + _LEAF_BYTES * len(tree.masks))
    entries = entries + [
        _entry("class", "string", b"fog volume"),
        _entry("file_bbox_max", "vec3i", struct.pack("<3i", *hi)),
        _entry("file_bbox_min", "vec3i", struct.pack("<3i", *lo)),
        _entry("file_compression", "string", b"active values"),
        _entry("file_mem_bytes", "int64", struct.pack("<q", mem)),
        _entry("file_voxel_count", "int64", struct.pack("<q", count)),
        _entry("name", "string", grid.name.encode("utf-8")),
    ]
    handle.write(struct.pack("<I", len(entries)))
    # MetaMap is a std::map: OpenVDB writes its entries sorted by name (byte order)
    handle.writelines(sorted(entries, key=_entry_name))
    handle.write(_string(b"AffineMap") + matrix.astype("<f8").tobytes())
    handle.writelines(_topology(tree))
    block_pos = handle.tell()
    header = np.zeros((len(tree.masks), 65), np.uint8)
    header[:, :64] = tree.masks  # the 65th byte: NO_MASK_OR_INACTIVE_VALS
    values = tree.active.astype("<f4", copy=False).view(np.uint8).data
    ends = np.cumsum(tree.counts * 4).tolist()
    start = 0
    for leaf, end in enumerate(ends):
        handle.write(header[leaf].data)
        handle.write(values[start:end])
        start = end
    end_pos = handle.tell()
    handle.seek(offsets_at)
    handle.write(struct.pack("<qqq", grid_pos, block_pos, end_pos))
    handle.seek(end_pos)
    return count


def _entry_name(entry: bytes) -> bytes:
    (length,) = struct.unpack_from("<I", entry)
    return entry[4:4 + length]


def _bits(slots: NDArray[np.int64], size: int) -> bytes:
    # NodeMask::save: bit n is bit n & 63 of little-endian uint64 word n >> 6, i.e. bit n & 7 of byte n >> 3
    on = np.zeros(size, bool)
    on[slots] = True
    return np.packbits(on, bitorder="little").tobytes()


def _topology(tree: _Tree) -> Iterator[bytes]:
    # Tree::writeTopology: int32 buffer count 1; RootNode: background, tile count, child count
    yield struct.pack("<ifII", 1, 0.0, 0, len(tree.root_origins))
    roots = tree.leaf_keys >> 27
    internal4 = tree.leaf_keys >> 12
    root_starts = np.flatnonzero(np.diff(roots, prepend=-1))
    root_ends = np.append(root_starts[1:], len(roots))
    for origin, r0, r1 in zip(tree.root_origins, root_starts, root_ends):
        yield struct.pack("<3i", *(int(v) for v in origin))
        keys = internal4[r0:r1]
        starts = np.flatnonzero(np.diff(keys, prepend=-1))
        ends = np.append(starts[1:], len(keys))
        # InternalNode::writeTopology: child mask, value mask (all off: no tiles), then the
        # compressed tile values: byte 0, and no active values to follow
        yield _bits(keys[starts] & 0x7FFF, 32768) + bytes(4096) + _NO_MASK_OR_INACTIVE_VALS
        for s, e in zip(starts + r0, ends + r0):
            yield _bits(tree.leaf_keys[s:e] & 0xFFF, 4096) + bytes(512) + _NO_MASK_OR_INACTIVE_VALS
            yield tree.masks[s:e].tobytes()  # LeafNode::writeTopology: its value mask


def _tree(values: NDArray[np.float32], ijk: tuple[int, ...]) -> _Tree:
    start = np.array(ijk, np.int64)
    lo = start & ~7
    hi = (start + np.array(values.shape, np.int64) + 7) & ~7
    nx, ny, nz = (int(v) for v in (hi - lo) // 8)
    if (lo == start).all() and (hi - lo == values.shape).all() and values.flags.c_contiguous:
        block = values
    else:  # widened to whole leaves, so that every leaf is one 8^3 sub-block
        block = np.zeros(tuple(int(v) for v in hi - lo), np.float32)
        at = start - lo
        block[at[0]:at[0] + values.shape[0], at[1]:at[1] + values.shape[1], at[2]:at[2] + values.shape[2]] = values
    # != 0: -0.0 is inactive background too (the module docstring)
    nonzero = block != 0
    # eight z-neighbouring flags as one uint64 word: two OR-reductions find the occupied
    # leaves five times faster than any() over the strided 8x8x8 axes
    words = nonzero.reshape(nx * 8, ny * 8, nz, 8).view(np.uint64)[..., 0].reshape(nx, 8, ny, 8, nz)
    occupied = np.nonzero(np.bitwise_or.reduce(np.bitwise_or.reduce(words, axis=3), axis=1))
    del nonzero, words
    leaf = [occupied[a].astype(np.int64) + lo[a] // 8 for a in range(3)]  # leaf index = voxel index >> 3
    # file order: root children by (x, y, z) of their origin (std::map<Coord>), then child
    # slots in offset order within each internal node; a key per leaf sorts them so
    root = [v >> 9 for v in leaf]
    root_min = [int(r.min()) if r.size else 0 for r in root]
    span = [int(r.max()) - m + 1 if r.size else 1 for r, m in zip(root, root_min)]
    if span[0] * span[1] * span[2] >= 2**36:  # the key's 36 bits of root rank; no block in memory gets near
        raise InvalidInputError(f"a block spanning {span} root nodes is beyond this writer")
    rank = ((root[0] - root_min[0]) * span[1] + (root[1] - root_min[1])) * span[2] + (root[2] - root_min[2])
    slot4 = ((leaf[0] >> 4) & 31) << 10 | ((leaf[1] >> 4) & 31) << 5 | ((leaf[2] >> 4) & 31)
    slot_leaf = (leaf[0] & 15) << 8 | (leaf[1] & 15) << 4 | (leaf[2] & 15)
    keys = rank << 27 | slot4 << 12 | slot_leaf
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    leaf = [v[order] for v in leaf]
    # leaf (a, b, c) of the block is tiles[a, b, c]: its 8^3 values, x slowest as in coordToOffset
    tiles = block.reshape(nx, 8, ny, 8, nz, 8).transpose(0, 2, 4, 1, 3, 5)
    leaf_values = tiles[tuple(occupied[a][order] for a in range(3))].reshape(-1, 512)
    leaf_on = leaf_values != 0
    firsts = np.flatnonzero(np.diff(keys >> 27, prepend=-1))
    root_origins = np.stack([(v >> 9)[firsts] << 12 for v in leaf], axis=1).reshape(-1, 3)
    if keys.size:
        cube = leaf_on.reshape(-1, 8, 8, 8)
        first, last = [], []
        for a in range(3):
            others = tuple(b for b in (1, 2, 3) if b != a + 1)
            # only the leaves on the box's faces can hold its first and last voxel along a
            low = np.flatnonzero(cube[leaf[a] == leaf[a].min()].any(axis=others).any(axis=0))
            high = np.flatnonzero(cube[leaf[a] == leaf[a].max()].any(axis=others).any(axis=0))
            first.append(int(leaf[a].min()) * 8 + int(low[0]))
            last.append(int(leaf[a].max()) * 8 + int(high[-1]))
        bbox = ((first[0], first[1], first[2]), (last[0], last[1], last[2]))
    else:
        bbox = ((_INT32[1],) * 3, (_INT32[0],) * 3)  # CoordBBox(): what OpenVDB writes for an empty grid
    return _Tree(keys, root_origins, np.packbits(leaf_on, axis=1, bitorder="little"),
                 np.count_nonzero(leaf_on, axis=1).astype(np.int64), leaf_values[leaf_on], bbox)

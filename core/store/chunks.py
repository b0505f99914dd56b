"""Reading a store: its metadata documents, parsed and checked, and its chunks, each
fetched, its crc32c verified and decoded by the codec its array's ``zarr.json`` names
(:func:`read_chunk`, the one way every reader of chunks goes), through an LRU cache
(:class:`ChunkReader`)."""

from __future__ import annotations

import itertools
import json
import threading
from collections import OrderedDict
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import unzigzag
from haarvol.errors import FormatError, InvalidInputError
from haarvol.store.bytes import ByteStore
from haarvol.store.checksum import crc32c
from haarvol.store.meta import ArrayMeta, StoreMeta, array_path

MAX_METADATA_BYTES = 1 << 20  # a store's zarr.json documents are a few kB


def parse_json(raw: bytes, where: str) -> Any:
    """A metadata document; FormatError for anything that is not modest, valid JSON (a
    FormatError makes a remote fetch retry, in case the body was damaged in transit)."""
    if len(raw) > MAX_METADATA_BYTES:
        raise FormatError(f"{where}: {len(raw)} bytes, more than the {MAX_METADATA_BYTES} a metadata "
                          "document may hold")
    try:
        return json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{where}: not valid JSON: {exc}") from None
    except (ValueError, RecursionError) as exc:  # an integer of over 4300 digits; nesting too deep
        raise FormatError(f"{where}: not valid JSON: {type(exc).__name__}: {exc}") from None


def read_array_meta(store: ByteStore, path: str) -> ArrayMeta:
    """The array ``path``'s metadata, fetched, parsed and checked; a FormatError naming
    the file for anything else."""
    where = f"{store.url}/{path}/zarr.json"
    found = store.get_checked(f"{path}/zarr.json", lambda raw: parse_json(raw, where))
    if found is None:
        raise FormatError(f"{where}: missing (the array {path} is not in the store)")
    return ArrayMeta.from_document(found[1], where)


def read_group_meta(store: ByteStore) -> StoreMeta:
    """Parse the root ``zarr.json``'s haarvol attributes; clear errors for bad metadata."""
    where = f"{store.url}/zarr.json"
    found = store.get_checked("zarr.json", lambda raw: parse_json(raw, where))
    if found is None:
        raise FormatError(f"{where}: missing; not a zarr v3 store")
    document = found[1]
    if not isinstance(document, dict) or document.get("zarr_format") != 3 or document.get("node_type") != "group":
        raise FormatError(f"{where}: expected a zarr v3 group")
    return StoreMeta.from_attrs(document.get("attributes"), where)


@dataclass
class FetchStats:
    """What a reader fetched: chunks, bytes over the wire, chunks served from the cache."""

    chunks_read: int = 0
    bytes_fetched: int = 0
    cache_hits: int = 0
    keys: list[str] = field(default_factory=list)


class ChunkReader:
    """Decoded chunks of a store's arrays, through an LRU cache bounded in bytes."""

    def __init__(self, store: ByteStore, meta: StoreMeta, *, cache_bytes: int = 256 << 20) -> None:
        self.store = store
        self.meta = meta
        self.cache_bytes = cache_bytes
        self.stats = FetchStats()
        self._cache: OrderedDict[tuple[str, tuple[int, ...]], NDArray[Any]] = OrderedDict()
        self._cached = 0
        self.peak_cached = 0  # the most bytes held after an insertion: <= max(cache_bytes, one chunk)
        self._lock = threading.Lock()
        self._arrays: dict[str, ArrayMeta] = {}

    def array_meta(self, path: str) -> ArrayMeta:
        """The metadata of the array ``path``, checked against the group's; fetched once."""
        if path not in self._arrays:
            where = f"{self.store.url}/{path}/zarr.json"
            info = read_array_meta(self.store, path)
            level, key = _level_key(path)
            if info.chunks != tuple(self.meta.chunk_shape(level, key)):
                raise FormatError(f"{where}: field chunk_shape {list(info.chunks)} differs from the group's "
                                  f"chunks {list(self.meta.chunk_shape(level, key))}")
            _check_array_against_group(self.meta, level, key, info, where)
            self._arrays[path] = info
        return self._arrays[path]

    def chunk(self, level: int, key: str | None, index: tuple[int, ...]) -> NDArray[Any]:
        """The decoded chunk ``index`` of an array, cropped to the array's bounds."""
        path = array_path(level, key)
        cache_key = (path, index)
        with self._lock:
            hit = self._cache.get(cache_key)
            if hit is not None:
                self._cache.move_to_end(cache_key)
                self.stats.cache_hits += 1
                return hit
        info = self.array_meta(path)
        chunk_shape, shape = info.chunks, info.shape
        if len(index) != len(shape) or any(not 0 <= i < -(-n // c) for i, n, c in zip(index, shape, chunk_shape)):
            raise InvalidInputError(f"{path}: chunk {index} is outside the chunk grid")
        key_name = f"{path}/c/" + "/".join(str(i) for i in index)
        raw, decoded = require_chunk(self.store, key_name, info)
        crop = tuple(slice(0, min(c, n - i * c)) for i, n, c in zip(index, shape, chunk_shape))
        data = decoded[crop]
        data = unzigzag(data, self.meta.detail_dtype) if info.zigzag else data
        with self._lock:
            self.stats.chunks_read += 1
            self.stats.bytes_fetched += len(raw)
            self.stats.keys.append(key_name)
            previous = self._cache.pop(cache_key, None)  # another thread fetched it meanwhile
            self._cached += data.nbytes - (0 if previous is None else previous.nbytes)
            self._cache[cache_key] = data
            while self._cached > self.cache_bytes and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cached -= old.nbytes
            self.peak_cached = max(self.peak_cached, self._cached)
        return data

    def chunk_indices(self, level: int, key: str | None, lo: Sequence[int], hi: Sequence[int]) -> list[tuple[int, ...]]:
        """Indices of the chunks intersecting the box ``[lo, hi)`` of an array."""
        # from the group's metadata: planning a request fetches no array metadata
        chunk_shape = self.meta.chunk_shape(level, key)
        if any(h <= l for l, h in zip(lo, hi)):
            return []
        return list(itertools.product(*(range(l // c, -(-h // c)) for l, h, c in zip(lo, hi, chunk_shape))))

    def read_box_steps(self, level: int, key: str | None, lo: Sequence[int], hi: Sequence[int]
                       ) -> Generator[None, None, NDArray[Any]]:
        """Assemble the box ``[lo, hi)`` of an array chunk by chunk, yielding after each
        chunk; the generator's return value is the box (all axes, channels included)."""
        chunk_shape = self.array_meta(array_path(level, key)).chunks
        dtype = self.meta.approx_dtype if key is None else self.meta.detail_dtype
        out = np.empty(tuple(h - l for l, h in zip(lo, hi)), dtype)
        for index in self.chunk_indices(level, key, lo, hi):
            data = self.chunk(level, key, index)
            start = [i * c for i, c in zip(index, chunk_shape)]
            src = tuple(slice(max(l, s) - s, min(h, s + n) - s) for l, h, s, n in zip(lo, hi, start, data.shape))
            dst = tuple(slice(max(l, s) - l, min(h, s + n) - l) for l, h, s, n in zip(lo, hi, start, data.shape))
            out[dst] = data[src]
            yield None
        return out

    def read_box(self, level: int, key: str | None, lo: Sequence[int], hi: Sequence[int]) -> NDArray[Any]:
        """The box ``[lo, hi)`` of an array, from its chunks."""
        steps = self.read_box_steps(level, key, lo, hi)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                box: NDArray[Any] = done.value
                return box


def _level_key(path: str) -> tuple[int, str | None]:
    """The inverse of :func:`array_path`."""
    if path == "approx":
        return 0, None
    _, level, key = path.split("/")
    return int(level), key


def _check_array_against_group(meta: StoreMeta, level: int, key: str | None, info: ArrayMeta, where: str) -> None:
    """An array's shape, data type and zigzag flag are those the group's metadata implies:
    a wrong one would decode to wrong voxels, or to a cropped volume, without any error."""
    shape = meta.plan.approx_shape(meta.levels) if key is None else meta.plan.subband_shapes(level)[key]
    if info.shape != tuple(shape):
        raise FormatError(f"{where}: field shape {list(info.shape)} differs from the group's {list(shape)}")
    stored = meta.stored_dtype(key)
    if info.dtype.newbyteorder("=") != stored.newbyteorder("="):
        raise FormatError(f"{where}: field data_type {info.dtype} differs from the group's {stored}")
    if info.dtype.byteorder == ">":  # haarvol writes little-endian (docs/FORMAT.md); also catches endian: null
        raise FormatError(f"{where}: field codecs: the bytes codec must be little-endian")
    zigzag = stored != (meta.approx_dtype if key is None else meta.detail_dtype)
    if info.zigzag != zigzag:
        raise FormatError(f"{where}: field attributes.zigzag {info.zigzag} differs from the group's {zigzag}")


def decode_stored_chunk(raw: bytes, info: ArrayMeta, where: str) -> NDArray[Any]:
    """The whole chunk (padding included) that the stored bytes ``raw`` of the array of
    ``info`` hold, its crc32c verified; a :class:`FormatError` naming ``where`` for a
    corrupt chunk. The check :func:`read_chunk` gives the byte store, which fetches
    again when it fails."""
    if len(raw) < 4:
        raise FormatError(f"{where}: chunk of {len(raw)} bytes is too short to hold its checksum")
    body, stored = raw[:-4], int.from_bytes(raw[-4:], "little")
    computed = crc32c(body)
    if computed != stored:
        raise FormatError(f"{where}: corrupt chunk: stored crc32c {stored:#010x}, computed {computed:#010x}")
    return info.codec.decode_chunk(body, info.chunks, info.dtype, where)


def read_chunk(store: ByteStore, key: str, info: ArrayMeta) -> tuple[bytes, NDArray[Any]] | None:
    """The stored bytes and the decoded values (:func:`decode_stored_chunk`) of the chunk
    ``key`` of an array, fetched again while they fail to verify; None if the store has no
    such chunk."""
    return store.get_checked(key, lambda raw: decode_stored_chunk(raw, info, f"{store.url}/{key}"))


def require_chunk(store: ByteStore, key: str, info: ArrayMeta) -> tuple[bytes, NDArray[Any]]:
    """:func:`read_chunk` where a missing chunk is damage (in a reader; ``verify`` counts them)."""
    found = read_chunk(store, key, info)
    if found is None:
        raise FormatError(f"{store.url}/{key}: chunk missing (the store is damaged or incomplete)")
    return found

"""Reading a store: its metadata documents, parsed and checked, and its chunks, each
fetched, its crc32c verified and decoded by the codec its array's ``zarr.json`` names
(:func:`read_chunk`, the one way every reader of chunks goes), through an LRU cache
(:class:`ChunkReader`)."""

from __future__ import annotations

import functools
import itertools
import json
import os
import threading
from collections import OrderedDict, deque
from collections.abc import Generator, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import unzigzag_in_place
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


def default_threads() -> int:
    """The CPU cores this process may run on: the default number of decoding threads."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


@functools.cache
def worker_pool(threads: int) -> ThreadPoolExecutor:
    """One process-wide pool per thread count, for chunk decoding and inverse cycles (leaf
    tasks that never wait on the pool, so readers in many threads share it safely)."""
    return ThreadPoolExecutor(threads, thread_name_prefix="haarvol")


ChunkId = tuple[int, str | None, tuple[int, ...]]  # (level, subband or None for the approximation, chunk index)


class ChunkReader:
    """Decoded chunks of a store's arrays, through an LRU cache bounded in bytes.

    ``threads`` (default: the cores) decode chunks of a local store in parallel (Blosc,
    zstd, the range coder and the crc32c release the GIL); a remote store is fetched one
    chunk at a time. Either way the chunks, the statistics and the cache see the chunks in
    the order they were asked for, so results do not depend on ``threads``."""

    def __init__(self, store: ByteStore, meta: StoreMeta, *, cache_bytes: int = 256 << 20,
                 threads: int | None = None) -> None:
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise InvalidInputError(f"threads must be a positive integer, got {threads!r}")
        self.store = store
        self.meta = meta
        self.cache_bytes = cache_bytes
        self.threads = default_threads() if threads is None else threads
        self.stats = FetchStats()
        self._cache: OrderedDict[tuple[str, tuple[int, ...]], NDArray[Any]] = OrderedDict()
        self._cached = 0
        self.peak_cached = 0  # the most bytes held after an insertion: <= max(cache_bytes, one chunk)
        self._lock = threading.Lock()
        self._arrays: dict[str, ArrayMeta] = {}

    @property
    def fetch_threads(self) -> int:
        """Threads fetching and decoding at once: ``threads`` locally, 1 from a remote store."""
        return self.threads if self.store.local else 1

    def array_meta(self, path: str) -> ArrayMeta:
        """The metadata of the array ``path``, checked against the group's; fetched once."""
        with self._lock:
            known = self._arrays.get(path)
        if known is not None:
            return known
        where = f"{self.store.url}/{path}/zarr.json"
        info = read_array_meta(self.store, path)
        level, key = _level_key(path)
        if info.chunks != tuple(self.meta.chunk_shape(level, key)):
            raise FormatError(f"{where}: field chunk_shape {list(info.chunks)} differs from the group's "
                              f"chunks {list(self.meta.chunk_shape(level, key))}")
        _check_array_against_group(self.meta, level, key, info, where)
        with self._lock:
            self._arrays[path] = info
        return info

    def chunk(self, level: int, key: str | None, index: tuple[int, ...]) -> NDArray[Any]:
        """The decoded chunk ``index`` of an array, cropped to the array's bounds (read-only:
        the cache shares it)."""
        return self._take(self._find(level, key, index))

    def chunks(self, wanted: Sequence[ChunkId]) -> Iterator[NDArray[Any]]:
        """:meth:`chunk` of each of ``wanted``, in order, with up to :attr:`fetch_threads`
        chunks fetched and decoded ahead by the worker pool; closing the iterator early
        cancels what has not started and waits for what has."""
        threads = self.fetch_threads
        if threads == 1 or len(wanted) < 2:
            for level, key, index in wanted:
                yield self.chunk(level, key, index)
            return
        pool = worker_pool(threads)
        ahead: deque[Future[_Found]] = deque()
        queue = iter(wanted)
        try:
            while True:
                while len(ahead) < threads:
                    item = next(queue, None)
                    if item is None:
                        break
                    ahead.append(pool.submit(self._find, *item))
                if not ahead:
                    return
                yield self._take(ahead.popleft().result())
        finally:  # what already runs finishes here: no decoding outlives the iterator
            for future in ahead:
                future.cancel()
            wait(ahead)

    def _find(self, level: int, key: str | None, index: tuple[int, ...]) -> _Found:
        """The chunk from the cache, or fetched and decoded (thread-safe; counts nothing)."""
        path = array_path(level, key)
        cache_key = (path, index)
        with self._lock:
            hit = self._cache.get(cache_key)
            if hit is not None:
                self._cache.move_to_end(cache_key)
                return _Found(cache_key, hit, None, 0)
        info = self.array_meta(path)
        chunk_shape, shape = info.chunks, info.shape
        if len(index) != len(shape) or any(not 0 <= i < -(-n // c) for i, n, c in zip(index, shape, chunk_shape)):
            raise InvalidInputError(f"{path}: chunk {index} is outside the chunk grid")
        key_name = f"{path}/c/" + "/".join(str(i) for i in index)
        raw, decoded = require_chunk(self.store, key_name, info)
        crop = tuple(slice(0, min(c, n - i * c)) for i, n, c in zip(index, shape, chunk_shape))
        data = decoded if decoded.shape == tuple(s.stop for s in crop) else decoded[crop].copy()  # an edge chunk
        if info.zigzag:
            data = unzigzag_in_place(data if data.flags.writeable else data.copy(), self.meta.detail_dtype)
        data.flags.writeable = False
        return _Found(cache_key, data, key_name, len(raw))

    def _take(self, found: _Found) -> NDArray[Any]:
        """Count a found chunk and cache a fetched one, in the order the chunks were asked for."""
        data = found.data
        with self._lock:
            if found.key_name is None:
                self.stats.cache_hits += 1
                return data
            self.stats.chunks_read += 1
            self.stats.bytes_fetched += found.raw_bytes
            self.stats.keys.append(found.key_name)
            previous = self._cache.pop(found.cache_key, None)  # another thread fetched it meanwhile
            self._cached += data.nbytes - (0 if previous is None else previous.nbytes)
            self._cache[found.cache_key] = data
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
        indices = self.chunk_indices(level, key, lo, hi)
        for index, data in zip(indices, self.chunks([(level, key, index) for index in indices])):
            dst, src = chunk_overlap(lo, hi, index, chunk_shape, data.shape)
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


@dataclass(frozen=True)
class _Found:
    """A chunk :meth:`ChunkReader._find` found: ``key_name`` None for a cache hit."""

    cache_key: tuple[str, tuple[int, ...]]
    data: NDArray[Any]
    key_name: str | None
    raw_bytes: int


def chunk_overlap(lo: Sequence[int], hi: Sequence[int], index: Sequence[int], chunk_shape: Sequence[int],
                  shape: Sequence[int]) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """Where chunk ``index`` (of ``chunk_shape``, cropped to ``shape``) meets the box
    ``[lo, hi)``: the slices of the box and of the chunk."""
    start = [i * c for i, c in zip(index, chunk_shape)]
    src = tuple(slice(max(l, s) - s, min(h, s + n) - s) for l, h, s, n in zip(lo, hi, start, shape))
    dst = tuple(slice(max(l, s) - l, min(h, s + n) - l) for l, h, s, n in zip(lo, hi, start, shape))
    return dst, src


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

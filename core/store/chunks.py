"""Reading a store: its metadata documents, parsed and checked, and its chunks, each
fetched, its crc32c verified and decoded by the codec its array's ``zarr.json`` names
(:func:`read_chunk`), through an LRU cache (:class:`ChunkReader`, the one way every reader
of a store's chunks goes). In a sealed store the reader also checks each array's
``zarr.json`` against the root's hash and each chunk against its manifest before decoding
it (:mod:`haarvol.store.manifest`); a chunk that fails makes it read the root again, to
tell a store replaced while reading from a damaged one."""

from __future__ import annotations

import functools
import itertools
import json
import os
import threading
from collections import OrderedDict, deque
from collections.abc import Generator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import unzigzag_in_place
from haarvol.errors import FormatError, HaarvolError, InvalidInputError
from haarvol.store.bytes import ByteStore
from haarvol.store.checksum import crc32c
from haarvol.store.manifest import ENTRY, EXCEPTIONS_PATH, Manifest, chunk_key, document_hash
from haarvol.store.meta import ArrayMeta, StoreMeta, array_path

MAX_METADATA_BYTES = 1 << 20  # a store's zarr.json documents are a few kB
REMOTE_WINDOW = 2  # chunks asked for ahead from a remote store, per fetch thread (docs/BENCHMARKS.md section 11)


def parse_json(raw: bytes, where: str, limit: int = MAX_METADATA_BYTES) -> Any:
    """A metadata document; FormatError for anything that is not modest (at most ``limit``
    bytes), valid JSON (a FormatError makes a remote fetch retry, in case the body was
    damaged in transit)."""
    if len(raw) > limit:
        raise FormatError(f"{where}: {len(raw)} bytes, more than the {limit} a metadata document may hold")
    try:
        return json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FormatError(f"{where}: not valid JSON: {exc}") from None
    except (ValueError, RecursionError) as exc:  # an integer of over 4300 digits; nesting too deep
        raise FormatError(f"{where}: not valid JSON: {type(exc).__name__}: {exc}") from None


def read_array_document(store: ByteStore, path: str, limit: int = MAX_METADATA_BYTES) -> tuple[bytes, Any]:
    """The array ``path``'s ``zarr.json``: its bytes and the parsed document; a FormatError
    naming the file if it is missing or not modest, valid JSON."""
    where = f"{store.url}/{path}/zarr.json"
    found = store.get_checked(f"{path}/zarr.json", lambda raw: parse_json(raw, where, limit))
    if found is None:
        raise FormatError(f"{where}: missing (the array {path} is not in the store)")
    return found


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


@functools.cache
def fetch_pool(threads: int) -> ThreadPoolExecutor:
    """One process-wide pool per thread count for fetching a remote store's chunks (and
    decoding them): apart from :func:`worker_pool`, so that an inverse cycle's slab never
    queues behind fetches running ahead."""
    return ThreadPoolExecutor(threads, thread_name_prefix="haarvol-fetch")


ChunkId = tuple[int, str | None, tuple[int, ...]]  # (level, subband or None for the approximation, chunk index)


@dataclass(frozen=True)
class _Array:
    """An array's checked metadata and, in a sealed store, its manifest or why the
    ``zarr.json`` does not match the root (raised at the first chunk, so that a malformed
    field is named by its own check first)."""

    info: ArrayMeta
    manifest: Manifest | None
    refusal: FormatError | None = None


class ChunkReader:
    """Decoded chunks of a store's arrays, through an LRU cache bounded in bytes.

    ``threads`` (default: the cores) decode chunks of a local store in parallel (Blosc,
    zstd, the range coder and the crc32c release the GIL); an HTTP store is fetched (and
    decoded) by as many threads as it has connections, another remote store one chunk at
    a time (:attr:`fetch_threads`). Either way the chunks, the statistics and the cache see
    the chunks in the order they were asked for, so results do not depend on either."""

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
        self._arrays: dict[str, _Array] = {}
        self._array_locks: dict[str, threading.Lock] = {}  # one fetch of a zarr.json, however many threads ask
        # fetching is I/O: a remote store gets as many threads as it takes requests at once
        concurrency = store.concurrency
        self.fetch_threads = self.threads if concurrency is None else concurrency
        """Chunks fetched and decoded at once, ahead of the one asked for: ``threads`` locally,
        an HTTP store's connections, 1 from another remote store; 1 fetches one at a time."""

    def array_meta(self, path: str) -> ArrayMeta:
        """The metadata of the array ``path``, checked against the group's; fetched once."""
        return self._array(path).info

    def manifest(self, path: str) -> Manifest | None:
        """The manifest of the array ``path`` in a sealed store, its ``zarr.json`` checked
        against the root's hash; None in a store written before manifests."""
        array = self._array(path)
        if array.refusal is not None:
            raise self._replaced_or(array.refusal)
        return array.manifest

    def _array(self, path: str) -> _Array:
        with self._lock:
            known = self._arrays.get(path)
            fetching = self._array_locks.setdefault(path, threading.Lock())
        if known is not None:
            return known
        with fetching:
            with self._lock:
                known = self._arrays.get(path)
            if known is not None:  # another thread fetched it meanwhile
                return known
            try:
                found = self._fetch_array(path)
            except FormatError as exc:
                raise self._replaced_or(exc) from None
            with self._lock:
                self._arrays[path] = found
        return found

    def _fetch_array(self, path: str) -> _Array:
        where = f"{self.store.url}/{path}/zarr.json"
        raw, document = read_array_document(self.store, path, self._document_limit(path))
        info = ArrayMeta.from_document(document, where)
        if path != EXCEPTIONS_PATH:  # whose shape the reader of the exceptions checks
            level, key = _level_key(path)
            if info.chunks != tuple(self.meta.chunk_shape(level, key)):
                raise FormatError(f"{where}: field chunk_shape {list(info.chunks)} differs from the group's "
                                  f"chunks {list(self.meta.chunk_shape(level, key))}")
            _check_array_against_group(self.meta, level, key, info, where)
        generation = self.meta.generation
        if generation is None:
            return _Array(info, None)
        expected, computed = self.meta.manifest_hash(path), document_hash(raw)
        if computed != expected:
            return _Array(info, None, FormatError(f"{where}: hash {computed}, the root of generation {generation} "
                                                  f"records {expected}: changed, replaced or from another store"))
        return _Array(info, Manifest.from_document(document, info, path, generation, where))

    def _document_limit(self, path: str) -> int:
        """The most bytes the array ``path``'s ``zarr.json`` may hold: a metadata document's
        and its manifest's (base64, for the chunks the group's metadata implies)."""
        if path == EXCEPTIONS_PATH:
            chunks = 0 if self.meta.quantizer is None else self.meta.quantizer.exceptions  # at most one per chunk
        else:
            level, key = _level_key(path)
            shape = self.meta.plan.approx_shape(level) if key is None else self.meta.plan.subband_shapes(level)[key]
            chunks = 1
            for n, c in zip(shape, self.meta.chunk_shape(level, key)):
                chunks *= -(-n // c)
        return MAX_METADATA_BYTES + 2 * ENTRY.itemsize * chunks

    def read_chunk(self, path: str, index: tuple[int, ...]) -> tuple[bytes, NDArray[Any]] | None:
        """The stored bytes and whole decoded chunk ``index`` of the array ``path``, checked
        against its manifest in a sealed store, then its crc32c, then decoded; None if the
        store has no such chunk."""
        info, manifest = self.array_meta(path), self.manifest(path)
        key_name = chunk_key(path, index)
        where = f"{self.store.url}/{key_name}"

        def check(raw: bytes) -> NDArray[Any]:
            # damage first (torn or flipped bytes), then identity (intact bytes at the wrong key), then decoding
            body = checked_body(raw, where)
            if manifest is not None:
                manifest.check(index, raw, where)
            return info.codec.decode_chunk(body, info.chunks, info.dtype, where)

        try:
            return self.store.get_checked(key_name, check)
        except FormatError as exc:
            raise self._replaced_or(exc) from None

    def require_chunk(self, path: str, index: tuple[int, ...]) -> tuple[bytes, NDArray[Any]]:
        """:meth:`read_chunk` where a missing chunk is damage (in a reader; ``verify`` counts them)."""
        found = self.read_chunk(path, index)
        if found is None:
            error = FormatError(f"{self.store.url}/{chunk_key(path, index)}: chunk missing (the store is damaged "
                                "or incomplete)")
            raise self._replaced_or(error)
        return found

    def _replaced_or(self, error: FormatError) -> FormatError:
        """``error``, or, if the root now names another generation than the one opened, the
        error that the store was replaced while reading."""
        opened = self.meta.generation
        if opened is None:
            return error
        try:
            now: str | None = read_group_meta(self.store).generation
        except HaarvolError as exc:  # the new store's root is being written, or the store is gone
            now, why = None, f"no sealed root now: {exc}"
        else:
            why = f"generation {now} now" if now is not None else "an unsealed store now (an encode is running)"
        if now == opened:
            return error
        return FormatError(f"{self.store.url}: the store was replaced while reading (generation {opened} opened, "
                           f"{why}); open it again. First failure: {error}")

    def chunk(self, level: int, key: str | None, index: tuple[int, ...]) -> NDArray[Any]:
        """The decoded chunk ``index`` of an array, cropped to the array's bounds (read-only:
        the cache shares it)."""
        return self._take(self._find(level, key, index))

    def chunks(self, wanted: Sequence[ChunkId]) -> Generator[NDArray[Any], None, None]:
        """:meth:`chunk` of each of ``wanted``, in order, with up to :attr:`fetch_threads`
        chunks fetched and decoded at once by a worker pool, as many again queued behind
        them from a remote store; closing the iterator early cancels what has not started
        and waits for what has."""
        threads = self.fetch_threads
        if threads == 1 or len(wanted) < 2:
            for level, key, index in wanted:
                yield self.chunk(level, key, index)
            return
        pool = worker_pool(threads) if self.store.local else fetch_pool(threads)
        # remote: twice as many asked for as fetched at once, so that the link stays busy
        # while the caller works on the chunks it took (each fetched chunk waits decoded)
        window = threads if self.store.local else REMOTE_WINDOW * threads
        ahead: deque[Future[_Found]] = deque()
        queue = iter(wanted)
        try:
            while True:
                while len(ahead) < window:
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
        key_name = chunk_key(path, index)
        raw, decoded = self.require_chunk(path, index)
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
    return info.codec.decode_chunk(checked_body(raw, where), info.chunks, info.dtype, where)


def checked_body(raw: bytes, where: str) -> bytes:
    """The body of the stored chunk ``raw``, its crc32c trailer verified; a
    :class:`FormatError` naming ``where`` for a corrupt chunk."""
    if len(raw) < 4:
        raise FormatError(f"{where}: chunk of {len(raw)} bytes is too short to hold its checksum")
    body, stored = raw[:-4], int.from_bytes(raw[-4:], "little")
    computed = crc32c(body)
    if computed != stored:
        raise FormatError(f"{where}: corrupt chunk: stored crc32c {stored:#010x}, computed {computed:#010x}")
    return body


def read_chunk(store: ByteStore, key: str, info: ArrayMeta) -> tuple[bytes, NDArray[Any]] | None:
    """The stored bytes and the decoded values (:func:`decode_stored_chunk`) of the chunk
    ``key`` of an array, fetched again while they fail to verify; None if the store has no
    such chunk."""
    return store.get_checked(key, lambda raw: decode_stored_chunk(raw, info, f"{store.url}/{key}"))

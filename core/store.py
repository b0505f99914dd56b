"""The multiresolution store: a Zarr v3 group of Haar levels (``docs/FORMAT.md``).

Writing goes through zarr-python; reading goes through :class:`ChunkReader`, which
fetches each chunk's bytes itself (from a folder or any fsspec URL), verifies the
chunk's crc32c and decodes it, so that a missing or corrupt chunk is an error naming
the chunk, never a chunk of fill values, and every chunk fetched is counted.
"""

from __future__ import annotations

import http.client
import itertools
import json
import math
import random
import threading
import time
import urllib.parse
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TypeVar

import numpy as np

from .coefcodec import CODEC_NAME, CoefCodec, decode_chunk
from .errors import FormatError, InvalidInputError, MissingDependencyError, NetworkError
from .plan import Plan, plan
from .quantize import Quantizer

__all__ = ["FORMAT_VERSION", "StoreCodec", "CoefCodec", "codec_from_dict", "LevelInfo", "StoreMeta", "ChunkReader",
           "array_path", "zigzag", "unzigzag", "ByteStore", "open_byte_store"]

FORMAT_VERSION = 1
ATTRIBUTE = "haarvol"
T = TypeVar("T")


def array_path(level: int, key: str | None) -> str:
    """Name of the approximation (``key=None``) or of a detail subband inside the group."""
    return "approx" if key is None else f"levels/{level}/{key}"


def zigzag(detail: np.ndarray) -> np.ndarray:
    """Signed detail coefficients -> unsigned of the same width (0, -1, 1, -2 -> 0, 1, 2, 3)."""
    bits = detail.dtype.itemsize * 8
    return ((detail << 1) ^ (detail >> (bits - 1))).view(f"u{detail.dtype.itemsize}")


def unzigzag(stored: np.ndarray, detail_dtype: np.dtype) -> np.ndarray:
    """The inverse of :func:`zigzag`."""
    signed = stored.view(detail_dtype)
    return ((stored >> 1).view(detail_dtype)) ^ -(signed & 1)


def refuse_unknown_parameters(data: dict[str, Any], known: Sequence[str]) -> None:
    """A codec parameter this haarvol does not know may change the bit stream (as
    ``predict`` did): refuse the store rather than read it wrong."""
    unknown = sorted(set(data) - {"name", *known})
    if unknown:
        raise FormatError(f"codec {data!r}: field(s) {', '.join(unknown)} unknown to this haarvol (it knows "
                          f"{', '.join(known)}); the store was written by a newer version: upgrade haarvol")


@dataclass(frozen=True)
class StoreCodec:
    """How chunks are compressed: Blosc (zstd, byte shuffle) then a crc32c checksum.

    Chosen by measurement on the Colin27 MRI (now ``docs/BENCHMARKS.md``, section 1): with the
    zigzag map of detail coefficients, Blosc-zstd with byte shuffle made the whole
    store 17% smaller than the same codec on the raw volume; plain zstd, bit shuffle
    and lz4 did worse.
    """

    cname: str = "zstd"
    clevel: int = 5
    shuffle: str = "shuffle"
    zigzag: bool = True

    def __post_init__(self) -> None:
        if self.cname not in ("zstd", "lz4", "lz4hc", "blosclz", "zlib"):
            raise InvalidInputError(f"codec cname {self.cname!r} is not a Blosc compressor")
        if not 0 <= self.clevel <= 9:
            raise InvalidInputError(f"codec clevel {self.clevel} is outside 0..9")
        if self.shuffle not in ("noshuffle", "shuffle", "bitshuffle"):
            raise InvalidInputError(f"codec shuffle {self.shuffle!r} is not noshuffle, shuffle or bitshuffle")

    def to_dict(self) -> dict[str, Any]:
        return {"name": "blosc+crc32c", **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StoreCodec:
        if not isinstance(data, dict) or data.get("name") != "blosc+crc32c":
            raise FormatError(f"codec {data!r}: expected name 'blosc+crc32c'")
        known = ("cname", "clevel", "shuffle", "zigzag")
        refuse_unknown_parameters(data, known)
        fields = {k: data[k] for k in known if k in data}
        try:
            return cls(**fields)
        except (TypeError, InvalidInputError) as exc:
            raise FormatError(f"codec {data!r}: {exc}") from None

    def zarr_compressors(self, itemsize: int) -> list[Any]:
        from zarr.codecs import BloscCodec, Crc32cCodec

        return [BloscCodec(cname=self.cname, clevel=self.clevel, shuffle=self.shuffle, typesize=itemsize),
                Crc32cCodec()]

    def zarr_serializer(self) -> Any:
        return "auto"  # zarr's bytes codec, little-endian


def codec_from_dict(data: Any) -> StoreCodec | CoefCodec:
    """The codec a store's metadata names: ``blosc+crc32c`` (every store before
    ``haarvol-coef`` existed) or ``haarvol-coef``."""
    name = data.get("name") if isinstance(data, dict) else None
    if name == CODEC_NAME:
        return CoefCodec.from_dict(data)
    if name == "blosc+crc32c":
        return StoreCodec.from_dict(data)
    raise FormatError(f"codec {data!r}: expected name 'blosc+crc32c' or {CODEC_NAME!r}")


@dataclass(frozen=True)
class LevelInfo:
    """A level's stored bytes and its error against the full-resolution data."""

    level: int
    shape: tuple[int, ...]
    stored_bytes: int
    max_abs: float
    rmse: float
    psnr: float

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["shape"] = list(self.shape)
        # JSON has no infinities: "inf" (an exact level) and "-inf" (a constant reference
        # with a non-zero error) are written as strings
        out["psnr"] = ("inf" if self.psnr > 0 else "-inf") if math.isinf(self.psnr) else self.psnr
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LevelInfo:
        psnr = data["psnr"]
        if psnr is None:  # written by the first encoders of format 1 for an exact level
            psnr = "inf"
        if isinstance(psnr, str) and psnr not in ("inf", "-inf"):
            raise ValueError(f"psnr {psnr!r} is neither a number nor 'inf' / '-inf'")
        return cls(int(data["level"]), tuple(int(n) for n in data["shape"]), int(data["stored_bytes"]),
                   float(data["max_abs"]), float(data["rmse"]), float(psnr))


@dataclass(frozen=True)
class StoreMeta:
    """Everything the ``haarvol`` attribute of a store's root group says."""

    shape: tuple[int, ...]
    dtype: np.dtype
    channels: int
    spacing: tuple[float, float, float]
    levels: int
    mode: str
    approx_dtype: np.dtype
    detail_dtype: np.dtype
    codec: StoreCodec | CoefCodec
    brick: int
    chunks: tuple[tuple[int, ...], ...]  # chunk shape of level k's subbands at [k - 1]; approx last
    level_info: tuple[LevelInfo, ...] = ()  # coarsest first
    complete: bool = False
    source: str = ""
    format_version: int = FORMAT_VERSION
    quantizer: Quantizer | None = None  # error-bounded lossy store: the coefficients code its indices

    @property
    def plan(self) -> Plan:
        coded = self.dtype if self.quantizer is None else self.quantizer.index_dtype
        return plan(self.shape, self.levels, coded, mode=self.mode,  # type: ignore[arg-type]
                    channel_axis=-1 if self.channels > 1 else None)

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        return tuple(self.shape[:3])  # type: ignore[return-value]

    def stored_dtype(self, key: str | None) -> np.dtype:
        if key is None or not self.codec.zigzag or self.mode != "lossless":
            return self.approx_dtype if key is None else self.detail_dtype
        return np.dtype(f"u{self.detail_dtype.itemsize}")

    def chunk_shape(self, level: int, key: str | None) -> tuple[int, ...]:
        return self.chunks[-1] if key is None else self.chunks[level - 1]

    def to_attrs(self) -> dict[str, Any]:
        lossy = {} if self.quantizer is None else {"quantizer": self.quantizer.to_dict()}
        return {
            "format_version": self.format_version,
            "source": self.source,
            "shape": list(self.shape),
            "dtype": self.dtype.str,
            "channels": self.channels,
            "spacing": list(self.spacing),
            "levels": self.levels,
            "mode": self.mode,
            "approx_dtype": self.approx_dtype.str,
            "detail_dtype": self.detail_dtype.str,
            "codec": self.codec.to_dict(),
            "brick": self.brick,
            "chunks": [list(c) for c in self.chunks],
            "level_info": [i.to_dict() for i in self.level_info],
            "complete": self.complete,
            **lossy,
        }

    @classmethod
    def from_attrs(cls, attrs: Any, where: str) -> StoreMeta:
        if not isinstance(attrs, dict) or ATTRIBUTE not in attrs:
            raise FormatError(f"{where}: not a haarvol store (no '{ATTRIBUTE}' attribute in zarr.json)")
        data = attrs[ATTRIBUTE]
        version = data.get("format_version") if isinstance(data, dict) else None
        if not isinstance(version, int):
            raise FormatError(f"{where}: field format_version: expected an integer, found {version!r}")
        if version > FORMAT_VERSION:
            raise FormatError(f"{where}: field format_version: store format {version} is newer than this "
                              f"haarvol reads ({FORMAT_VERSION}); upgrade haarvol")
        try:
            meta = cls(
                shape=_int_tuple(data["shape"], "shape"),
                dtype=_dtype(data["dtype"], "dtype"),
                channels=_int(data["channels"], "channels"),
                spacing=_float_tuple(data["spacing"], "spacing"),  # type: ignore[arg-type]
                levels=_int(data["levels"], "levels"),
                mode=str(data["mode"]),
                approx_dtype=_dtype(data["approx_dtype"], "approx_dtype"),
                detail_dtype=_dtype(data["detail_dtype"], "detail_dtype"),
                codec=codec_from_dict(data["codec"]),
                brick=_int(data["brick"], "brick"),
                chunks=tuple(_int_tuple(c, "chunks") for c in data["chunks"]),
                level_info=_level_infos(data["level_info"]),
                complete=_bool(data["complete"], "complete"),
                source=str(data.get("source", "")),
                format_version=version,
                quantizer=Quantizer.from_dict(data["quantizer"]) if "quantizer" in data else None,
            )
        except KeyError as exc:
            raise FormatError(f"{where}: field {exc.args[0]} is missing") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, FormatError):
                raise FormatError(f"{where}: {exc}") from None
            raise FormatError(f"{where}: malformed haarvol attributes: {exc}") from None
        meta._validate(where)
        return meta

    def _validate(self, where: str) -> None:
        if len(self.shape) not in (3, 4) or any(n <= 0 for n in self.shape):
            raise FormatError(f"{where}: field shape: expected 3 or 4 positive lengths, found {list(self.shape)}")
        if (self.shape[3] if len(self.shape) == 4 else 1) != self.channels:
            raise FormatError(f"{where}: field channels: {self.channels} does not match shape {list(self.shape)}")
        if len(self.spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in self.spacing):
            raise FormatError(f"{where}: field spacing: expected three positive numbers, found {self.spacing}")
        q = self.quantizer
        if q is not None and (q.source_dtype != self.dtype.newbyteorder("=") or self.mode != "lossless"):
            raise FormatError(f"{where}: field quantizer: source dtype {q.source_dtype} in {self.mode} mode; "
                              f"expected the store's dtype {self.dtype} in lossless mode")
        try:
            p = self.plan
        except (InvalidInputError, ValueError) as exc:
            raise FormatError(f"{where}: fields shape/dtype/levels/mode are inconsistent: {exc}") from None
        if (p.approx_dtype, p.detail_dtype) != (self.approx_dtype, self.detail_dtype):
            raise FormatError(
                f"{where}: fields approx_dtype/detail_dtype: expected {p.approx_dtype}/{p.detail_dtype} for "
                f"{self.dtype} in {self.mode} mode, found {self.approx_dtype}/{self.detail_dtype}"
            )
        if len(self.chunks) != self.levels + 1 or any(len(c) != len(self.shape) or min(c) < 1 for c in self.chunks):
            raise FormatError(f"{where}: field chunks: expected {self.levels + 1} chunk shapes of "
                              f"{len(self.shape)} positive lengths, found {[list(c) for c in self.chunks]}")
        if self.complete and [i.level for i in self.level_info] != list(range(self.levels, -1, -1)):
            raise FormatError(f"{where}: field level_info: expected levels {self.levels}..0, "
                              f"found {[i.level for i in self.level_info]}")


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise FormatError(f"field {name}: expected true or false, found {value!r}")
    return value


def _float_tuple(value: Any, name: str) -> tuple[float, ...]:
    if not isinstance(value, list) or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise FormatError(f"field {name}: expected a list of numbers, found {value!r}")
    return tuple(float(v) for v in value)


def _level_infos(value: Any) -> tuple[LevelInfo, ...]:
    if not isinstance(value, list):
        raise FormatError(f"field level_info: expected a list, found {value!r}")
    infos = []
    for i, entry in enumerate(value):
        try:
            infos.append(LevelInfo.from_dict(entry))
        except KeyError as exc:
            raise FormatError(f"field level_info: entry {i} has no {exc.args[0]!r}") from None
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: int(Infinity)
            raise FormatError(f"field level_info: entry {i} is malformed: {exc}") from None
    return tuple(infos)


def _int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise FormatError(f"field {name}: expected a non-negative integer, found {value!r}")
    return value


def _int_tuple(value: Any, name: str) -> tuple[int, ...]:
    if not isinstance(value, list):
        raise FormatError(f"field {name}: expected a list of integers, found {value!r}")
    return tuple(_int(v, name) for v in value)


def _dtype(value: Any, name: str) -> np.dtype:
    if not isinstance(value, str):  # np.dtype(None) would be float64
        raise FormatError(f"field {name}: {value!r} is not a dtype string")
    try:
        dt = np.dtype(value)
    except TypeError:
        raise FormatError(f"field {name}: {value!r} is not a dtype") from None
    if dt.kind not in "iuf":
        raise FormatError(f"field {name}: {dt} is not an integer or float dtype")
    return dt


# --- reading bytes ----------------------------------------------------------------------


class ByteStore:
    """Read-only key -> bytes over a folder or a URL; ``None`` for a missing key.

    ``http(s)://`` is fetched with :mod:`http.client` (a connect and read ``timeout`` in
    seconds, a whole-body deadline of ``4 * timeout``, the body checked against its
    Content-Length); other URLs go through fsspec. A remote fetch that fails
    transiently (connection error, timeout, 5xx, short body, or a body that fails its
    check in :meth:`get_checked`) is retried up to ``retries`` times with exponential
    backoff from ``backoff`` seconds, capped at 2 s, with full jitter; then it is a
    :class:`NetworkError` naming the URL, the attempts and the last cause. A 404 is a
    missing key at once; other 4xx are errors at once.
    """

    def __init__(self, url: str, *, retries: int = 3, timeout: float = 10.0, backoff: float = 0.05) -> None:
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise InvalidInputError(f"retries must be a non-negative integer, got {retries!r}")
        if not (isinstance(timeout, (int, float)) and 0 < timeout < math.inf):
            raise InvalidInputError(f"timeout must be a positive number of seconds, got {timeout!r}")
        if not (isinstance(backoff, (int, float)) and 0 <= backoff < math.inf):
            raise InvalidInputError(f"backoff must be a non-negative number of seconds, got {backoff!r}")
        self.url = url.rstrip("/")
        self.retries, self.timeout, self.backoff = retries, float(timeout), float(backoff)
        self.retried = 0  # fetches repeated after a transient failure (figures for the tests and docs)
        self._count_lock = threading.Lock()
        self._rng = random.Random()
        self._fs = None
        self._root: Path | None = None
        self._http: urllib.parse.SplitResult | None = None
        if url.startswith(("http://", "https://")):
            self._http = urllib.parse.urlsplit(self.url)
            if not self._http.hostname:
                raise InvalidInputError(f"{url}: no host in the URL")
        elif "://" in url and not url.startswith("file://"):
            try:
                import fsspec
            except ImportError:
                raise MissingDependencyError(f"{url}: remote stores need fsspec; pip install haarvol[io]") from None
            self._fs, self._fs_root = fsspec.core.url_to_fs(self.url)
        else:
            self._root = Path(url.removeprefix("file://"))

    def get(self, key: str) -> bytes | None:
        """The bytes of ``key``, or ``None`` if the store has no such key."""
        found = self.get_checked(key, lambda raw: None)
        return None if found is None else found[0]

    def get_checked(self, key: str, check: Callable[[bytes], T]) -> tuple[bytes, T] | None:
        """``(raw, check(raw))`` for ``key``, or ``None`` if missing. A remote body that
        ``check`` rejects with a :class:`FormatError` (a chunk damaged in transit) is
        fetched again within the retry budget before the error is raised."""
        if self._root is not None:
            try:
                raw = (self._root / key).read_bytes()
            except FileNotFoundError:
                return None
            except OSError as exc:
                raise FormatError(f"{self.url}/{key}: cannot read ({exc.strerror})") from exc
            return raw, check(raw)
        where = f"{self.url}/{key}"
        last: BaseException | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self._pause(attempt)
            try:
                raw = self._fetch(key)
            except _Transient as exc:
                last = exc.__cause__ or exc
                continue
            if raw is None:
                return None
            try:
                return raw, check(raw)
            except FormatError as exc:
                last = exc
        if isinstance(last, FormatError):  # the same damage on every fetch: the stored bytes are bad
            raise FormatError(f"{last} (fetched {self.retries + 1} times)") from None
        raise NetworkError(f"{where}: cannot fetch after {self.retries + 1} attempts: "
                           f"{type(last).__name__}: {last}") from last

    def _pause(self, attempt: int) -> None:
        with self._count_lock:
            self.retried += 1
            delay = self._rng.uniform(0, min(2.0, self.backoff * 2 ** (attempt - 1)))
        time.sleep(delay)

    def _fetch(self, key: str) -> bytes | None:
        """One try; :class:`_Transient` for a failure worth retrying."""
        if self._http is not None:
            return self._fetch_http(key)
        try:
            return self._fs.cat_file(f"{self._fs_root}/{key}")
        except FileNotFoundError:
            return None
        except Exception as exc:  # aiohttp, botocore, socket errors: retried, then one clear error
            raise _Transient() from exc

    def _fetch_http(self, key: str) -> bytes | None:
        parts = self._http
        assert parts is not None
        path = urllib.parse.quote(f"{parts.path}/{key}")
        connection_type = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
        deadline = time.monotonic() + 4 * self.timeout  # a server trickling bytes must not hold a read forever
        try:
            connection = connection_type(parts.hostname, parts.port, timeout=self.timeout)
        except ValueError as exc:  # a bad port in the URL: not worth retrying
            raise NetworkError(f"{self.url}/{key}: {exc}") from None
        try:
            connection.request("GET", path, headers={"Accept-Encoding": "identity"})
            response = connection.getresponse()
            if response.status == 404:
                return None
            if response.status >= 500:
                raise _Transient() from NetworkError(f"HTTP {response.status} {response.reason}")
            if response.status != 200:
                raise _Refused(f"{self.url}/{key}: HTTP {response.status} {response.reason}")
            declared = response.getheader("Content-Length")
            body = bytearray()
            while True:
                if time.monotonic() > deadline:
                    raise _Transient() from TimeoutError(f"body not received within {4 * self.timeout:g} s")
                piece = response.read1(1 << 16)
                if not piece:
                    break
                body += piece
            if declared is not None and (not declared.strip().isdigit() or int(declared) != len(body)):
                raise _Transient() from NetworkError(f"body of {len(body)} bytes, Content-Length {declared!r}")
            return bytes(body)
        except _Refused as exc:  # a NetworkError, hence an OSError: not to be retried as one
            raise NetworkError(str(exc)) from None
        except (OSError, http.client.HTTPException) as exc:  # refused, reset, timed out, truncated, malformed
            raise _Transient() from exc
        finally:
            connection.close()

    def __repr__(self) -> str:
        return f"ByteStore({self.url!r})"


class _Transient(Exception):
    """One fetch failed in a way worth retrying; the cause is in ``__cause__``."""


class _Refused(Exception):
    """The server answered with an error that retrying will not change (403, 416, ...)."""


def open_byte_store(url: str | Path, *, retries: int = 3, timeout: float = 10.0) -> ByteStore:
    return ByteStore(str(url), retries=retries, timeout=timeout)


MAX_METADATA_BYTES = 1 << 20  # a store's zarr.json documents are a few kB


def _parse_json(raw: bytes, where: str) -> Any:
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


def read_array_meta(store: ByteStore, path: str) -> dict[str, Any]:
    """The parts of the array ``path``'s zarr.json the reader relies on, fetched, parsed
    and checked; a FormatError naming the file for anything else."""
    where = f"{store.url}/{path}/zarr.json"
    found = store.get_checked(f"{path}/zarr.json", lambda raw: _parse_json(raw, where))
    if found is None:
        raise FormatError(f"{where}: missing (the array {path} is not in the store)")
    try:
        return _check_array_meta(found[1], where)
    except (AttributeError, TypeError, ValueError, KeyError, IndexError, OverflowError) as exc:
        if isinstance(exc, FormatError):
            raise
        # a field of the wrong JSON type (null, a number for an object, Infinity for a length)
        raise FormatError(f"{where}: malformed array metadata: {type(exc).__name__}: {exc}") from None


def read_group_meta(store: ByteStore) -> StoreMeta:
    """Parse the root ``zarr.json``'s haarvol attributes; clear errors for bad metadata."""
    where = f"{store.url}/zarr.json"
    found = store.get_checked("zarr.json", lambda raw: _parse_json(raw, where))
    if found is None:
        raise FormatError(f"{where}: missing; not a zarr v3 store")
    document = found[1]
    if not isinstance(document, dict) or document.get("zarr_format") != 3 or document.get("node_type") != "group":
        raise FormatError(f"{where}: expected a zarr v3 group")
    return StoreMeta.from_attrs(document.get("attributes"), where)


# --- chunks --------------------------------------------------------------------------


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
        self._cache: OrderedDict[tuple[str, tuple[int, ...]], np.ndarray] = OrderedDict()
        self._cached = 0
        self.peak_cached = 0  # the most bytes held after an insertion: <= max(cache_bytes, one chunk)
        self._lock = threading.Lock()
        self._arrays: dict[str, dict[str, Any]] = {}

    def array_meta(self, path: str) -> dict[str, Any]:
        if path not in self._arrays:
            where = f"{self.store.url}/{path}/zarr.json"
            info = read_array_meta(self.store, path)
            level, key = _level_key(path)
            if tuple(info["chunks"]) != tuple(self.meta.chunk_shape(level, key)):
                raise FormatError(f"{where}: field chunk_shape {info['chunks']} differs from the group's "
                                  f"chunks {list(self.meta.chunk_shape(level, key))}")
            _check_array_against_group(self.meta, level, key, info, where)
            self._arrays[path] = info
        return self._arrays[path]

    def chunk(self, level: int, key: str | None, index: tuple[int, ...]) -> np.ndarray:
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
        chunk_shape, shape = info["chunks"], info["shape"]
        if len(index) != len(shape) or any(not 0 <= i < -(-n // c) for i, n, c in zip(index, shape, chunk_shape)):
            raise InvalidInputError(f"{path}: chunk {index} is outside the chunk grid")
        key_name = f"{path}/c/" + "/".join(str(i) for i in index)
        found = self.store.get_checked(key_name, lambda raw: _decode_chunk(raw, info, f"{self.store.url}/{key_name}"))
        if found is None:
            raise FormatError(f"{self.store.url}/{key_name}: chunk missing (the store is damaged or incomplete)")
        raw, decoded = found
        crop = tuple(slice(0, min(c, n - i * c)) for i, n, c in zip(index, shape, chunk_shape))
        data = decoded[crop]
        data = unzigzag(data, self.meta.detail_dtype) if info["zigzag"] else data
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
                       ) -> Iterator[None]:
        """Assemble the box ``[lo, hi)`` of an array chunk by chunk, yielding after each
        chunk; the generator's return value is the box (all axes, channels included)."""
        info = self.array_meta(array_path(level, key))
        chunk_shape = info["chunks"]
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

    def read_box(self, level: int, key: str | None, lo: Sequence[int], hi: Sequence[int]) -> np.ndarray:
        """The box ``[lo, hi)`` of an array, from its chunks."""
        steps = self.read_box_steps(level, key, lo, hi)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                return done.value


def _level_key(path: str) -> tuple[int, str | None]:
    """The inverse of :func:`array_path`."""
    if path == "approx":
        return 0, None
    _, level, key = path.split("/")
    return int(level), key


def _check_array_against_group(meta: StoreMeta, level: int, key: str | None, info: dict[str, Any], where: str
                               ) -> None:
    """An array's shape, data type and zigzag flag are those the group's metadata implies:
    a wrong one would decode to wrong voxels, or to a cropped volume, without any error."""
    shape = meta.plan.approx_shape(meta.levels) if key is None else meta.plan.subband_shapes(level)[key]
    if tuple(info["shape"]) != tuple(shape):
        raise FormatError(f"{where}: field shape {info['shape']} differs from the group's {list(shape)}")
    stored = meta.stored_dtype(key)
    if info["dtype"].newbyteorder("=") != stored.newbyteorder("="):
        raise FormatError(f"{where}: field data_type {info['dtype']} differs from the group's {stored}")
    if info["dtype"].byteorder == ">":  # haarvol writes little-endian (docs/FORMAT.md); also catches endian: null
        raise FormatError(f"{where}: field codecs: the bytes codec must be little-endian")
    zigzag = stored != (meta.approx_dtype if key is None else meta.detail_dtype)
    if info["zigzag"] != zigzag:
        raise FormatError(f"{where}: field attributes.zigzag {info['zigzag']} differs from the group's {zigzag}")


def _check_array_meta(document: Any, where: str) -> dict[str, Any]:
    """The parts of an array's zarr.json the reader relies on, checked."""
    try:
        if document["zarr_format"] != 3 or document["node_type"] != "array":
            raise FormatError(f"{where}: expected a zarr v3 array")
        shape = [int(n) for n in document["shape"]]
        dtype = np.dtype(document["data_type"])
        grid = document["chunk_grid"]
        chunks = [int(n) for n in grid["configuration"]["chunk_shape"]]
        encoding = document.get("chunk_key_encoding", {"name": "default"})
        codecs = document["codecs"]
    except (KeyError, TypeError, ValueError) as exc:
        raise FormatError(f"{where}: malformed array metadata: {exc!r}") from None
    if grid.get("name") != "regular" or len(chunks) != len(shape) or min(chunks, default=1) < 1:
        raise FormatError(f"{where}: field chunk_grid: expected a regular grid of {len(shape)} positive lengths")
    separator = encoding.get("configuration", {}).get("separator", "/")
    if encoding.get("name") != "default" or separator != "/":
        raise FormatError(f"{where}: field chunk_key_encoding: expected default with '/' separator")
    names = [c.get("name") if isinstance(c, dict) else None for c in codecs]
    coef = None
    if names == [CODEC_NAME, "crc32c"]:
        try:
            coef = CoefCodec(**(codecs[0].get("configuration") or {}))
        except (TypeError, InvalidInputError) as exc:
            raise FormatError(f"{where}: field codecs: {CODEC_NAME} configuration: {exc}") from None
    elif names != ["bytes", "blosc", "crc32c"]:
        raise FormatError(f"{where}: field codecs: expected bytes, blosc, crc32c or {CODEC_NAME}, crc32c, "
                          f"found {names}")
    endian = "little" if coef is not None else codecs[0].get("configuration", {}).get("endian", "little")
    return {"shape": shape, "chunks": chunks, "dtype": dtype.newbyteorder("<" if endian == "little" else ">"),
            "zigzag": bool((document.get("attributes") or {}).get("zigzag", False)), "coef": coef,
            "codecs": codecs}


def _crc32c(data: bytes) -> int:
    try:
        import google_crc32c

        return google_crc32c.value(data)
    except ImportError:
        import crc32c

        return crc32c.crc32c(data)


def _decode_chunk(raw: bytes, info: dict[str, Any], where: str) -> np.ndarray:
    import numcodecs

    if len(raw) < 4:
        raise FormatError(f"{where}: chunk of {len(raw)} bytes is too short to hold its checksum")
    body, stored = raw[:-4], int.from_bytes(raw[-4:], "little")
    computed = _crc32c(body)
    if computed != stored:
        raise FormatError(f"{where}: corrupt chunk: stored crc32c {stored:#010x}, computed {computed:#010x}")
    if info["coef"] is not None:
        return decode_chunk(body, tuple(info["chunks"]), info["dtype"], where, info["coef"])
    try:
        decoded = numcodecs.Blosc().decode(body)
    except Exception as exc:  # blosc raises RuntimeError/ValueError variants
        raise FormatError(f"{where}: cannot decompress the chunk: {exc}") from None
    expected = math.prod(info["chunks"]) * info["dtype"].itemsize
    if len(decoded) != expected:
        raise FormatError(f"{where}: decoded chunk is {len(decoded)} bytes, expected {expected}")
    return np.frombuffer(decoded, info["dtype"]).reshape(info["chunks"]).astype(info["dtype"].newbyteorder("="))

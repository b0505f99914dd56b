"""Fuzzing, bounded in time: the VOL and ``.hdr`` parsers, the store-metadata parser
(root and array ``zarr.json``) and the HTTP reader get real files and real HTTP
responses, mutated (bit flips, truncation, splices, insertions, huge numbers in the
headers, deep nesting), and nothing but a :class:`HaarvolError` may escape; a read that
succeeds is bit-exact; the memory an input makes haarvol allocate (tracemalloc peak) is
bounded by a small multiple of the input's size. Every crasher found is kept in
``corpus/`` and replayed by :func:`test_corpus_replays`.

Examples per target: ``HAARVOL_FUZZ_EXAMPLES`` (default 100, derandomized so CI is
reproducible); ``HAARVOL_FUZZ_RANDOM=1`` draws new inputs and ``HAARVOL_FUZZ_SAVE=1``
writes each crasher into the corpus, to search longer locally.
"""

from __future__ import annotations

import gc
import json
import os
import socket
import struct
import threading
import tracemalloc
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import haarvol
from haarvol.errors import HaarvolError
from haarvol.io.sources.formats import open_volume
from haarvol.io.sources.hdr import open_hdr, read_hdr
from haarvol.io.sources.vol import create_vol, open_vol
from haarvol.store.bytes import ByteStore
from haarvol.store.chunks import ChunkReader, decode_stored_chunk, read_group_meta
from haarvol.store.serve import serve_in_thread
from haarvol.volume.source import VolumeProxy

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "data"
CORPUS = Path(__file__).resolve().parent / "corpus"
EXAMPLES = int(os.environ.get("HAARVOL_FUZZ_EXAMPLES", "100"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=os.environ.get("HAARVOL_FUZZ_RANDOM") != "1",
                database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
SLACK = 256 << 10  # fixed allowance: buffers, numpy and hypothesis bookkeeping
FIGURES: Counter = Counter()  # inputs fuzzed per target and the worst memory ratio, for docs/RELIABILITY.md
HUGE_INTS = [2**31 - 1, -2**31, -1, 0, 1 << 30, 65536, 2**16 + 1]
HUGE_TEXT = [b"99999999999999999999", b"1e999", b"-1e999", b"nan", b"inf", b"-0", b"1" * 5000, b"0x10",
             b"4294967296", b"-9223372036854775809", b"\x00", b"\xff\xfe", b"[" * 50000, b'{"a":' * 20000]


# --- mutation -------------------------------------------------------------------------------


@st.composite
def mutated(draw, seeds: list[bytes], header: int, text: bool) -> bytes:
    """A seed with 1-4 mutations, mostly within its first ``header`` bytes."""
    data = bytearray(draw(st.sampled_from(seeds)))
    for _ in range(draw(st.integers(1, 4))):
        near = st.integers(0, min(len(data), header))
        position = draw(st.one_of(near, near, st.integers(0, len(data))))
        op = draw(st.sampled_from(["flip", "truncate", "insert", "splice", "huge", "delete"]))
        if op == "flip" and position < len(data):
            data[position] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del data[position:]
        elif op == "insert":
            data[position:position] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[position:position + draw(st.integers(1, 16))]
        elif op == "splice":
            other = draw(st.sampled_from(seeds))
            data[position:] = other[draw(st.integers(0, len(other))):]
        elif text:
            data[position:position] = draw(st.sampled_from(HUGE_TEXT))
        else:
            data[position:position + 4] = struct.pack(">i", draw(st.sampled_from(HUGE_INTS)))
    return bytes(data)


def guarded(target: str, size: int, factor: float, run: Callable[[], Any]) -> Any:
    """Run one input: only HaarvolError may escape, and the peak of what haarvol
    allocates stays within ``factor * size + SLACK``. Returns run()'s value or None.

    tracemalloc sees every thread and first-time caches, so a peak over the bound is
    measured once more: the same input allocates the same again, noise does not."""
    FIGURES[f"{target} inputs"] += 1
    peaks = []
    for attempt in range(2):
        if attempt:
            gc.collect()
        tracemalloc.start()
        try:
            try:
                result = run()
            except HaarvolError:
                result = None
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
        if peaks[-1] <= factor * size + SLACK:
            break
    peak = min(peaks)
    assert peak <= factor * size + SLACK, f"{target}: input of {size} bytes allocated {peaks} bytes"
    FIGURES[f"{target} max peak bytes"] = max(FIGURES[f"{target} max peak bytes"], peak)
    FIGURES[f"{target} max input bytes"] = max(FIGURES[f"{target} max input bytes"], size)
    return result


def keep(target: str, raw: bytes) -> None:
    """For a new crasher: ``HAARVOL_FUZZ_SAVE=1`` writes it into ``corpus/TARGET/`` (TARGET
    names the parser and, with ``@`` for ``/``, the key: ``meta@levels@1@ddd@zarr.json``)."""
    if os.environ.get("HAARVOL_FUZZ_SAVE") == "1":
        import hashlib

        folder = CORPUS / target
        folder.mkdir(parents=True, exist_ok=True)
        (folder / hashlib.sha256(raw).hexdigest()[:16]).write_bytes(raw)


# --- targets ----------------------------------------------------------------------------------


def vol_target(raw: bytes, folder: Path) -> None:
    """Open a VOL file and read all of it (its shape was checked against the file size)."""
    path = folder / "fuzz.vols"
    path.write_bytes(raw)

    def run() -> None:
        volume = VolumeProxy(open_vol(path, budget=1 << 16))
        data = volume[...]
        assert data.shape == volume.shape and data.dtype == volume.dtype

    try:
        # VOLC exposes 10 bytes per 8 stored, decoded through two uint32 planes
        guarded("vol", len(raw), 4.0, run)
    except BaseException:
        keep("vol", raw)
        raise


def hdr_target(raw: bytes, folder: Path) -> None:
    """Parse a .hdr and, if it describes its data file, read a corner of the volume."""
    path = folder / "fuzz.hdr"
    path.write_bytes(raw)

    def run() -> None:
        read_hdr(path)
        volume = VolumeProxy(open_hdr(path, budget=1 << 16))
        corner = volume[:4, :4, :4]
        assert corner.shape[:3] == tuple(min(4, n) for n in volume.shape[:3])

    try:
        guarded("hdr", len(raw), 4.0, run)
    except BaseException:
        keep("hdr", raw)
        raise


def meta_target(raw: bytes, name: str, store: Path, source: np.ndarray) -> None:
    """Put a mutated root or array zarr.json into a real store, parse it, read the store:
    an error, or exactly the source voxels."""
    original = (store / name).read_bytes()
    (store / name).write_bytes(raw)
    try:
        guarded("store-meta", len(raw), 64.0, lambda: read_group_meta(ByteStore(str(store))))
        # reading allocates the volume: bounded by the store's size on disk (decoded: ~4x)
        on_disk = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
        data = guarded("store-read", on_disk, 16.0, lambda: haarvol.open(str(store)).read(0))
        if data is not None:
            assert data.dtype == source.dtype and np.array_equal(data, source), "wrong voxels, no error"
    except BaseException:
        keep("meta@" + name.replace("/", "@"), raw)
        raise
    finally:
        (store / name).write_bytes(original)


class ReplayServer:
    """A raw TCP server on 127.0.0.1 answering every connection with ``payload``, then closing."""

    def __init__(self) -> None:
        self.payload = b""
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.2)
        self.base = f"http://127.0.0.1:{self.listener.getsockname()[1]}"
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.done.is_set():
            try:
                conn, _ = self.listener.accept()
            except (TimeoutError, OSError):
                continue
            with conn:
                try:
                    conn.settimeout(1.0)
                    conn.recv(65536)
                    conn.sendall(self.payload)
                    conn.shutdown(socket.SHUT_WR)
                except OSError:
                    pass

    def close(self) -> None:
        self.done.set()
        self.thread.join(5)
        self.listener.close()


def http_target(raw: bytes, server: ReplayServer, key: str, check: Callable[[bytes], Any], expected: Any) -> None:
    """Fetch ``key`` from a server that answers with the mutated response ``raw``."""
    server.payload = raw
    store = ByteStore(server.base, retries=0, timeout=0.5)
    try:
        # http.client parses a header line into several objects: up to ~11x its bytes (corpus/http@*)
        found = guarded("http", len(raw), 16.0, lambda: store.get_checked(key, check))
        if found is not None and expected is not None:
            assert np.array_equal(found[1], expected), "a chunk that passed its checksum differs"
    except BaseException:
        keep("http@" + key.replace("/", "@"), raw)
        raise


# --- seeds ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def vol_seeds(folder) -> list[bytes]:
    """The real Colin27 header with a crop of its voxels, and crops written as VOLS, VOLB, VOLC."""
    colin = open_volume(SAMPLES / "colin27_t1.vols")
    crop = colin[80:86, 90:97, 70:75]
    real = (SAMPLES / "colin27_t1.vols").read_bytes()[:17 + 4096]
    seeds = [real]
    for suffix, data in [(".vols", crop), (".volb", np.stack([crop] * 4, axis=-1)),
                         (".volc", np.stack([crop.astype(np.uint16)] * 5, axis=-1))]:
        path = folder / f"seed{suffix}"
        with create_vol(path, data.shape) as writer:
            writer.write_box((0, 0, 0), data)
        seeds.append(path.read_bytes())
    return seeds


@pytest.fixture(scope="module")
def hdr_seeds(folder) -> list[bytes]:
    """The real Colin27 .hdr (over a link to the real file), and one over a small raw crop."""
    (folder / "colin27_t1.vols").symlink_to(SAMPLES / "colin27_t1.vols")
    real = (SAMPLES / "colin27_t1.hdr").read_bytes()
    (folder / "small.raw").write_bytes(bytes(range(256)) * 4)  # 1024 bytes: 8 x 8 x 16 BYTE
    small = real.replace(b"colin27_t1.vols", b"small.raw").replace(b"181 217 181", b"8 8 16") \
        .replace(b"SkipBytes: 17", b"SkipBytes: 0")
    return [real, small, small.replace(b"BYTE", b"SHORT").replace(b"8 8 16", b"8 8 8")]


@pytest.fixture(scope="module")
def store(folder) -> tuple[Path, np.ndarray]:
    data = np.random.default_rng(1).integers(0, 4096, (21, 18, 13), dtype=np.uint16)
    np.save(folder / "a.npy", data)
    haarvol.encode(folder / "a.npy", folder / "s.zarr", levels=2, chunk=8)
    haarvol.open(str(folder / "s.zarr")).read(0)  # imports done here, not inside a measured read
    return folder / "s.zarr", data


@pytest.fixture(scope="module")
def http_seeds(store):
    """Real responses of haarvol serve, captured from the socket."""
    path, _ = store
    server, base = serve_in_thread(path)
    port = server.server_address[1]
    seeds = {}
    try:
        for key in ("zarr.json", "approx/c/0/0/0"):
            with socket.create_connection(("127.0.0.1", port), timeout=5) as conn:
                conn.sendall(f"GET /{key} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n".encode())
                response = b""
                while piece := conn.recv(65536):
                    response += piece
            seeds[key] = response
    finally:
        server.shutdown()
        server.server_close()
    assert all(s.startswith(b"HTTP/1.1 200") for s in seeds.values()), seeds
    return seeds


# --- the fuzz tests -----------------------------------------------------------------------------


def test_fuzz_vol(vol_seeds, folder) -> None:
    @FUZZ
    @given(raw=mutated(vol_seeds, 18, text=False))
    def run(raw: bytes) -> None:
        vol_target(raw, folder)

    run()


def test_fuzz_hdr(hdr_seeds, folder) -> None:
    @FUZZ
    @given(raw=mutated(hdr_seeds, 220, text=True))
    def run(raw: bytes) -> None:
        hdr_target(raw, folder)

    run()


@pytest.mark.parametrize("name", ["zarr.json", "levels/1/ddd/zarr.json"])
def test_fuzz_store_metadata(store, name: str) -> None:
    path, source = store
    seed = (path / name).read_bytes()

    @FUZZ
    @given(raw=mutated([seed], len(seed), text=True))
    def run(raw: bytes) -> None:
        meta_target(raw, name, path, source)

    run()


@st.composite
def json_edits(draw, document: Any) -> bytes:
    """The document with one value, anywhere in it, replaced by another JSON value."""
    paths = []

    def walk(node: Any, trail: tuple) -> None:
        paths.append(trail)
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            walk(v, trail + (k,))

    walk(document, ())
    trail = draw(st.sampled_from(paths[1:]))
    value = draw(st.recursive(
        st.none() | st.booleans() | st.integers(-2**64, 2**64) | st.sampled_from(HUGE_INTS)
        | st.floats(allow_nan=False) | st.text(max_size=8) | st.sampled_from(["<u2", "|u1", "<f8", "<c8", "O"]),
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
        max_leaves=6))
    edited = json.loads(json.dumps(document))
    node = edited
    for k in trail[:-1]:
        node = node[k]
    node[trail[-1]] = value
    return json.dumps(edited).encode()


@pytest.mark.parametrize("name", ["zarr.json", "levels/2/dad/zarr.json", "approx/zarr.json"])
def test_fuzz_store_metadata_values(store, name: str) -> None:
    """Structure-aware: every field may take any JSON value; errors or exact voxels."""
    path, source = store
    document = json.loads((path / name).read_text())

    @FUZZ
    @given(raw=json_edits(document))
    def run(raw: bytes) -> None:
        meta_target(raw, name, path, source)

    run()


@pytest.fixture(scope="module")
def http_checks(store) -> dict[str, tuple[Callable[[bytes], Any], Any]]:
    """Per key: the check the reader applies to a body, and the decoded value it must give."""
    path, _ = store
    meta = read_group_meta(ByteStore(str(path)))
    info = ChunkReader(ByteStore(str(path)), meta).array_meta("approx")
    chunk = decode_stored_chunk((path / "approx/c/0/0/0").read_bytes(), info, "seed")
    return {"zarr.json": (_json_document, None),
            "approx/c/0/0/0": (lambda raw: decode_stored_chunk(raw, info, "fuzz"), chunk)}


@pytest.fixture(scope="module")
def replay_server():
    server = ReplayServer()
    yield server
    server.close()


def test_fuzz_http_responses(http_seeds, http_checks, replay_server) -> None:
    seeds = list(http_seeds.values())

    @FUZZ
    @given(raw=mutated(seeds, 200, text=True), key=st.sampled_from(sorted(http_checks)))
    def run(raw: bytes, key: str) -> None:
        http_target(raw, replay_server, key, *http_checks[key])

    run()
    print(f"\nfuzz figures: {dict(FIGURES)}")


def _json_document(body: bytes) -> Any:
    """The body parsed as the reader parses metadata documents."""
    from haarvol.store.chunks import parse_json

    return parse_json(body, "fuzz")


# --- the corpus of crashers ---------------------------------------------------------------------


def corpus_files() -> list[Path]:
    return sorted(p for p in CORPUS.rglob("*") if p.is_file() and p.name != "README.md")


@pytest.mark.parametrize("file", corpus_files(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_corpus_replays(file: Path, folder, store, hdr_seeds, http_checks, replay_server, fuzz_worker) -> None:
    """Each input that once made a parser crash, hang or over-allocate now gives a
    HaarvolError or a correct result (the random fuzz's targets: in its worker process,
    within its time and memory bounds)."""
    raw = file.read_bytes()
    target, _, key = file.parent.name.partition("@")
    key = key.replace("@", "/")
    if target == "vol":
        vol_target(raw, folder)
    elif target == "hdr":
        hdr_target(raw, folder)
    elif target == "meta":
        meta_target(raw, key, *store)
    elif target == "http":
        http_target(raw, replay_server, key, *http_checks[key])
    elif target in fuzz_worker.targets:
        outcome, detail, _ = fuzz_worker.run(target, raw)
        assert outcome in ("ok", "error"), f"{file}: {outcome}: {detail}"
    else:
        raise AssertionError(f"{file}: unknown target {target!r}")


def test_the_corpus_is_not_empty() -> None:
    assert len(corpus_files()) >= 1

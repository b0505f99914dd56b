"""``haarvol verify``: every kind of damage, injected into a real store, is found and
named (chunk key or metadata field), and the exit code says intact (0), damaged (1) or
incomplete (3); locally and over HTTP, chunk by chunk in bounded memory."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.cli import main
from haarvol.store.meta import INTEGRITY_FIELDS, canonical_hash
from haarvol.store.serve import serve_in_thread
from haarvol.store.verify import Problem, VerifyReport

CHUNK = "levels/1/dad/c/1/0/1"


@pytest.fixture(scope="module")
def template(phantom_store) -> Path:
    """A real store: a noisy CT phantom, 2 levels, level 1 in 2x2x2 chunks of 16."""
    return phantom_store((40, 36, 34), 2, 16)[0]


@pytest.fixture
def store(template, tmp_path) -> Path:
    path = tmp_path / "s.zarr"
    shutil.copytree(template, path)
    return path


def cli(*args: str) -> subprocess.CompletedProcess:
    """``haarvol verify ARGS`` in a real process: its exit code and output."""
    return subprocess.run([sys.executable, "-m", "haarvol.cli", "verify", *args], capture_output=True, text=True,
                          timeout=60)


def cli_here(*args: str) -> tuple[int, str]:
    """The same command in this process (cheaper, for the many damage cases)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["verify", *args])
    return code, out.getvalue()


def edit_json(path: Path, change) -> None:
    document = json.loads(path.read_text())
    change(document)
    path.write_text(json.dumps(document))


def unseal(attrs: dict) -> dict:
    """``attrs`` without the integrity fields, as an interrupted encode or an older haarvol leaves a root."""
    for name in INTEGRITY_FIELDS:
        del attrs[name]
    return attrs


def only_problem(report: VerifyReport) -> Problem:
    assert report.status == "damaged" and not report.ok, report
    assert len(report.problems) == 1, report.problems
    return report.problems[0]


def test_an_intact_store_is_ok(store) -> None:
    report = haarvol.verify(str(store))
    files = [f for f in store.rglob("*") if f.is_file() and f.name != "zarr.json"]
    assert report.ok and report.status == "ok" and report.problems == ()
    assert report.arrays_checked == 15 and report.chunks_expected == report.chunks_checked == len(files)
    assert report.bytes_checked == sum(f.stat().st_size for f in files) and report.chunks_missing == 0
    done = cli(str(store), "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == {**report.to_dict(), "url": str(store)}


@pytest.mark.parametrize("damage, message", [
    ("flip", "corrupt chunk: stored crc32c"),
    ("truncate", "corrupt chunk"),
    ("empty", "too short to hold its checksum"),
    ("missing", "chunk missing from a complete store"),
    ("swap", "swapped, replaced or from another store"),
])
def test_damaged_chunks_are_named(store, damage: str, message: str) -> None:
    file = store / CHUNK
    raw = file.read_bytes()
    if damage == "flip":
        file.write_bytes(raw[:9] + bytes([raw[9] ^ 0x04]) + raw[10:])
    elif damage == "truncate":
        file.write_bytes(raw[:-7])
    elif damage == "empty":
        file.write_bytes(b"")
    elif damage == "missing":
        file.unlink()
    else:  # a valid chunk of another array, whose size differs
        file.write_bytes((store / "approx/c/0/0/0").read_bytes())
    report = haarvol.verify(str(store))
    problem = only_problem(report)
    assert problem.key == CHUNK and message in problem.what, problem
    assert report.chunks_missing == (1 if damage == "missing" else 0)
    code, out = cli_here(str(store))
    assert code == 1 and CHUNK in out and "damaged" in out, out


def test_every_flipped_byte_of_a_chunk_is_found(store) -> None:
    file = store / "approx/c/0/0/0"
    original = file.read_bytes()
    for position in range(0, len(original), max(1, len(original) // 64)):
        file.write_bytes(original[:position] + bytes([original[position] ^ 0x80]) + original[position + 1:])
        assert only_problem(haarvol.verify(str(store))).key == "approx/c/0/0/0", position
    file.write_bytes(original)
    assert haarvol.verify(str(store)).ok


@pytest.mark.parametrize("array, change, field", [
    ("levels/2/add", lambda d: d.__setitem__("data_type", "int32"), "data_type"),
    ("levels/2/add", lambda d: d.__setitem__("data_type", "uint32"), "data_type"),  # the int16 source: uint16 stored
    ("levels/1/ddd", lambda d: d.__setitem__("shape", [20, 18, 18]), "shape"),
    ("approx", lambda d: d["chunk_grid"]["configuration"].__setitem__("chunk_shape", [5, 5, 4]), "chunk_shape"),
    ("levels/1/aad", lambda d: d["attributes"].__setitem__("zigzag", False), "zigzag"),
    ("levels/2/ddd", lambda d: d["codecs"][1]["configuration"].__setitem__("cname", "lz4"), "codecs"),
    ("levels/2/daa", lambda d: d.__setitem__("node_type", "group"), "zarr v3 array"),
])
def test_damaged_array_metadata_is_named(store, array: str, change, field: str) -> None:
    edit_json(store / array / "zarr.json", change)
    problem = only_problem(haarvol.verify(str(store)))
    assert problem.key == f"{array}/zarr.json" and field in problem.what, problem
    if field != "codecs":  # the reader refuses it too, never decoding with a wrong shape or dtype
        with pytest.raises(haarvol.HaarvolError, match=rf"{array}/zarr\.json.*{field}"):
            haarvol.open(str(store)).read(0)


@pytest.mark.parametrize("change, field", [
    (lambda a: a["level_info"][1].__setitem__("stored_bytes", a["level_info"][1]["stored_bytes"] + 1),
     "level_info: level 1: stored_bytes"),
    (lambda a: a["level_info"][0].__setitem__("shape", [9, 9, 9]), "level_info: level 2: shape"),
    (lambda a: a["level_info"].reverse(), "field level_info: expected levels 2..0"),
    (lambda a: a.__setitem__("format_version", 99), "format_version: store format 99 is newer"),
    (lambda a: a.__setitem__("dtype", "<f4"), "approx_dtype"),
    (lambda a: a.__setitem__("shape", [40, 36]), "field shape"),
])
def test_damaged_group_metadata_is_named(store, change, field: str) -> None:
    def change_and_reseal(attrs: dict) -> None:  # a consistent root checksum: verify's own checks still find it
        change(attrs)
        attrs["root_checksum"] = canonical_hash({k: v for k, v in attrs.items() if k != "root_checksum"})

    edit_json(store / "zarr.json", lambda d: change_and_reseal(d["attributes"]["haarvol"]))
    problem = only_problem(haarvol.verify(str(store)))
    assert problem.key == "zarr.json" and field in problem.what, problem
    assert cli_here(str(store))[0] == 1


def test_an_incomplete_store_reports_incomplete_not_damaged(store) -> None:
    """As an interrupted encode leaves it: complete=false, no level_info, chunks missing."""
    edit_json(store / "zarr.json", lambda d: unseal(d["attributes"]["haarvol"]).update(complete=False, level_info=[]))
    removed = [store / CHUNK, store / "levels/1/ddd/c/0/0/0", store / "approx/c/0/0/0"]
    for file in removed:
        file.unlink()
    report = haarvol.verify(str(store))
    assert report.status == "incomplete" and not report.ok and not report.complete and report.problems == ()
    assert report.chunks_missing == len(removed)
    assert report.chunks_checked == report.chunks_expected - len(removed)
    done = cli(str(store))
    assert done.returncode == 3 and "incomplete" in done.stdout, done.stdout
    # an existing chunk that is corrupt is damage even in an incomplete store
    file = store / "levels/2/aad/c/0/0/0"
    file.write_bytes(file.read_bytes()[:-1])
    assert only_problem(haarvol.verify(str(store))).key == "levels/2/aad/c/0/0/0"
    assert cli_here(str(store))[0] == 1


def test_not_a_store(tmp_path) -> None:
    for target in (tmp_path / "nothing", tmp_path):
        problem = only_problem(haarvol.verify(str(target)))
        assert problem.key == "zarr.json" and "missing; not a zarr v3 store" in problem.what
    (tmp_path / "zarr.json").write_bytes(b"\x00garbage")
    assert "not valid JSON" in only_problem(haarvol.verify(str(tmp_path))).what
    assert cli_here(str(tmp_path))[0] == 1
    assert subprocess.run([sys.executable, "-m", "haarvol.cli", "verify"], capture_output=True,
                          timeout=60).returncode == 2  # a usage error stays 2


def test_verify_over_http(store) -> None:
    server, base = serve_in_thread(store)
    try:
        report = haarvol.verify(base, timeout=2.0)
        assert report.ok and report.chunks_checked == report.chunks_expected > 0
        raw = (store / CHUNK).read_bytes()
        (store / CHUNK).write_bytes(raw[:20] + bytes([raw[20] ^ 1]) + raw[21:])
        problem = only_problem(haarvol.verify(base, retries=1, timeout=2.0))
        assert problem.key == CHUNK and "corrupt chunk" in problem.what and "fetched 2 times" in problem.what
        code, out = cli_here(base)
        assert code == 1 and CHUNK in out
    finally:
        server.shutdown()
        server.server_close()
    unreachable = haarvol.verify(base, retries=0, timeout=0.5)  # the server is gone
    assert unreachable.status == "damaged" and "cannot fetch" in unreachable.problems[0].what


def test_verify_memory_is_one_chunk_at_a_time(phantom_store) -> None:
    """Peak Python allocations stay near one chunk, far below the store's decoded size."""
    path = phantom_store((96, 96, 96), 2, 16)[0]
    tracemalloc.start()
    try:
        report = haarvol.verify(str(path))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    meta = haarvol.open(str(path)).meta
    decoded = sum(int(np.prod(meta.plan.subband_shapes(k)[key])) * meta.detail_dtype.itemsize
                  for k in range(1, 3) for key in meta.plan.subband_shapes(k))
    assert report.ok and report.chunks_checked > 150
    assert peak < 1 << 20 < decoded, (peak, decoded)
    print(f"\nverify: {report.chunks_checked} chunks, {report.bytes_checked} bytes stored, {decoded} bytes of "
          f"decoded details; tracemalloc peak {peak} bytes")


def test_a_lossy_stores_exceptions_are_verified(tmp_path) -> None:
    """The exactly stored voxels of a lossy store (NaN payloads here) are checked like chunks."""
    data = np.random.default_rng(5).normal(0, 10, (12, 14, 10)).astype(np.float32)
    data.reshape(-1).view(np.uint32)[[5, 100, 1000]] = 0x7FC0_1234
    np.save(tmp_path / "f.npy", data)
    path = tmp_path / "lossy.zarr"
    haarvol.encode(tmp_path / "f.npy", path, levels=1, max_error=0.1)
    report = haarvol.verify(str(path))
    assert report.ok, report.problems
    exception_chunks = sorted((path / "exceptions" / "c").rglob("*"))
    chunk = next(p for p in exception_chunks if p.is_file())
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    chunk.write_bytes(bytes(raw))
    problem = only_problem(haarvol.verify(str(path)))
    assert problem.key == "exceptions" and "exceptions/c/0/0" in problem.what
    chunk.unlink()
    assert "missing" in only_problem(haarvol.verify(str(path))).what

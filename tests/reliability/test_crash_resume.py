"""Crash safety of ``haarvol encode``: real SIGKILLs, then ``--resume``.

The encode runs as ``python -m haarvol.cli encode`` in a child process and is killed with
SIGKILL, either after a random delay (seeded, spread over the whole run: start-up, the
creation of the store, the bricks, the coarse levels, the final metadata) or when the
journal shows a chosen phase. After every kill the target is checked: no store at all, or
one that ``haarvol.verify`` calls incomplete and that readers refuse; a store that says
complete must be the reference, byte for byte. Then ``--resume`` (itself killed at random
too, and resumed again) must finish it into a store byte-identical to an uninterrupted
encode, with no temporary left beside it. The figures (kills, where they landed, resumes)
are printed and written to ``crash-figures.json`` in the test's folder.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.encoder.journal import JOURNAL
from haarvol.encoder.layout import brick_boxes, brick_chunk_keys
from haarvol.errors import FormatError, InvalidInputError
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import read_group_meta

# 80x96x112 int16 in bricks of 32: 3x3x4 = 36 bricks, the last x column 16 wide (edge
# chunks, which zarr merges with what is on disk); levels 1 fine, level 2 and approx coarse
SOURCE = "phantom:80x96x112"
OPTIONS = {"levels": 2, "chunk": 16}
CLI_OPTIONS = ["--levels", "2", "--chunk", "16"]
KILL_SECONDS = 15.0  # the random-kill loop's share of the time (per Python)
RUN_TIMEOUT = 60


def _load_store_compare():
    """``assert_identical`` of the distributed-encode tests: one file-by-file comparison."""
    path = Path(__file__).resolve().parents[1] / "remote" / "test_dask.py"
    spec = importlib.util.spec_from_file_location("_haarvol_test_dask", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.assert_identical


assert_identical = _load_store_compare()


def encode_command(store: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "haarvol.cli", "encode", SOURCE, str(store), *CLI_OPTIONS, *extra]


def run_encode(store: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(encode_command(store, *extra), capture_output=True, text=True, timeout=RUN_TIMEOUT)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, float]:
    """An uninterrupted encode and its wall time."""
    store = tmp_path_factory.mktemp("reference") / "ref.zarr"
    began = time.perf_counter()
    done = run_encode(store)
    seconds = time.perf_counter() - began
    assert done.returncode == 0, done.stderr
    assert haarvol.verify(str(store)).status == "ok"
    return store, seconds


BRICKS = len(brick_boxes((80, 96, 112), 32))


def journal_count(store: Path) -> int:
    try:
        return sum(1 for name in os.listdir(store / JOURNAL / "bricks") if name.endswith(".npz"))
    except FileNotFoundError:
        return -1


def phase(store: Path) -> str:
    """Where a kill left the encode, read from the target."""
    if not store.exists():
        return "before store"
    if read_group_meta(open_byte_store(str(store))).complete:
        return "after commit"
    count = journal_count(store)
    if count < 0:
        return "final metadata"  # the journal is removed just before the commit
    return "bricks" if count < BRICKS else "coarse"


def check_after_kill(store: Path, ref: Path) -> str:
    """The one promise of a killed encode; returns where it landed."""
    where = phase(store)
    if where == "before store":
        return where
    report = haarvol.verify(str(store))
    if where == "after commit":
        assert report.status == "ok", report.problems[:3]
        assert_identical(ref, store)
        return where
    assert report.status == "incomplete", (where, report.problems[:3])
    assert not report.problems
    with pytest.raises(FormatError, match="incomplete"):
        haarvol.open(str(store))
    return where


def start_and_kill(store: Path, delay: float | None, *extra: str,
                   at_journal: int | None = None) -> bool:
    """Run an encode and SIGKILL it (its whole process group: Dask workers too) after
    ``delay`` seconds, or once the journal holds ``at_journal`` bricks (-1: once the
    journal is gone again, the moment before the commit); False if it finished first."""
    process = subprocess.Popen(encode_command(store, *extra), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               start_new_session=True)
    try:
        deadline = time.perf_counter() + (delay if delay is not None else RUN_TIMEOUT)
        while process.poll() is None and time.perf_counter() < deadline:
            if at_journal is not None:
                count = journal_count(store)
                if (count == -1 and store.exists()) if at_journal == -1 else count >= at_journal:
                    break
            time.sleep(0.001 if at_journal is not None else min(0.005, max(0.0, deadline - time.perf_counter())))
        if process.poll() is not None:
            assert process.returncode == 0, process.stderr.read().decode()
            return False
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=RUN_TIMEOUT)
        if process.returncode == 0:  # it finished between the last poll and the kill: not killed
            return False
        assert process.returncode == -signal.SIGKILL, process.stderr.read().decode()
        return True
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)  # whatever of the group is left
        process.wait(timeout=RUN_TIMEOUT)
        process.stderr.close()


def no_temporaries(store: Path) -> list[str]:
    return sorted(p.name for p in store.parent.iterdir() if p.name.startswith(f".{store.name}."))


def test_sigkill_at_random_points_then_resume_is_byte_identical(reference, tmp_path) -> None:
    ref, seconds = reference
    rng = np.random.default_rng(20261213)
    landed: Counter[str] = Counter()
    kills = resumes = killed_resumes = chains = finished_before_kill = 0
    began = time.perf_counter()
    while time.perf_counter() - began < KILL_SECONDS or chains < 6:  # 6: each targeted phase once
        chains += 1
        store = tmp_path / f"chain{chains}" / "s.zarr"
        store.parent.mkdir()
        # every other chain is killed when the journal shows a phase (some bricks, all bricks: the
        # coarse levels, no journal: the final metadata); the others at a random time
        targeted = chains % 2 == 0
        at = [int(rng.integers(1, BRICKS)), BRICKS, -1][(chains // 2) % 3] if targeted else None
        delay = None if targeted else float(rng.uniform(0.0, 1.1 * seconds))
        if start_and_kill(store, delay, at_journal=at):
            kills += 1
            landed[check_after_kill(store, ref)] += 1
        else:
            finished_before_kill += 1
        # kill the resume itself, two or three times, then let one finish
        for _ in range(int(rng.integers(2, 4))):
            if phase(store) == "after commit":
                break
            if start_and_kill(store, float(rng.uniform(0.0, 1.1 * seconds)), "--resume"):
                kills += 1
                killed_resumes += 1
                landed[check_after_kill(store, ref)] += 1
            else:
                resumes += 1  # it finished before its kill
        if phase(store) != "after commit":
            done = run_encode(store, "--resume")
            assert done.returncode == 0, done.stderr
            resumes += 1
        assert haarvol.verify(str(store)).status == "ok"
        assert_identical(ref, store)
        assert no_temporaries(store) == []
    figures = {"kills": kills, "landed": dict(landed), "killed_resumes": killed_resumes, "resumes": resumes,
               "chains": chains, "byte_identical": chains, "finished_before_kill": finished_before_kill,
               "bricks": BRICKS, "uninterrupted_encode_s": round(seconds, 3),
               "seconds": round(time.perf_counter() - began, 1)}
    print("crash figures:", json.dumps(figures))
    (tmp_path / "crash-figures.json").write_text(json.dumps(figures, indent=2))
    assert kills >= 5 and killed_resumes >= 1  # how many fit depends on the machine's load: the figures say
    # the kills reached the bricks and some later phase (which one depends on timing: the
    # coarse-level and final-metadata windows last milliseconds; every kill is checked above)
    assert landed["bricks"] >= 1
    assert landed["coarse"] + landed["before store"] + landed["final metadata"] + landed["after commit"] >= 1


def test_truncated_chunks_of_unjournalled_bricks_are_repaired(reference, tmp_path) -> None:
    """Chunks half-written when the encode died (zarr versions that write in place, a
    torn write on a network filesystem): their bricks are not in the journal, so the
    resume deletes and rewrites them, an edge brick (merged by zarr) included."""
    ref, _ = reference
    store = tmp_path / "s.zarr"
    assert start_and_kill(store, None, at_journal=BRICKS - 4)  # the first bricks (C order) are journalled
    meta = read_group_meta(open_byte_store(str(store)))
    assert not meta.complete
    fine = (True, False, False)  # bricks of 32: level 1 fine, level 2 and the approximation coarse
    boxes = brick_boxes(meta.spatial_shape, meta.brick)
    interior, edge = boxes[0], boxes[3]
    assert edge[1][2] - edge[0][2] == 16 and interior[1][2] - interior[0][2] == 32
    truncated = []
    for lo, hi in (interior, edge):
        (store / JOURNAL / "bricks" / ("-".join(map(str, lo)) + ".npz")).unlink()  # died before its entry
        for key in brick_chunk_keys(meta, fine, lo, hi):
            raw = (store / key).read_bytes()
            (store / key).write_bytes(raw[: len(raw) // 2])
            truncated.append(key)
    assert len(truncated) == 14
    assert haarvol.verify(str(store)).status == "damaged"  # until it is resumed
    done = run_encode(store, "--resume")
    assert done.returncode == 0, done.stderr
    assert haarvol.verify(str(store)).status == "ok"
    assert_identical(ref, store)


def test_killed_dask_encode_resumes_serially_and_a_serial_one_on_dask(reference, tmp_path) -> None:
    """The journal entries written by Dask workers are read back by a serial resume, and
    a serial encode's by a resume on workers; both byte-identical."""
    pytest.importorskip("distributed", reason="distributed encoding needs haarvol[dask]")
    ref, _ = reference
    store = tmp_path / "dask.zarr"
    assert start_and_kill(store, None, "--workers", "2", at_journal=BRICKS // 3)  # workers die with it
    assert 0 < journal_count(store) < BRICKS
    assert check_after_kill(store, ref) == "bricks"
    haarvol.encode(SOURCE, store, resume=True, **OPTIONS)
    assert_identical(ref, store)

    store = tmp_path / "serial.zarr"
    assert start_and_kill(store, None, at_journal=BRICKS // 3)
    assert 0 < journal_count(store) < BRICKS
    haarvol.encode(SOURCE, store, resume=True, workers=2, **OPTIONS)
    assert_identical(ref, store)


def test_resume_refuses_other_options_and_leaves_a_complete_store_alone(reference, tmp_path) -> None:
    ref, _ = reference
    store = tmp_path / "s.zarr"
    assert start_and_kill(store, None, at_journal=2)
    before = {p: p.read_bytes() for p in store.rglob("*") if p.is_file()}
    with pytest.raises(InvalidInputError, match="field brick is 32 in the store, this encode gives 64"):
        haarvol.encode(SOURCE, store, resume=True, levels=2, chunk=32)
    with pytest.raises(InvalidInputError, match="field levels is 2 in the store, this encode gives 1"):
        haarvol.encode(SOURCE, store, resume=True, levels=1, chunk=16)
    with pytest.raises(InvalidInputError, match=r"field source .*; field shape is \[80, 96, 112\] in the store, "
                                                r"this encode gives \[80, 96, 110\]"):
        haarvol.encode("phantom:80x96x110", store, resume=True, **OPTIONS)
    done = run_encode(store)  # no --resume: refused, with the hint
    assert done.returncode == 2 and "--resume" in done.stderr
    assert {p: p.read_bytes() for p in store.rglob("*") if p.is_file()} == before  # nothing touched

    done = run_encode(store, "--resume")
    assert done.returncode == 0, done.stderr
    finished = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in store.rglob("*") if p.is_file()}
    done = run_encode(store, "--resume")
    assert done.returncode == 2 and "complete" in done.stderr and "nothing to resume" in done.stderr
    assert {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in store.rglob("*") if p.is_file()} == finished
    assert_identical(ref, store)

    fresh = tmp_path / "fresh.zarr"  # --resume where nothing was started: a whole encode
    assert run_encode(fresh, "--resume").returncode == 0
    assert_identical(ref, fresh)


def test_an_fsspec_store_is_created_root_last_and_resumed(reference, tmp_path) -> None:
    """The object-store path (no rename): fsspec's in-memory filesystem, a real fsspec
    backend. A fresh encode gives the reference's bytes; an interrupted store (killed on
    disk, then uploaded) resumes there into the same bytes."""
    fsspec = pytest.importorskip("fsspec", reason="remote stores need haarvol[io]")
    ref, _ = reference
    fs = fsspec.filesystem("memory")
    name = f"/haarvol-test-{os.getpid()}-{time.monotonic_ns()}"

    def files(root: str) -> dict[str, bytes]:
        return {f.removeprefix(f"{root}/"): fs.cat_file(f) for f in sorted(fs.find(root))}

    expected = {p.relative_to(ref).as_posix(): p.read_bytes() for p in ref.rglob("*") if p.is_file()}
    try:
        haarvol.encode(SOURCE, f"memory://{name}/fresh.zarr", **OPTIONS)
        assert files(f"{name}/fresh.zarr") == expected

        store = tmp_path / "s.zarr"
        assert start_and_kill(store, None, at_journal=BRICKS // 2)
        for path in store.rglob("*"):
            if path.is_file() and path.suffix != ".partial":  # a local write's temporary: none on an object store
                fs.pipe_file(f"{name}/s.zarr/{path.relative_to(store).as_posix()}", path.read_bytes())
        assert haarvol.verify(f"memory://{name}/s.zarr").status == "incomplete"
        haarvol.encode(SOURCE, f"memory://{name}/s.zarr", resume=True, **OPTIONS)
        assert files(f"{name}/s.zarr") == expected
    finally:
        fs.rm(name, recursive=True)

"""``.vdb`` writes in a worker process, so that the UI's timer calls never wait on them.

openvdb's ``copyFromArray``, ``prune`` and ``write`` hold the GIL for their whole run (a
512^3 level: about half a second), so a write in a thread of Blender's process stalls
the main thread as long. The volume target hands each write to one long-lived child
Python instead (:func:`write`, from its export thread): the grid goes through a
temporary ``.npy`` beside the level file, filled through a memory map (numpy releases
the GIL while it computes, and the child reads the same pages from the page cache), then
a one-line JSON request on the child's stdin; the export thread waits on the one-line
answer (a blocking read, GIL released). The child is ``sys.executable`` (Blender's own
Python inside Blender, the interpreter that imported ``bpy`` in module mode) running this
file, with this process's ``sys.path`` (so haarvol, numpy and the openvdb module
resolve as they do here); it imports neither bpy nor the add-on, and ends when its stdin
closes (this process ended or :func:`stop` was called).

When no child can be started, the write runs here, as before, and :data:`LAST_PID`
says so (it is this process's id).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import IO, Any

import numpy as np

from haarvol.errors import FormatError

LAST_PID = 0                 # the process that did the last write (tests, the benchmark)
_lock = threading.Lock()     # one request at a time on the pipe
_child: subprocess.Popen[str] | None = None
_failed = ""                 # why no child could be started (then writes run in this process)


def _start() -> subprocess.Popen[str] | None:
    global _child, _failed
    if _child is not None and _child.poll() is None:
        return _child
    if _failed or not sys.executable:
        _failed = _failed or "sys.executable is empty"
        return None
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p), PYTHONUNBUFFERED="1")
    try:
        # -P: this folder is not put first on sys.path (its state.py, cache.py... shadow nothing)
        child = subprocess.Popen([sys.executable, "-P", __file__, "--serve"], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=env, close_fds=True)
        assert child.stdout is not None
        hello = child.stdout.readline()          # the child answers once its imports are done
        if json.loads(hello or "{}").get("ready") is not True:
            child.kill()
            child.wait()
            raise OSError(f"the worker did not start (said {hello.strip()!r})")
    except (OSError, ValueError) as exc:
        _failed = f"{sys.executable}: {exc}"
        print(f"HaarVol: .vdb writes run in Blender's process: {_failed}", file=sys.stderr, flush=True)
        return None
    _child = child
    return child


def stop() -> None:
    """End the worker (the add-on is disabled); the next write starts another."""
    global _child, _failed
    idle = _lock.acquire(timeout=5)      # a write under way: end the child under it (its thread then fails)
    try:
        child, _child, _failed = _child, None, ""
        if child is not None and child.poll() is None:
            assert child.stdin is not None
            if idle:
                child.stdin.close()              # the child ends on end of input
            try:
                child.wait(5 if idle else 0)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
    finally:
        if idle:
            _lock.release()


def _options(spacing: Sequence[float], level: int, lo: Sequence[int], source: str, levels: int) -> dict[str, Any]:
    return {"spacing": [float(s) for s in spacing], "level": int(level), "lo": [int(v) for v in lo],
            "source": str(source), "levels": int(levels)}


def write_here(path: str, block: np.ndarray, air: float, *, spacing: Sequence[float], level: int,
               lo: Sequence[int], source: str, levels: int) -> int:
    """:func:`write` in this process (scripts, ``mode='WAIT'``: nothing waits on the GIL)."""
    global LAST_PID
    _write_here(path, block, air, _options(spacing, level, lo, source, levels))
    LAST_PID = os.getpid()
    return LAST_PID


def write(path: str, block: np.ndarray, air: float, *, spacing: Sequence[float], level: int, lo: Sequence[int],
          source: str, levels: int) -> int:
    """Write ``max(block - air, 0)`` (float32) as the ``.vdb`` at ``path`` with
    :func:`haarvol.io.exports.openvdb.write_vdb`, in the worker process; the id of the
    process that wrote it."""
    global LAST_PID
    options = _options(spacing, level, lo, source, levels)
    with _lock:
        child = _start()
        if child is None:
            _write_here(path, block, air, options)
            LAST_PID = os.getpid()
            return LAST_PID
        temp = f"{path}.{os.getpid()}-{threading.get_ident()}.npy"
        try:
            grid = np.lib.format.open_memmap(temp, mode="w+", dtype=np.float32, shape=block.shape)
            # float64 arithmetic as write_vdb's callers do, cast once: exact for integer levels
            np.subtract(block, np.float64(air), out=grid, casting="unsafe")
            np.maximum(grid, np.float32(0.0), out=grid)
            del grid                             # unmapped: the child reads the pages from the cache
            answer = _ask(child, {"path": path, "grid": temp, **options})
        finally:
            if os.path.exists(temp):
                os.remove(temp)
        LAST_PID = int(answer["pid"])
        return LAST_PID


def _ask(child: subprocess.Popen[str], request: dict[str, Any]) -> dict[str, Any]:
    assert child.stdin is not None and child.stdout is not None
    try:
        child.stdin.write(json.dumps(request) + "\n")
        child.stdin.flush()
        line = child.stdout.readline()
    except (OSError, ValueError) as exc:
        line = ""
        reason = str(exc)
    else:
        reason = f"exit status {child.poll()}"
    if not line:
        raise FormatError(f"{request['path']}: the .vdb writer process (pid {child.pid}) ended before "
                          f"answering ({reason})")
    answer: dict[str, Any] = json.loads(line)
    if not answer.get("ok"):
        raise FormatError(f"{request['path']}: writing the VDB failed in the writer process (pid {child.pid}): "
                          f"{answer.get('error', 'no message')}")
    return answer


def _write_here(path: str, block: np.ndarray, air: float, options: dict[str, Any]) -> None:
    from haarvol.io.exports.openvdb import write_vdb

    grid = np.maximum(block - np.float64(air), 0.0).astype(np.float32)
    write_vdb(path, grid, **options)


def serve(requests: IO[str], answers: IO[str]) -> None:
    """The child's loop: one JSON request a line, one JSON answer a line, until end of input."""
    from haarvol.io.exports.openvdb import optional_openvdb, write_vdb

    optional_openvdb()                           # before "ready": the first write pays nothing more
    answers.write(json.dumps({"ready": True, "pid": os.getpid()}) + "\n")
    answers.flush()
    for line in requests:
        began = time.perf_counter()
        try:
            request = json.loads(line)
            grid = np.load(request.pop("grid"), mmap_mode="r")
            path = request.pop("path")
            write_vdb(path, grid, **request)
            del grid
            answer: dict[str, Any] = {"ok": True, "pid": os.getpid(), "seconds": time.perf_counter() - began}
        except Exception as exc:  # noqa: BLE001 - every failure goes back as the answer
            answer = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "pid": os.getpid()}
        answers.write(json.dumps(answer) + "\n")
        answers.flush()


if __name__ == "__main__" and sys.argv[1:] == ["--serve"]:
    protocol = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)            # anything else printed (Python or C) goes to stderr, not into the answers
    serve(sys.stdin, protocol)

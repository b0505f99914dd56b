"""Every command, given what a user gets wrong, ends with one line on stderr and a
documented exit status (haarvol.cli.EXIT), never a Python traceback."""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from haarvol.cli import EXIT
from haarvol.cli.progress import stderr_progress
from haarvol.volume.phantom import shepp_logan

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"


def haarvol(*args: object, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert exe, "the console script 'haarvol' is not installed beside this Python"
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=timeout)


def assert_one_clear_line(result: subprocess.CompletedProcess[str], status: int, *words: str) -> None:
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == status, (result.returncode, result.stderr)
    for word in words:
        assert word in result.stderr, (word, result.stderr)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    target = tmp_path_factory.mktemp("errors") / "s.zarr"
    assert haarvol("encode", "phantom:24", target, "--levels", "2").returncode == 0
    return target


def unused_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def bad_invocations(tmp: Path, store: Path) -> list[tuple[list[object], int, str]]:
    """(arguments, expected status, a word the message must hold), for every command."""
    missing = tmp / "missing.nii"
    text = tmp / "notes.txt"
    text.write_text("not a volume")
    return [
        (["transform", missing], 2, "missing.nii"),
        (["transform", "phantom:24", "--levels", "99"], 2, "level"),
        (["info", missing], 2, "missing.nii"),
        (["info", text], 2, "notes.txt"),
        (["info", "s3://haarvol-no-such-bucket/x.zarr"], 2, "error"),
        (["convert", missing, tmp / "out.nii"], 2, "missing.nii"),
        (["convert", SAMPLE, tmp / "no-such-folder" / "out.nii"], 2, "no-such-folder"),
        (["convert", SAMPLE, tmp / "out.xyz"], 2, ".xyz"),
        (["encode", missing, tmp / "e.zarr"], 2, "missing.nii"),
        (["encode", SAMPLE, store], 2, "already exists"),
        (["encode", SAMPLE, text, "--overwrite"], 2, "not a haarvol store"),
        (["stream", tmp / "none.zarr"], 2, "none.zarr"),
        (["stream", store, "--level", "9"], 2, "level"),
        (["decode", store, "-o", tmp / "no-such-folder" / "d.nii"], 2, "no-such-folder"),
        (["decode", tmp / "none.zarr", "-o", tmp / "d.nii"], 2, "none.zarr"),
        (["serve", tmp / "none.zarr"], 2, "none.zarr"),
        (["verify", tmp / "none.zarr"], 2, "no such store"),
        (["verify", f"http://127.0.0.1:{unused_port()}/s.zarr"], 2, "cannot reach the store"),
        (["render", missing, "-o", tmp / "r.png"], 2, "missing.nii"),
        (["export", tmp / "none.zarr", "--level", "0", "--vdb", tmp / "vdb"], 2, "none.zarr"),
        (["export", store, "--level", "0"], 2, "nothing to export"),
    ]


def test_every_command_fails_with_one_clear_line(tmp_path: Path, store: Path) -> None:
    for args, status, word in bad_invocations(tmp_path, store):
        result = haarvol(*args)
        assert "Traceback" not in result.stderr, (args, result.stderr)
        assert result.returncode == status, (args, result.returncode, result.stderr)
        assert word in result.stderr or word in result.stdout, (args, word, result.stderr)


def test_argument_errors_are_argparse_usage_errors(store: Path) -> None:
    for args in (["encode"], ["stream", store, "--level", "x"], ["info", "--memory-budget", "lots", "a"],
                 ["stream", store, "--roi", "1:2"], ["no-such-command"]):
        assert_one_clear_line(haarvol(*args), 2, "usage:")


def test_a_busy_port_is_one_line(store: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        assert_one_clear_line(haarvol("serve", store, "--port", port), 2, f"127.0.0.1:{port}", "--port")


def test_serve_on_ipv6_loopback(store: Path) -> None:
    if not socket.has_ipv6:
        pytest.fail("this machine has no IPv6; the test needs ::1")
    with socket.socket(socket.AF_INET6) as probe:
        probe.bind(("::1", 0))
        port = probe.getsockname()[1]
    exe = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert exe
    server = subprocess.Popen([exe, "serve", str(store), "--host", "::1", "--port", str(port)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://[::1]:{port}/zarr.json", timeout=2) as answer:
                    assert answer.status == 200
                    break
            except OSError:
                assert time.monotonic() < deadline and server.poll() is None, "the server did not answer"
                time.sleep(0.2)
    finally:
        server.send_signal(signal.SIGINT)
        out, err = server.communicate(timeout=30)
    assert "Traceback" not in err and "warning" not in err, err
    assert f"http://[::1]:{port}/" in out


def test_a_broken_pipe_is_quiet(store: Path) -> None:
    exe = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert exe
    # `haarvol info --json STORE | head -c 10`: the reader leaves after ten bytes
    run = subprocess.run(f"'{exe}' info --json '{store}' | head -c 10; exit ${{PIPESTATUS[0]}}", shell=True,
                         executable="/bin/bash", capture_output=True, text=True, timeout=120)
    assert "Traceback" not in run.stderr and "BrokenPipe" not in run.stderr, run.stderr
    assert run.returncode in (EXIT["ok"], EXIT["broken pipe"]), run.returncode


def test_ctrl_c_during_encode_exits_130_with_the_resume_hint(tmp_path: Path) -> None:
    exe = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert exe
    np.save(tmp_path / "ct.npy", shepp_logan((256, 256, 256), noise_hu=10.0))  # 512 bricks: seconds to interrupt
    target = tmp_path / "ct.zarr"
    child = subprocess.Popen([exe, "encode", str(tmp_path / "ct.npy"), str(target), "--chunk", "16"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    bricks = target / ".haarvol-encode" / "bricks"
    # a brick is journaled (its entry renamed into place, not a temporary): there is work to resume
    while not (bricks.is_dir() and any(not p.name.startswith(".") for p in bricks.iterdir())):
        assert child.poll() is None and time.monotonic() < deadline, child.communicate()
        time.sleep(0.01)
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=60)
    if child.returncode == 0:
        pytest.fail("the encode finished before the interrupt; make the volume larger")
    assert "Traceback" not in err, err
    assert child.returncode == EXIT["interrupted"], (child.returncode, err)
    assert "interrupted" in err and "--resume" in err
    # serving the unfinished store works, with a warning that readers will refuse it
    server = subprocess.Popen([exe, "serve", str(target), "--port", "0"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    assert server.stdout is not None
    if "serving" not in server.stdout.readline():
        server.kill()
        pytest.fail(f"serve did not start: {server.communicate()}")
    server.send_signal(signal.SIGINT)
    _, served = server.communicate(timeout=30)
    assert "is incomplete" in served and "--resume" in served and "Traceback" not in served, served
    resumed = haarvol("encode", tmp_path / "ct.npy", target, "--chunk", "16", "--resume")
    assert resumed.returncode == 0, resumed.stderr


def test_a_tiny_memory_budget_is_raised_with_a_warning(tmp_path: Path) -> None:
    result = haarvol("info", SAMPLE, "--memory-budget", "1K")
    assert result.returncode == 0, result.stderr
    assert "warning: --memory-budget 1K is below the minimum; using 8M" in result.stderr


class _Log:
    def __init__(self) -> None:
        self.text = ""

    def write(self, text: str) -> None:
        self.text += text

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def test_progress_into_a_log_is_a_line_every_few_seconds() -> None:
    log, now = _Log(), [0.0]
    progress = stderr_progress("encode", 0, 100 << 20, stream=log, interval=5.0, clock=lambda: now[0])
    assert progress is not None
    for done in range(1, 11):
        now[0] = done * 1.0  # one step a second: a line at 5 s and at the end
        progress(done, 10)
    lines = log.text.splitlines()
    assert lines == ["encode: 50% (5/10), 5 s, 10.5 MB/s, ETA 5 s", "encode: 100% (10/10), 10 s, 10.5 MB/s"]
    assert "\r" not in log.text


def test_an_encode_that_cannot_start_leaves_nothing_behind(tmp_path: Path) -> None:
    """``--workers 2`` where dask.distributed cannot be imported: refused before any file
    is written, so a retry is not refused as an existing store."""
    np.save(tmp_path / "v.npy", shepp_logan((24, 24, 24)))
    argv = ["encode", str(tmp_path / "v.npy"), str(tmp_path / "s.zarr"), "--workers", "2"]
    script = ("import sys; sys.modules['dask.distributed'] = None  # as on a machine without it\n"
              f"from haarvol.cli import main; sys.exit(main({argv!r}))")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert_one_clear_line(result, 2, "needs dask.distributed", "pip install haarvol[dask]")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.npy"]
    assert haarvol("encode", tmp_path / "v.npy", tmp_path / "s.zarr").returncode == 0  # the retry is not refused


def test_a_reader_option_on_a_store_is_refused(store: Path, tmp_path: Path) -> None:
    """``--series`` chooses what to read from a volume file; a store already holds one."""
    assert_one_clear_line(haarvol("info", store, "--series", "3"), 2, "a store takes no --series")
    assert_one_clear_line(haarvol("render", store, "--series", "3", "-o", tmp_path / "r.png"), 2,
                          "a store takes no reader options")

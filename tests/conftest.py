"""Suite-wide policy: with HAARVOL_STRICT_SKIPS=1 (set by tests/run.sh, hence CI) a
skip is a failure unless the test is marked ``gpu``; every other dependency is
installed by the test command, so any other skip means a test silently did not run.
Also the runner of memory-measuring scripts in a fresh process (:func:`fresh_process`),
the editor of a store's root metadata (:func:`edit_root`), and Ctrl-C as a terminal
gives it (:func:`pytest_configure`)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest


def pytest_configure(config: pytest.Config) -> None:
    """SIGINT handled, not ignored, so that the children the tests press Ctrl-C on (``haarvol
    serve``, ``haarvol encode``) get it: a suite started in the background by a shell without
    job control (``./.ci/run &`` in a script) inherits SIGINT ignored, and so would they."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


# defined for every script fresh_process runs: the peak resident set so far (KiB) and
# VmHWM, the peak of this process's own address space, as a cross-check
_PEAK_HELPERS = textwrap.dedent(
    r'''
    import resource

    def rss_kib():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux

    def hwm_kib():
        try:
            with open("/proc/self/status") as handle:
                return int(handle.read().split("VmHWM:")[1].split()[0])
        except (OSError, IndexError, ValueError):
            return None
    '''
)


@pytest.fixture
def fresh_process(tmp_path: Path) -> Callable[..., dict]:
    """``run(script, *args, timeout=...)``: run ``script`` (Python source, with
    ``rss_kib()`` and ``hwm_kib()`` defined) in a fresh interpreter and return the JSON
    object its last output line holds.

    The interpreter is started through ``/bin/sh -c '"$0" "$@"; exit $?'``: the shell
    forks it (the trailing ``exit`` stops it from exec'ing the last command). Linux carries
    ``ru_maxrss`` across ``execve``, so a child that ``subprocess`` execs directly would
    report at least pytest's own peak; a child forked by a small shell starts from the
    shell's (about 1 MiB).
    """

    def run(script: str, *args: object, timeout: float = 600) -> dict:
        path = tmp_path / f"fresh-{len(list(tmp_path.glob('fresh-*.py')))}.py"
        path.write_text(_PEAK_HELPERS + textwrap.dedent(script))
        command = ["/bin/sh", "-c", '"$0" "$@"; exit $?', sys.executable, str(path), *map(str, args)]
        result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        assert result.returncode == 0, f"{path.name} {args} failed:\n{result.stdout}\n{result.stderr}"
        return json.loads(result.stdout.strip().splitlines()[-1])

    return run


@pytest.fixture
def edit_root() -> Callable[..., None]:
    """``edit(store, change, sealed=True)``: apply ``change`` to the ``haarvol`` attributes
    of the store's root ``zarr.json``. ``sealed``: the root checksum is computed again (a
    root another writer made consistently, naming the same manifests); False: the
    integrity fields are dropped (a store written before manifests)."""
    from haarvol.store.meta import INTEGRITY_FIELDS, canonical_hash

    def edit(store: Path, change: Callable[[dict], object], sealed: bool = True) -> None:
        root = Path(store) / "zarr.json"
        document = json.loads(root.read_text())
        attrs = document["attributes"]["haarvol"]
        change(attrs)
        if not sealed:
            for name in INTEGRITY_FIELDS:
                attrs.pop(name, None)
        elif "root_checksum" in attrs:
            attrs["root_checksum"] = canonical_hash({k: v for k, v in attrs.items() if k != "root_checksum"})
        root.write_text(json.dumps(document))

    return edit


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    report = outcome.get_result()
    strict = os.environ.get("HAARVOL_STRICT_SKIPS") == "1"
    if strict and report.skipped and item.get_closest_marker("gpu") is None:
        reason = report.longrepr[-1] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped without the gpu marker while HAARVOL_STRICT_SKIPS=1: {reason}"

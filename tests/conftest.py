"""Suite-wide policy: with HAARVOL_STRICT_SKIPS=1 (set by tests/run.sh, hence CI) a
skip is a failure unless the test is marked ``gpu``; every other dependency is
installed by the test command, so any other skip means a test silently did not run."""

from __future__ import annotations

import os

import pytest


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    report = outcome.get_result()
    strict = os.environ.get("HAARVOL_STRICT_SKIPS") == "1"
    if strict and report.skipped and item.get_closest_marker("gpu") is None:
        reason = report.longrepr[-1] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped without the gpu marker while HAARVOL_STRICT_SKIPS=1: {reason}"

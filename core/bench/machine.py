"""The machine a benchmark ran on, and how busy the rest of it was meanwhile."""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import os
import platform
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["cpu_model", "memory_total", "usable_cpus", "filesystem_of", "source_revision", "version", "Load",
           "machine_lines"]

REPO = Path(__file__).resolve().parents[2]


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def memory_total() -> str:
    try:
        return f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / (1 << 30):.1f} GiB"
    except (ValueError, OSError, AttributeError):
        return "unknown"


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity), else the logical CPUs."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def filesystem_of(path: str) -> str:
    """The filesystem holding ``path``, from /proc/mounts: benchmarks say where they wrote."""
    best, found = "", "unknown"
    try:
        with open("/proc/mounts") as handle:
            for line in handle:
                device, mount, kind = line.split()[:3]
                if (path == mount or path.startswith(mount.rstrip("/") + "/")) and len(mount) >= len(best):
                    best, found = mount, f"{kind} on {device} (mounted at {mount})"
    except OSError:
        pass
    return found


def source_revision() -> str:
    """The repository's commit, and whether tracked files differ from it (read-only git)."""
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "log", "-1", "--format=%h %s"], capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return f"commit {commit[:80]}" + (" (tracked files modified)" if dirty else "")


def version(distribution: str) -> str:
    """An installed distribution's version, without importing it (bpy takes seconds)."""
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _machine_busy() -> float:
    """Machine-wide busy CPU seconds so far, from /proc/stat (0 if unreadable)."""
    try:
        with open("/proc/stat") as handle:
            fields = [int(v) for v in handle.readline().split()[1:]]
    except (OSError, ValueError):
        return 0.0
    user, nice, system, _idle, _iowait, irq, softirq, steal = (fields + [0] * 8)[:8]
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def _own_cpu() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


class Load:
    """Other processes' CPU use during the run: they make every timing slower and noisier."""

    def __init__(self) -> None:
        self.load_start = os.getloadavg()
        self.busy0, self.own0 = _machine_busy(), _own_cpu()
        self.t0 = _dt.datetime.now(_dt.UTC)

    def line(self, elapsed: float) -> str:
        busy, own = _machine_busy() - self.busy0, _own_cpu() - self.own0
        capacity = elapsed * (os.cpu_count() or 1)
        others = max(0.0, busy - own)
        share = others / capacity if capacity else 0.0
        verdict = ("the machine was shared: timings are slower and noisier than on an idle one"
                   if share > 0.1 else "little other load")
        return (f"- Other load: load average {self.load_start[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at "
                f"the end; of {capacity:.0f} CPU-seconds, this run used {own:.0f} and other processes "
                f"{others:.0f} ({share:.0%}): {verdict}.")


def machine_lines(command: str) -> list[str]:
    import haarvol

    libs = ", ".join(f"{name} {version(name)}" for name in (
        "zarr", "numcodecs", "imagecodecs", "PyWavelets", "matplotlib", "moderngl", "dask", "distributed", "bpy"))
    return [
        "## Machine",
        "",
        f"- Command: `{command}`",
        f"- Date: {_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M:%S} UTC",
        f"- Platform: {platform.platform()} ({platform.machine()})",
        f"- CPU: {cpu_model()}; logical CPUs {os.cpu_count()} (usable {usable_cpus()}); memory {memory_total()}",
        f"- Python {platform.python_version()} ({platform.python_implementation()}), `{sys.executable}`",
        f"- numpy {np.__version__}; haarvol {haarvol.__version__} (compiled kernel: "
        f"{'yes' if haarvol.compiled_kernel_available() else 'no'}); {libs}",
        f"- haarvol source: {source_revision()}",
    ]


def child_figures(command: list[str], what: str, env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run a measuring child process (a fresh interpreter: its peak memory and imports are
    its own) and return the JSON object its last output line holds."""
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    if result.returncode != 0:
        raise RuntimeError(f"{what} child {command} failed:\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}")
    figures: dict[str, Any] = json.loads(result.stdout.strip().splitlines()[-1])
    return figures

"""What every benchmark report says about the machine, and how it is written."""

from __future__ import annotations

import os
import platform
from pathlib import Path

from haarvol.atomic import atomic_write_text

__all__ = ["cpu_model", "memory_total", "write_atomic"]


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


def write_atomic(path: str | Path, text: str) -> None:
    """Write the report under a temporary name beside ``path``, then rename it."""
    atomic_write_text(path, text)

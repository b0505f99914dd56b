"""Progress of long commands on stderr: a bar redrawn in place on a terminal, otherwise
(a log file, a pipe, CI) one line every few seconds with percent, MB/s and ETA, so the
log of a long job is never empty until the end."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import TextIO

from haarvol.volume.ops import Progress

LOG_INTERVAL_SECONDS = 5.0
_BAR_WIDTH = 30


def stderr_progress(label: str, min_total_bytes: int, total_bytes: int, *, stream: TextIO | None = None,
                    interval: float = LOG_INTERVAL_SECONDS, clock: Callable[[], float] = time.monotonic
                    ) -> Progress | None:
    """A ``progress(done, total)`` callback for a job over ``total_bytes`` bytes, or None for
    a job smaller than ``min_total_bytes`` (too short to need one). ``total_bytes`` <= 1:
    unknown, so no rate is shown."""
    if total_bytes < min_total_bytes:
        return None
    out = sys.stderr if stream is None else stream
    terminal = out.isatty()
    started = clock()
    last_line = started

    def show(done: int, total: int) -> None:
        nonlocal last_line
        now = clock()
        fraction = done / total if total else 1.0
        if terminal:
            filled = math.floor(_BAR_WIDTH * fraction)
            out.write(f"\r{label}: [{'#' * filled}{'.' * (_BAR_WIDTH - filled)}] {done}/{total}")
            if done == total:
                out.write("\n")
        elif done == total or now - last_line >= interval:
            last_line = now
            out.write(f"{label}: {100 * fraction:.0f}% ({done}/{total}){_rate(fraction, now - started, total_bytes)}\n")
        out.flush()

    return show


def _rate(fraction: float, seconds: float, total_bytes: int) -> str:
    if seconds <= 0:
        return ""
    text = f", {seconds:.0f} s"
    if total_bytes > 1:
        text += f", {fraction * total_bytes / seconds / 1e6:.1f} MB/s"
    if 0 < fraction < 1:
        text += f", ETA {seconds * (1 - fraction) / fraction:.0f} s"
    return text

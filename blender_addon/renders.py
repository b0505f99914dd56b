"""Render progress: Blender's render statistics (``render_stats``, which Cycles sends as
it samples) go to stderr at most once a second, and to the panel (``RENDERS.status``);
the end of a render is one line with its time."""

from __future__ import annotations

import sys
import time

EVERY_SECONDS = 1.0


class RenderProgress:
    """The render under way: its last statistics line and when it began."""

    def __init__(self) -> None:
        self.status = ""            # what the panel draws: empty while nothing renders
        self.began = 0.0
        self._told = 0.0

    def start(self) -> None:
        self.began = self._told = time.perf_counter()
        self.status = "render started"
        self._tell(self.status)

    def stats(self, line: str) -> None:
        self.status = line.split("|")[-1].strip() or line
        now = time.perf_counter()
        if now - self._told >= EVERY_SECONDS:
            self._told = now
            self._tell(self.status)

    def end(self, how: str) -> None:
        self._tell(f"render {how}")
        self.status = ""

    def _tell(self, text: str) -> None:
        print(f"HaarVol render: {text} ({time.perf_counter() - self.began:.1f} s)", file=sys.stderr, flush=True)


RENDERS = RenderProgress()

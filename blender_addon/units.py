"""Units: the pieces of showing a level that a session runs inside its time slices."""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable


class UnitKind(enum.StrEnum):
    """What a unit does; the value names the timing it adds to (:class:`..session.LevelTiming`)."""

    EXPORT = "export"    # files, textures: no Blender data touched, so it may run in a worker thread
    STAGE = "stage"      # Blender data no object shows yet (main thread, bounded, one per slice at most)
    LOAD = "load"        # changes the scene: main thread, the level's swap


class Unit:
    """One piece of showing a level. Once the first ``LOAD`` unit of a level has run, the
    level's remaining load units always run, so a cancel never leaves half a level.
    ``work``: what the unit handles (pixels, voxels; 0 unknown), for the session's record
    of the work each timer call did."""

    def __init__(self, fn: Callable[[], None], kind: UnitKind, work: int = 0) -> None:
        self.fn, self.kind, self.work = fn, kind, int(work)
        self.thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.started = 0.0
        self.seconds = 0.0

    def __call__(self, threads: bool = False) -> bool:
        """Run (or poll) the unit; True once it is done."""
        if self.kind is not UnitKind.EXPORT or not threads:
            began = time.perf_counter()
            self.fn()
            self.seconds = time.perf_counter() - began
            return True
        if self.thread is None:
            self.started = time.perf_counter()
            self.thread = threading.Thread(target=self._work, name="haarvol-export", daemon=True)
            self.thread.start()
        self.thread.join(0.005)
        if self.thread.is_alive():
            return False
        if self.error is not None:
            raise self.error
        return True

    def _work(self) -> None:
        try:
            self.fn()
        except BaseException as exc:  # noqa: BLE001 - raised again on the main thread
            self.error = exc
        self.seconds = time.perf_counter() - self.started

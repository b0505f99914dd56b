"""Units: the pieces of showing a level that a session runs inside its time slices."""

from __future__ import annotations

import enum
import functools
import threading
import time
from collections.abc import Callable

from .targets.base import Step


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
        self.name = step_name(fn)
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


def step_name(fn: Callable[[], None]) -> str:
    """The name of the function a unit runs, through plan steps and partials: units of one
    name do the same work, at about one time per pixel or voxel."""
    inner: object = fn
    while True:
        if isinstance(inner, functools.partial):
            inner = inner.func
        elif isinstance(inner, Step):
            inner = inner.fn
        else:
            break
    return str(getattr(inner, "__qualname__", type(inner).__qualname__))


class UnitTimes:
    """How long the units of each name took lately, per pixel or voxel of their work: a
    timer call runs the next unit only if its estimate still fits the slice. (The last
    unit's time misjudges it: a material's 0.1 ms is followed by a page image's 10 ms.)"""

    DECAY = 0.75    # each later unit of a name forgets a quarter of a slow one before it

    def __init__(self) -> None:
        self._per_work: dict[str, float] = {}

    def record(self, unit: Unit) -> None:
        per_work = unit.seconds / max(unit.work, 1)
        self._per_work[unit.name] = max(per_work, self.DECAY * self._per_work.get(unit.name, 0.0))

    def estimate(self, unit: Unit) -> float | None:
        """Seconds ``unit`` may take; None before any unit of its name ran."""
        per_work = self._per_work.get(unit.name)
        return None if per_work is None else per_work * max(unit.work, 1)

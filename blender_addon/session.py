"""Streaming a store into the scene, in time slices: the one place that drives ``step()``.

A :class:`Session` takes one root object from where it is to a goal level: it encodes a
volume file into the cache first when needed, opens the store, asks for the region at
the goal level (:meth:`haarvol.stream.refine.HaarStore.request`) and refines coarse to fine
with ``Refinement.step()``; each level finer than the one shown becomes the units of
its target's :class:`.targets.base.LevelPlan` (file writes and texture packing, then the
level's Blender data staged off to the side in bounded pieces, then the swap).
:meth:`tick` does units until a time slice (~50 ms) is used up, or until the next unit,
as long as the last one, would overrun it, so the viewport stays interactive. Each
tick's length and the work of each unit it ran (pixels, voxels) are recorded
(:attr:`Session.slices`, :attr:`Session.tick_work`).

In the UI a ``bpy.app.timers`` callback, :func:`timer_tick`, ticks every running
session; scripts and tests call :func:`run` (the same ticks, back to back) or
:func:`timer_tick` themselves (timers never fire in ``bpy`` module mode). Cancelling
stops after the unit under way; the scene keeps the last level committed. An error
ends the session with a message (shown in the panel and status bar, and reported by
the operator watching the session) and leaves the scene at the last level committed.

A level's scene update (its ``LOAD`` units, a swap of what was staged) always runs to its
end within one tick, so nothing from outside (a cancel, the deletion of the object,
opening another .blend: all run between timer calls) ever meets half a level; what was
staged for a level abandoned before its swap is removed (the plan's ``discard``). Deleting the object ends its
session quietly; loading a file ends every session (:func:`clear`, from ``load_pre``).
The timer unregisters itself once no session runs.
"""

from __future__ import annotations

import enum
import math
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import bpy
import numpy as np
from mathutils import Matrix, Vector

from haarvol.errors import HaarvolError
from haarvol.scene.frames import root_matrix, volume_box_xyz
from haarvol.scene.levels import GoalKind, budget_level, goal_level, region_shapes
from haarvol.scene.sources import ensure_store, is_store
from haarvol.scene.views import ViewParams, roi_from_points_xyz
from haarvol.stream.refine import HaarStore, Refinement
from haarvol.stream.requests import LevelResult

from . import props
from .cache import remove_superseded, shared_cache
from .state import STATE
from .targets.objects import frame_to_world, remove_root
from .units import Unit, UnitKind
from .views import view_level

SLICE_SECONDS = 0.05


class SessionState(enum.StrEnum):
    STARTING = "starting"
    OPENING = "opening"          # the store opened and its coarsest level read once, in a worker thread
    ENCODING = "encoding"        # a volume file into the cache, in a worker thread
    REFINING = "refining"
    DONE = "done"
    CANCELLED = "cancelled"
    FAILED = "failed"


RUNNING = frozenset({SessionState.STARTING, SessionState.OPENING, SessionState.ENCODING, SessionState.REFINING})


@dataclass
class LevelTiming:
    level: int
    fetch: float = 0.0           # step()s that read chunks
    reconstruct: float = 0.0     # step()s that ran an inverse cycle
    export: float = 0.0          # the plan's prepare units (.vdb writes, texture packing)
    stage: float = 0.0           # its stage units (Blender data built off to the side)
    load: float = 0.0            # its commit units (the swap into the scene)
    bytes_fetched: int = 0
    committed_at: float = 0.0    # seconds since the session started


@dataclass
class Goal:
    """Where a session goes: ``kind`` (a :class:`haarvol.scene.levels.GoalKind` or its
    name), the level for ``LEVEL``, the view for ``AUTO``."""

    kind: GoalKind
    level: int | None = None
    view: ViewParams | None = None

    def __post_init__(self) -> None:
        self.kind = GoalKind(self.kind)      # scripts name it: Goal("level", 0)


@dataclass
class Session:
    root_name: str
    goal: Goal
    budget: int                          # bytes
    roi_object: str | None = None        # take the region from this object when opening
    created: bool = False                # the root is new: a failure before its first level removes it
    state: SessionState = SessionState.STARTING
    error: str = ""
    warning: str = ""
    progress: float = 0.0
    level_shown: int = -1
    level_goal: int | None = None
    bytes_fetched: int = 0
    started: float = field(default_factory=time.perf_counter)
    slices: list[float] = field(default_factory=list)             # seconds of each tick
    tick_work: list[list[tuple[str, int]]] = field(default_factory=list)   # per tick: (unit kind, work) done
    timings: dict[int, LevelTiming] = field(default_factory=dict)
    first_commit: float | None = None                             # seconds from start to the first level in the scene
    _encode_thread: threading.Thread | None = None
    _encode_result: list[Any] = field(default_factory=list)
    _refinement: Refinement | None = None
    _results: Iterator[LevelResult] | None = None
    _seen: LevelResult | None = None                              # the refinement's level last handed over
    _units: list[Unit] = field(default_factory=list)
    _discard: list[Callable[[], None]] = field(default_factory=list)   # removes the level staged, if abandoned
    _unit_level: int = -1
    _unit_files: list[str] = field(default_factory=list)          # the level's plan writes these
    _shown_before: set[str] = field(default_factory=set)          # the files shown when its plan was made
    _committing: bool = False
    _threads: bool = True
    _told: str = ""                                               # the progress line last written to stderr

    # -- state ------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self.state in RUNNING

    @property
    def root(self) -> Any:
        return bpy.data.objects.get(self.root_name)

    def status(self) -> str:
        if self.state is SessionState.FAILED:
            return f"failed: {self.error}"
        if self.state is SessionState.CANCELLED:
            return f"cancelled at level {self.level_shown}"
        if self.state is SessionState.ENCODING:
            return f"encoding into the cache: {self.progress * 100:.0f}%"
        if self.state is SessionState.OPENING:
            return "opening the store"
        goal = "" if self.level_goal is None else f" -> {self.level_goal}"
        return (f"level {self.level_shown if self.level_shown >= 0 else '-'}{goal}, {self.progress * 100:.0f}%, "
                f"{self.bytes_fetched / 1e6:.2f} MB")

    def cancel(self) -> None:
        """Stop after the unit under way (a level's scene update never spans ticks, so
        the scene shows the last level committed, whole)."""
        if not self.running:
            return
        self.state = SessionState.CANCELLED
        self._drop()

    def _drop(self) -> None:
        self._refinement = self._results = self._seen = None
        self._units = []
        discard, self._discard = self._discard, []
        for fn in discard:     # what a level abandoned before its swap had staged
            try:
                fn()
            except Exception:  # noqa: BLE001 - cleaning up must not hide why the session ended
                traceback.print_exc()

    def _fail(self, exc: BaseException) -> None:
        """End with ``exc`` as the message. A user's error (a bad file, a damaged store: a
        HaarvolError or OSError) is that one line; anything else is a bug, and its
        traceback goes to the console too. A root this session made and never showed
        a level in goes, with what it holds, so nothing half-made stays in the scene."""
        self.state = SessionState.FAILED
        user_error = isinstance(exc, (HaarvolError, OSError))
        self.error = str(exc) if user_error else f"{type(exc).__name__}: {exc}"
        if not user_error:
            traceback.print_exception(type(exc), exc, exc.__traceback__)
        root = self.root
        if root is not None and self.created and self.level_shown < 0:
            remove_root(root)
        elif root is not None:
            props.put(root, "error", self.error)
        self._drop()

    # -- driving -------------------------------------------------------------------

    def tick(self, seconds: float = SLICE_SECONDS, *, threads: bool = True) -> bool:
        """Work for about ``seconds`` (at least one unit); True while there is more.
        With ``threads``, encoding and file writes run in worker threads that the ticks
        poll, so one slice is never a whole file write."""
        began = time.perf_counter()
        self._threads = threads
        self.tick_work.append([])
        try:
            while self.running:
                # a commit begun goes on to its end: see the module's docstring
                unit_began = time.perf_counter()
                more = self._unit()
                self._tell()
                now = time.perf_counter()
                # stop when the slice is used up, or when the next unit would overrun it; a
                # commit, whose length is not known ahead, begins a call of its own
                starts_commit = not self._committing and bool(self._units) and self._units[0].kind is UnitKind.LOAD
                if not more or starts_commit or (now - began + self._next_takes(now - unit_began) >= seconds
                                                 and not self._committing):
                    break
        except Exception as exc:  # noqa: BLE001 - every error reaches the user as a message
            self._fail(exc)
        self._tell()
        self.slices.append(time.perf_counter() - began)
        return self.running

    def _next_takes(self, last: float) -> float:
        """Seconds the next piece of work may take: a staging unit's estimate from the units
        of its name so far (:class:`.units.UnitTimes`), else as long as the last piece."""
        if self._units and self._units[0].kind is UnitKind.STAGE:
            estimate = STATE.unit_times.estimate(self._units[0])
            if estimate is not None:
                return estimate
        return last

    def _tell(self) -> None:
        """Write the progress to stderr when it moved on: each tenth of an encode, each
        level in the scene, the end (a script's or ``blender -b``'s output shows the work).
        Called from the encoding thread too: it reads fields only."""
        if self.state is SessionState.ENCODING:
            self._say(f"encoding into the cache: {int(self.progress * 10) * 10}%")
        elif not self.running:
            self._say(self.status() if self.state is not SessionState.DONE else f"done at level {self.level_shown}")

    def _say(self, line: str) -> None:
        if line != self._told:
            self._told = line
            print(f"HaarVol {self.root_name}: {line} ({time.perf_counter() - self.started:.2f} s)", file=sys.stderr,
                  flush=True)

    def _unit(self) -> bool:
        """One unit of work; False when waiting on a worker thread (end the slice)."""
        root = self.root
        if root is None:  # deleted while streaming: nothing to show it in, no error
            self.state = SessionState.CANCELLED
            self.warning = f"the object {self.root_name!r} was deleted: streaming stopped"
            self._drop()
            STATE.sessions.pop(self.root_name, None)
            return False
        if self.state is SessionState.STARTING:
            self._start_encode(root, self._threads)
        elif self.state in (SessionState.ENCODING, SessionState.OPENING):
            return self._poll_encode(root)
        elif self._units:
            return self._run_unit(root)
        else:
            self._step(root)
        return True

    def _start_encode(self, root: Any, threads: bool) -> None:
        source = props.get_path(root, "store") or props.get_path(root, "source")
        self.level_shown = int(props.get(root, "level", -1))
        if source in STATE.stores:      # opened and read by an earlier session: nothing to wait for
            self._open(root, source)
            return
        cache = props.get_path(root, "store_cache") or shared_cache()   # here: bpy is for the main thread only

        def progress(done: int, total: int) -> None:   # in the worker thread: touches no bpy
            self.progress = done / max(1, total)
            self._tell()

        def warm(url: str) -> str:
            # the first read of a process imports its decoders and starts zarr's I/O (0.3-0.9 s
            # measured): done here, off the main thread, it is no timer call's
            store = STATE.store(url)
            store.read(int(store.levels))
            return url

        def work() -> None:
            try:
                url = source if is_store(source) else ensure_store(source, cache, progress=progress)
                self._encode_result.append(warm(url))
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread
                self._encode_result.append(exc)

        self.state = SessionState.OPENING if is_store(source) else SessionState.ENCODING

        if threads:
            self._encode_thread = threading.Thread(target=work, name="haarvol-encode", daemon=True)
            self._encode_thread.start()
        else:
            work()

    def _poll_encode(self, root: Any) -> bool:
        if not self._encode_result:
            if self._encode_thread is not None:
                self._encode_thread.join(0.02)
            return False
        result = self._encode_result.pop()
        if isinstance(result, BaseException):
            raise result
        props.put_path(root, "store", result)
        self._open(root, result)
        return True

    def _open(self, root: Any, url: str) -> None:
        store = STATE.store(url)
        self.state = SessionState.REFINING
        fresh = props.get(root, "levels") is None
        props.put_path(root, "store", url)
        props.put(root, "levels", int(store.levels))
        props.put(root, "shape", [int(n) for n in store.shape[:3]])
        props.put(root, "spacing", [float(s) for s in store.spacing])
        props.put(root, "dtype", str(store.meta.dtype))
        if fresh:
            low, high = volume_box_xyz(store.shape, store.spacing)
            props.put(root, "centre", [float(v) for v in (low + high) / 2.0])
            placement = root_matrix(store.geometry, store.shape, float(props.get(root, "size", 0.0)),
                                    bpy.context.scene.unit_settings.scale_length)
            root.matrix_world = Matrix.Translation(root.location) @ Matrix(placement.tolist())
            bpy.context.view_layer.update()
        if self.roi_object:
            obj = bpy.data.objects.get(self.roi_object)
            if obj is None:
                raise HaarvolError(f"the region object {self.roi_object!r} does not exist")
            to_frame = np.linalg.inv(np.array(frame_to_world(root)))
            corners = np.array([(to_frame @ np.array([*(obj.matrix_world @ Vector(c)), 1.0]))[:3]
                                for c in obj.bound_box])
            roi = roi_from_points_xyz(corners.tolist(), store.shape, store.spacing)
            flat = [v for pair in roi for v in pair]
            if flat != props.get(root, "roi"):
                props.put(root, "roi", flat)
                props.put(root, "level", -1)   # another region: start again from its preview
        if not props.get(root, "roi"):
            props.put(root, "roi", [v for n in store.shape[:3] for v in (0, int(n))])
        roi = props.get(root, "roi")
        lo, hi = tuple(roi[0::2]), tuple(roi[1::2])
        self.level_shown = int(props.get(root, "level", -1))
        goal = self._goal_level(root, store, lo, hi)
        self.level_goal = goal
        request = store.request(goal, roi=list(zip(lo, hi)))
        self._refinement = store.refine(request)
        self._results = iter(self._refinement)

    def _goal_level(self, root: Any, store: HaarStore, lo: tuple[int, ...], hi: tuple[int, ...]) -> int:
        """The level this session refines to (the root's region, level and view are set)."""
        levels = int(store.levels)
        target = props.target_of(root)
        shapes = region_shapes(lo, hi, [store.level_shape(k)[:3] for k in range(levels + 1)])
        memory = budget_level([target.level_bytes(root, shape) for shape in shapes], self.budget)
        view = view_level(root, self.goal.view) if self.goal.kind is GoalKind.AUTO and self.goal.view else None
        choice = goal_level(self.goal.kind, levels=levels, shown=self.level_shown, memory=memory,
                            budget=self.budget, level=self.goal.level, view=view)
        if choice.warning:
            self.warning = choice.warning
        return choice.level

    def _step(self, root: Any) -> None:
        refinement, results = self._refinement, self._results
        if refinement is None or results is None:
            self.state = SessionState.DONE
            return
        preview = self.goal.kind is GoalKind.PREVIEW
        if self.level_goal is not None and 0 <= self.level_shown <= self.level_goal and not preview:
            self.state = SessionState.DONE
            self._drop()
            return
        stats = refinement.store.reader.stats
        before = stats.chunks_read + stats.cache_hits
        t0 = time.perf_counter()
        report = refinement.step()
        spent = time.perf_counter() - t0
        self.progress = report.units_done / max(1, report.units_total)
        self.bytes_fetched = report.bytes_fetched
        fetched = stats.chunks_read + stats.cache_hits != before
        current = refinement.current
        level_working = (current.level - 1) if current is not None else refinement.store.levels
        if level_working >= 0:
            timing = self.timings.setdefault(level_working, LevelTiming(level_working))
            if fetched:
                timing.fetch += spent
            else:
                timing.reconstruct += spent
        if current is not None and current is not self._seen:
            self._seen = current
            result = next(results)  # hand the level over: the refinement forgets it
            finer = self.level_shown < 0 or result.level < self.level_shown or preview
            if finer and self.level_goal is not None and result.level >= self.level_goal:
                level_timing = self.timings.setdefault(result.level, LevelTiming(result.level))
                level_timing.bytes_fetched = result.bytes_fetched
                plan = props.target_of(root).plan(root, refinement.store, result)
                if not plan.commit:
                    raise HaarvolError(f"target {props.get(root, 'target')}: its plan of level {result.level} "
                                       "commits nothing to the scene")
                self._units = ([Unit(fn, UnitKind.EXPORT, getattr(fn, "work", 0)) for fn in plan.prepare] +
                               [Unit(fn, UnitKind.STAGE, getattr(fn, "work", 0)) for fn in plan.stage] +
                               [Unit(fn, UnitKind.LOAD, getattr(fn, "work", 0)) for fn in plan.commit])
                self._discard = list(plan.discard)
                self._unit_level = result.level
                self._unit_files = list(plan.files)
                self._shown_before = props.target_of(root).files_in_use(root)
        if report.done and not self._units:
            self.state = SessionState.DONE
            self._drop()

    def _run_unit(self, root: Any) -> bool:
        unit = self._units[0]
        if not unit(self._threads):
            return False
        self._units.pop(0)
        if unit.kind is UnitKind.STAGE:
            STATE.unit_times.record(unit)
        if self.tick_work:
            self.tick_work[-1].append((unit.kind.value, unit.work))
        timing = self.timings.setdefault(self._unit_level, LevelTiming(self._unit_level))
        setattr(timing, unit.kind.value, getattr(timing, unit.kind.value) + unit.seconds)
        if unit.kind is UnitKind.LOAD:
            self._committing = True
            if not self._units:     # the level is in the scene
                self._committed(root, timing)
        return True

    def _committed(self, root: Any, timing: LevelTiming) -> None:
        """The last commit unit of a level ran: the root shows that level now, and the
        level files it replaced go (:func:`.cache.remove_superseded`)."""
        self._committing = False
        self._discard = []      # swapped in: what was staged is the scene's now
        STATE.written.update(self._unit_files)
        remove_superseded(self._shown_before)
        timing.committed_at = time.perf_counter() - self.started
        if self.first_commit is None:
            self.first_commit = timing.committed_at
        self.level_shown = self._unit_level
        self._say(f"level {self.level_shown} in the scene")
        props.put(root, "level", int(self._unit_level))
        props.drop(root, "error")
        if self.level_goal is not None and self.level_shown <= self.level_goal:
            self.state = SessionState.DONE
            self._drop()


# --- the sessions and the timer ---------------------------------------------------------


def start(root: Any, goal: Goal, *, budget: int, roi_object: str | None = None, use_timer: bool = True,
          created: bool = False) -> Session:
    """A new session for ``root`` (cancelling one already running there); ``created``: the
    root was made for it (see :meth:`Session._fail`)."""
    old = get(root.name)
    if old is not None and old.running:
        old.cancel()
    session = Session(root.name, goal, int(budget), roi_object, created)
    STATE.sessions[root.name] = session
    if use_timer and not bpy.app.timers.is_registered(timer_tick):
        bpy.app.timers.register(timer_tick, first_interval=0.0)
    return session


def run(session: Session, *, slice_seconds: float = math.inf) -> Session:
    """Drive ``session`` to its end here and now (scripts, ``blender -b``, tests)."""
    while session.tick(slice_seconds, threads=False):
        pass
    return session


def timer_tick() -> float | None:
    """The ``bpy.app.timers`` callback: one slice of every running session; called
    again soon while any runs, unregistered (None) when all are done."""
    busy = False
    for session in running():
        busy = session.tick(SLICE_SECONDS) or busy
    _redraw()
    if busy:
        return 0.0
    _stop_timer()  # as returning None does, and for callers that are not the timer system
    return None


def _stop_timer() -> None:
    if bpy.app.timers.is_registered(timer_tick):
        bpy.app.timers.unregister(timer_tick)


def _redraw() -> None:
    wm = getattr(bpy.context, "window_manager", None)
    if wm is None:
        return
    for window in wm.windows:
        screen = window.screen
        if screen is None:
            continue
        for area in screen.areas:
            if area.type in ("VIEW_3D", "STATUSBAR", "PROPERTIES"):
                area.tag_redraw()


def get(root_name: str) -> Session | None:
    session = STATE.sessions.get(root_name)
    return session if isinstance(session, Session) else None


def running() -> list[Session]:
    return [s for s in STATE.running() if isinstance(s, Session)]


def cancel_all() -> int:
    count = STATE.cancel_all()
    _stop_timer()
    return count


def clear() -> None:
    """End every session and forget them (another file is opened, the add-on goes)."""
    STATE.clear()
    _stop_timer()

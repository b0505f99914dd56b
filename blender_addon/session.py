"""Streaming a store into the scene, in time slices: the one place that drives ``step()``.

A :class:`Session` takes one root object from where it is to a goal level: it encodes a
volume file into the cache first when needed, opens the store, asks for the region at
the goal level (:meth:`haarvol.stream.refine.HaarStore.request`) and refines coarse to fine
with ``Refinement.step()``; each level finer than the one shown becomes a list of
units from the target (file writes, texture packing, then one commit). :meth:`tick`
does units until a time slice (~50 ms) is used up, so the viewport stays interactive.

In the UI a ``bpy.app.timers`` callback, :func:`timer_tick`, ticks every running
session; scripts and tests call :func:`run` (the same ticks, back to back) or
:func:`timer_tick` themselves (timers never fire in ``bpy`` module mode). Cancelling
stops after the unit under way; the scene keeps the last level committed. An error
ends the session with a message (shown in the panel and status bar, and reported by
the operator watching the session) and leaves the scene at the last level committed.

A level's scene update (its "load" units) always runs to its end within one tick, so
nothing from outside (a cancel, the deletion of the object, opening another .blend:
all run between timer calls) ever meets half a level. Deleting the object ends its
session quietly; loading a file ends every session (:func:`clear`, from ``load_pre``).
The timer unregisters itself once no session runs.
"""

from __future__ import annotations

import math
import threading
import time
import traceback
from dataclasses import dataclass, field

import bpy
import haarvol
import numpy as np
from haarvol.errors import HaarvolError
from haarvol.scene.frames import fit_scale, level_box_xyz, volume_box_xyz
from haarvol.scene.limits import planes_bytes
from haarvol.scene.sources import ensure_store, is_store
from haarvol.scene.views import automatic_level, level_for_memory, level_for_view, roi_from_points_xyz

from . import props
from .targets import frame_to_world, planes, volume

SLICE_SECONDS = 0.05
TARGETS = {volume.KIND: volume, planes.KIND: planes}

_sessions: dict[str, "Session"] = {}
_stores: dict[str, object] = {}


def open_store(url: str):
    store = _stores.get(url)
    if store is None:
        store = _stores[url] = haarvol.open(url)
    return store


@dataclass
class LevelTiming:
    level: int
    fetch: float = 0.0           # step()s that read chunks
    reconstruct: float = 0.0     # step()s that ran an inverse cycle
    export: float = 0.0          # .vdb writes / texture packing
    load: float = 0.0            # the commit into Blender
    bytes_fetched: int = 0
    committed_at: float = 0.0    # seconds since the session started


@dataclass
class Goal:
    kind: str                    # "preview", "one" (one level finer), "level", "auto"
    level: int | None = None
    view: object = None          # haarvol.scene.views.ViewParams for "auto"


@dataclass
class Session:
    root_name: str
    goal: Goal
    budget: int                          # bytes
    roi_object: str | None = None        # take the region from this object when opening
    state: str = "starting"              # encoding, refining, done, cancelled, failed
    error: str = ""
    warning: str = ""
    progress: float = 0.0
    level_shown: int = -1
    level_goal: int | None = None
    bytes_fetched: int = 0
    started: float = field(default_factory=time.perf_counter)
    slices: list = field(default_factory=list)       # seconds of each tick
    timings: dict = field(default_factory=dict)      # level -> LevelTiming
    first_commit: float | None = None                # seconds from start to the first level in the scene
    _encode_thread: threading.Thread | None = None
    _encode_result: list = field(default_factory=list)
    _store: object = None
    _refinement: object = None
    _results: object = None
    _seen: object = None
    _units: list = field(default_factory=list)
    _unit_level: int | None = None
    _committing: bool = False
    _threads: bool = True

    # -- state ------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self.state in ("starting", "encoding", "refining")

    @property
    def root(self):
        return bpy.data.objects.get(self.root_name)

    def status(self) -> str:
        if self.state == "failed":
            return f"failed: {self.error}"
        if self.state == "cancelled":
            return f"cancelled at level {self.level_shown}"
        if self.state == "encoding":
            return f"encoding into the cache: {self.progress * 100:.0f}%"
        goal = "" if self.level_goal is None else f" -> {self.level_goal}"
        return (f"level {self.level_shown if self.level_shown >= 0 else '-'}{goal}, {self.progress * 100:.0f}%, "
                f"{self.bytes_fetched / 1e6:.2f} MB")

    def cancel(self) -> None:
        """Stop after the unit under way (a level's scene update never spans ticks, so
        the scene shows the last level committed, whole)."""
        if not self.running:
            return
        self.state = "cancelled"
        self._drop()

    def _drop(self) -> None:
        self._refinement = self._results = self._seen = None
        self._units = []

    def _fail(self, exc: BaseException) -> None:
        self.state = "failed"
        self.error = str(exc) if isinstance(exc, (HaarvolError, OSError)) else f"{type(exc).__name__}: {exc}"
        traceback.print_exception(type(exc), exc, exc.__traceback__)
        root = self.root
        if root is not None:
            root["haarvol_error"] = self.error
        self._drop()

    # -- driving -------------------------------------------------------------------

    def tick(self, seconds: float = SLICE_SECONDS, *, threads: bool = True) -> bool:
        """Work for about ``seconds`` (at least one unit); True while there is more.
        With ``threads``, encoding and file writes run in worker threads that the ticks
        poll, so one slice is never a whole file write."""
        began = time.perf_counter()
        self._threads = threads
        try:
            while self.running:
                # a commit begun goes on to its end: see the module's docstring
                if not self._unit() or (time.perf_counter() - began >= seconds and not self._committing):
                    break
        except Exception as exc:  # noqa: BLE001 - every error reaches the user as a message
            self._fail(exc)
        self.slices.append(time.perf_counter() - began)
        return self.running

    def _unit(self) -> bool:
        """One unit of work; False when waiting on a worker thread (end the slice)."""
        root = self.root
        if root is None:  # deleted while streaming: nothing to show it in, no error
            self.state = "cancelled"
            self.warning = f"the object {self.root_name!r} was deleted: streaming stopped"
            self._drop()
            _sessions.pop(self.root_name, None)
            return False
        if self.state == "starting":
            self._start_encode(root, self._threads)
        elif self.state == "encoding":
            return self._poll_encode(root)
        elif self._units:
            return self._run_unit(root)
        else:
            self._step(root)
        return True

    def _start_encode(self, root, threads: bool) -> None:
        source = str(props.get(root, "store") or root[props.ROOT])
        if is_store(source):
            self._open(root, source)
            return
        self.state = "encoding"
        cache = props.get(root, "cache")

        def progress(done: int, total: int) -> None:
            self.progress = done / max(1, total)

        def work() -> None:
            try:
                self._encode_result.append(ensure_store(source, cache, progress=progress))
            except BaseException as exc:  # noqa: BLE001 - handed to the main thread
                self._encode_result.append(exc)

        if threads:
            self._encode_thread = threading.Thread(target=work, name="haarvol-encode", daemon=True)
            self._encode_thread.start()
        else:
            work()

    def _poll_encode(self, root) -> bool:
        if not self._encode_result:
            if self._encode_thread is not None:
                self._encode_thread.join(0.02)
            return False
        result = self._encode_result.pop()
        if isinstance(result, BaseException):
            raise result
        props.put(root, "store", result)
        self._open(root, result)
        return True

    def _open(self, root, url: str) -> None:
        store = open_store(url)
        self._store = store
        self.state = "refining"
        fresh = props.get(root, "levels") is None
        props.put(root, "store", url)
        props.put(root, "levels", int(store.levels))
        props.put(root, "shape", [int(n) for n in store.shape[:3]])
        props.put(root, "spacing", [float(s) for s in store.spacing])
        props.put(root, "dtype", str(store.meta.dtype))
        if fresh:
            low, high = volume_box_xyz(store.shape, store.spacing)
            props.put(root, "centre", [float(v) for v in (low + high) / 2.0])
            scale = fit_scale(store.shape, store.spacing, float(root.get("haarvol_size", 0.0)))
            root.scale = (scale, scale, scale)
            bpy.context.view_layer.update()
        if self.roi_object:
            obj = bpy.data.objects.get(self.roi_object)
            if obj is None:
                raise HaarvolError(f"the region object {self.roi_object!r} does not exist")
            to_frame = np.linalg.inv(np.array(frame_to_world(root)))
            corners = np.array([(to_frame @ np.array([*(obj.matrix_world @ _vec(c)), 1.0]))[:3]
                                for c in obj.bound_box])
            roi = roi_from_points_xyz(corners, store.shape, store.spacing)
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

    def _goal_level(self, root, store, lo, hi) -> int:
        levels = store.levels
        shapes = [store.level_shape(k)[:3] for k in range(levels + 1)]
        target = props.get(root, "target", "VOLUME")
        if target == planes.KIND:
            axes = planes.stack_axes(root)
            fits = [k for k in range(levels + 1)
                    if planes_bytes([b - a for a, b in zip(*_level_box(lo, hi, k, shapes[k]))], axes) <= self.budget]
            memory = fits[0] if fits else levels
        else:
            memory = level_for_memory(lo, hi, levels, shapes, self.budget)
        shown = self.level_shown
        if self.goal.kind == "preview":
            wanted = levels
        elif self.goal.kind == "one":
            wanted = (shown if shown >= 0 else levels + 1) - 1
        elif self.goal.kind == "auto":
            low, high = level_box_xyz(_sub(hi, lo), store.spacing, 0, lo)
            view_level = level_for_view(self.goal.view, np.array(frame_to_world(root)), store.spacing, levels,
                                        low, high)
            wanted = automatic_level(view_level, memory)
        else:
            wanted = int(self.goal.level if self.goal.level is not None else 0)
        wanted = max(0, min(levels, wanted))
        if wanted < memory:
            mib = self.budget / (1 << 20)
            self.warning = (f"level {wanted} of this region is over the memory budget "
                            f"({mib:.0f} MiB): level {memory} instead" if mib >= 10 else
                            f"level {wanted} of this region is over the memory budget "
                            f"({mib:.2g} MiB): level {memory} instead")
            wanted = memory
        if shown >= 0 and wanted >= shown and self.goal.kind != "preview":
            wanted = shown       # nothing finer needed: the session ends without work
        return wanted

    def _step(self, root) -> None:
        refinement = self._refinement
        if refinement is None:
            self.state = "done"
            return
        if self.level_goal is not None and 0 <= self.level_shown <= self.level_goal and self.goal.kind != "preview":
            self.state = "done"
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
            result = next(self._results)      # hand the level over: the refinement forgets it
            finer = self.level_shown < 0 or result.level < self.level_shown or self.goal.kind == "preview"
            if finer and result.level >= self.level_goal:
                level_timing = self.timings.setdefault(result.level, LevelTiming(result.level))
                level_timing.bytes_fetched = result.bytes_fetched
                module = TARGETS[props.get(root, "target", "VOLUME")]
                self._units, _ = module.plan(root, refinement.store, result, bpy.context)
                self._unit_level = result.level
        if report.done and not self._units:
            self.state = "done"
            self._drop()

    def _run_unit(self, root) -> bool:
        unit = self._units[0]
        if not unit(self._threads):
            return False
        self._units.pop(0)
        timing = self.timings.setdefault(self._unit_level, LevelTiming(self._unit_level))
        setattr(timing, unit.kind, getattr(timing, unit.kind) + unit.seconds)
        if unit.kind == "load":
            self._committing = True
        if unit.kind == "load" and not self._units:     # the level is in the scene
            self._committing = False
            timing.committed_at = time.perf_counter() - self.started
            if self.first_commit is None:
                self.first_commit = timing.committed_at
            self.level_shown = self._unit_level
            if "haarvol_error" in root.keys():
                del root["haarvol_error"]
            if self.level_shown <= self.level_goal:
                self.state = "done"
                self._drop()
        return True


def _vec(c):
    from mathutils import Vector

    return Vector(c)


def _sub(hi, lo):
    return tuple(b - a for a, b in zip(lo, hi))


def _level_box(lo, hi, level, shape):
    from haarvol.stream.lod import box_at_level

    return box_at_level(lo, hi, level, shape)


# --- the registry and the timer ---------------------------------------------------------


def start(root, goal: Goal, *, budget: int, roi_object: str | None = None, use_timer: bool = True) -> Session:
    """A new session for ``root`` (cancelling one already running there)."""
    old = _sessions.get(root.name)
    if old is not None and old.running:
        old.cancel()
    session = Session(root.name, goal, int(budget), roi_object)
    _sessions[root.name] = session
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
    for session in list(_sessions.values()):
        if session.running:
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
    return _sessions.get(root_name)


def running() -> list[Session]:
    return [s for s in _sessions.values() if s.running]


def cancel_all() -> int:
    count = 0
    for session in _sessions.values():
        if session.running:
            session.cancel()
            count += 1
    _stop_timer()
    return count


def clear() -> None:
    """End every session and forget them (another file is opened, the add-on goes)."""
    cancel_all()
    _sessions.clear()
    _stores.clear()

"""What a target is: the interface every way of showing a level in the scene implements.

A target turns a store's level into child objects of the root (an Empty holding the
custom properties, see :mod:`..props`). The session, operators, panel and settings only
ever call these hooks, through the registry (:mod:`.registry`); adding a target is one
class and one :func:`.registry.register_target` call, from this package or from outside.

The work of showing a level is a :class:`LevelPlan`: ``prepare`` callables that touch no
Blender data (file writes, texture packing: the session may run them in a worker thread),
``stage`` callables that build the level's Blender data off to the side (images, meshes,
volumes no object uses yet; main thread, each bounded so that a timer call stays within
its ~50 ms slice) and ``commit`` callables that swap the staged data in (cheap: pointers,
names). A level's commits always run to their end within one timer call, so a cancelled
or failed level leaves the previous one in place, whole; ``discard`` removes what was
staged when a level is abandoned before its commit.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

from haarvol.stream.refine import HaarStore
from haarvol.stream.requests import LevelResult


class TargetKind(enum.StrEnum):
    """The targets the add-on ships. Other targets register kinds of their own (any
    identifier that is not one of these)."""

    VOLUME = "VOLUME"
    PLANES = "PLANES"


class Step:
    """A callable unit of a plan with the size of its work (``work``: pixels or voxels it
    handles), which the session records per timer call. Plans may list plain callables
    too (work unknown)."""

    def __init__(self, fn: Callable[[], None], work: int = 0) -> None:
        self.fn, self.work = fn, int(work)

    def __call__(self) -> None:
        self.fn()


@dataclass
class LevelPlan:
    """The units of showing one level: ``prepare`` first (no Blender data), ``stage``
    (Blender data no object shows yet, main thread, one bounded piece per unit), then
    ``commit`` (the swap, main thread, never split across timer calls); ``discard``: run
    instead of the commit when the level is abandoned after staging began (removes what
    ``stage`` made); ``files``: the absolute paths of the files ``prepare`` writes (the
    session deletes them once a later level replaced them and nothing uses them)."""

    prepare: list[Callable[[], None]] = field(default_factory=list)
    commit: list[Callable[[], None]] = field(default_factory=list)
    files: list[str] = field(default_factory=list)   # what ``prepare`` writes: removed once superseded
    stage: list[Callable[[], None]] = field(default_factory=list)
    discard: list[Callable[[], None]] = field(default_factory=list)


class Target(abc.ABC):
    """One way of showing a level. Subclasses set ``kind`` and ``label`` and implement
    the abstract hooks; the others have defaults that do nothing."""

    kind: ClassVar[str]                      # the identifier in the panel's Target list and on the root
    label: ClassVar[str]                     # the name shown in that list
    description: ClassVar[str] = ""          # its tooltip
    # settings of this target: name -> a ``bpy.props`` property, added to the panel's
    # settings (``scene.haarvol.NAME``) while the target is registered, and copied to the
    # root (``haarvol_NAME``) on Load Preview
    properties: ClassVar[dict[str, Any]] = {}

    @abc.abstractmethod
    def level_bytes(self, root: Any, block_shape: tuple[int, int, int]) -> int:
        """The bytes a level block of ``block_shape`` (z, y, x) takes in the scene: what
        the memory budget is measured against."""

    @abc.abstractmethod
    def plan(self, root: Any, store: HaarStore, result: LevelResult) -> LevelPlan:
        """The work of showing ``result`` (a level of ``store``, the root's region) as the
        root's children."""

    @abc.abstractmethod
    def files_in_use(self, root: Any) -> set[str]:
        """The absolute paths of the files the root's children read (Clear Cache keeps them)."""

    def face_view(self, root: Any, forward_world: Any) -> None:  # noqa: B027 - optional: most targets ignore views
        """React to a view looking along ``forward_world`` (world xyz): the active 3D
        view, or the camera before a render."""

    def save_files(self, root: Any, folder: str) -> None:  # noqa: B027 - optional: files on disk already
        """Before the .blend is saved: put the level files the root's children need under
        ``folder`` (the root's levels folder), so the saved scene shows the level again."""

    def draw_settings(self, layout: Any, settings: Any) -> None:
        """Draw this target's settings in the panel (default: each of ``properties``)."""
        for name in self.properties:
            layout.prop(settings, name)

    def draw_root(self, layout: Any, root: Any) -> None:  # noqa: B027 - optional: nothing to offer
        """Draw what the panel offers for a root shown by this target (below its status)."""

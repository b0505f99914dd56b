"""The add-on's state in this Blender process, in one object: the sessions streaming into
the scene (by root name), the stores they opened (by URL) and what the panel knows of
each source it was given (by path).

None of it is saved with a .blend (the roots' custom properties are); opening another
file or disabling the add-on ends the sessions and closes the stores (:meth:`AddonState.clear`).
"""

from __future__ import annotations

from typing import Protocol

import bpy

import haarvol
from haarvol.errors import HaarvolError
from haarvol.scene.sources import SourceInfo, inspect_source
from haarvol.stream.refine import HaarStore

from .units import UnitTimes

NOT_INSPECTED = "not inspected yet: press Inspect Source"


class Stream(Protocol):
    """What the state needs of a session (:class:`..session.Session`)."""

    @property
    def running(self) -> bool: ...

    def cancel(self) -> None: ...


class AddonState:
    """Sessions, open stores and inspected sources."""

    def __init__(self) -> None:
        self.sessions: dict[str, Stream] = {}
        self.stores: dict[str, HaarStore] = {}
        self.sources: dict[str, SourceInfo | str] = {}     # the source's info, or why it could not be read
        # level files this process wrote that no saved .blend holds: only these are ever
        # deleted when superseded (a file found on disk may be another .blend's)
        self.written: set[str] = set()
        self.unit_times = UnitTimes()     # what the units took: how many fit a timer call

    def store(self, url: str) -> HaarStore:
        """The store at ``url``, opened once (its chunk cache serves every session)."""
        store = self.stores.get(url)
        if store is None:
            store = self.stores[url] = haarvol.open(url)
        return store

    def inspect(self, source: str, refresh: bool = False, compute: bool = True) -> SourceInfo | str | None:
        """The :class:`haarvol.scene.sources.SourceInfo` of a source (or the error text),
        read once; ``compute=False`` (the panel's draw) only looks at what was read: no
        file or network access while Blender draws. None: no source."""
        source = bpy.path.abspath(source) if source and "://" not in source else source
        if not source:
            return None
        if not compute and source not in self.sources:
            return NOT_INSPECTED
        if refresh or source not in self.sources:
            try:
                self.sources[source] = inspect_source(source)
            except (HaarvolError, OSError, ValueError) as exc:
                self.sources[source] = str(exc)
        return self.sources[source]

    def running(self) -> list[Stream]:
        return [s for s in self.sessions.values() if s.running]

    def cancel_all(self) -> int:
        """Cancel every running session; how many were running."""
        running = self.running()
        for session in running:
            session.cancel()
        return len(running)

    def clear(self) -> None:
        """End and forget every session, close the stores (another file is opened, the add-on goes)."""
        self.cancel_all()
        self.sessions.clear()
        self.stores.clear()
        self.written.clear()


STATE = AddonState()

"""The registry of targets: which kinds exist, the target of a kind, and the items of the
panel's Target list.

The add-on registers its own targets when it is enabled; another add-on or a script
registers more the same way::

    from bl_ext.user_default.haarvol.targets import base, registry   # blender_addon.targets from a checkout

    class Points(base.Target):
        kind, label = "POINTS", "Point cloud"
        ...

    registry.register_target(Points)      # the panel lists it; unregister_target(Points) removes it

Listeners (the panel's settings, :mod:`..props`) hear of every change, so a target's
``properties`` appear in and leave the settings with it; a listener that raises refuses
the target.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

from haarvol.errors import InvalidInputError

from .base import Target

T = TypeVar("T", bound=type[Target])
EnumItem = tuple[str, str, str, int]


class TargetRegistry:
    """Targets by kind, in the order registered."""

    def __init__(self) -> None:
        self._targets: dict[str, Target] = {}
        self._numbers: dict[str, int] = {}            # a kind keeps its enum number for the process
        # held here, and every list handed out before too: Blender keeps only pointers to the strings
        self._items: list[EnumItem] = []
        self._retired: list[list[EnumItem]] = []
        self._listeners: list[Callable[[], None]] = []

    def register(self, cls: T) -> T:
        """Add a target class (usable as a decorator); its kind and property names must be new."""
        kind = getattr(cls, "kind", "")
        if not isinstance(kind, str) or not kind.isidentifier():
            raise InvalidInputError(f"target {cls.__name__}: kind must be an identifier, got {kind!r}")
        if kind in self._targets:
            raise InvalidInputError(f"target {cls.__name__}: kind {kind!r} is registered already "
                                    f"(by {type(self._targets[kind]).__name__})")
        for other in self._targets.values():
            shared = sorted(set(cls.properties) & set(other.properties))
            if shared:
                raise InvalidInputError(f"target {cls.__name__}: settings {shared} are {type(other).__name__}'s")
        self._targets[kind] = cls()
        self._numbers.setdefault(kind, len(self._numbers))
        try:
            self._changed()
        except Exception:
            del self._targets[kind]     # a listener refused it (its settings clash): as before
            self._changed()
            raise
        return cls

    def unregister(self, kind: str | type[Target]) -> None:
        """Remove a target (by kind or class); a kind not registered is an error."""
        name = kind if isinstance(kind, str) else kind.kind
        if name not in self._targets:
            raise InvalidInputError(f"no target of kind {name!r} is registered (registered: {self.kinds()})")
        del self._targets[name]
        self._changed()

    def get(self, kind: str) -> Target:
        """The target of ``kind``."""
        target = self._targets.get(kind)
        if target is None:
            raise InvalidInputError(f"no target of kind {kind!r} is registered (registered: {self.kinds()})")
        return target

    def find(self, kind: str) -> Target | None:
        """The target of ``kind``, or None."""
        return self._targets.get(kind)

    def kinds(self) -> list[str]:
        return list(self._targets)

    def targets(self) -> list[Target]:
        return list(self._targets.values())

    def enum_items(self) -> list[EnumItem]:
        """The items of an ``EnumProperty`` listing the targets."""
        return self._items

    def add_listener(self, listener: Callable[[], None]) -> None:
        if listener not in self._listeners:
            self._listeners.append(listener)

    def remove_listener(self, listener: Callable[[], None]) -> None:
        if listener in self._listeners:
            self._listeners.remove(listener)

    def _changed(self) -> None:
        self._retired.append(self._items)
        self._items = [(t.kind, t.label, t.description, self._numbers[t.kind]) for t in self._targets.values()]
        for listener in list(self._listeners):
            listener()


REGISTRY = TargetRegistry()
register_target = REGISTRY.register
unregister_target = REGISTRY.unregister
target_for = REGISTRY.get

"""Which level a loaded volume goes to: the kinds of goal a refinement has, the finest
level a memory budget holds, and the level a goal asks for given the level shown.

A *target* (what a level becomes in a scene: a volume object, plane stacks...) says
how many bytes a block of a given shape takes there; :func:`region_shapes` gives the
region's block at every level and :func:`budget_level` the finest one that fits.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

from haarvol.errors import InvalidInputError
from haarvol.scene.views import automatic_level
from haarvol.stream.lod import box_at_level

MIB = 1 << 20


class GoalKind(enum.StrEnum):
    """What a refinement is asked to reach."""

    PREVIEW = "preview"     # the coarsest level, loaded again from scratch
    ONE = "one"             # one level finer than the one shown
    LEVEL = "level"         # a given level
    AUTO = "auto"           # what the view resolves


@dataclass(frozen=True)
class LevelChoice:
    """The level a goal leads to, and why it is not the one asked for (empty: it is)."""

    level: int
    warning: str = ""


def region_shapes(lo: Sequence[int], hi: Sequence[int], level_shapes: Sequence[Sequence[int]]
                  ) -> list[tuple[int, int, int]]:
    """The shape ``(z, y, x)`` of the region ``[lo, hi)`` (full-resolution voxels) at each
    level ``k``, ``level_shapes[k]`` being that level's shape."""
    out = []
    for level, shape in enumerate(level_shapes):
        a, b = box_at_level(lo, hi, level, shape[:3])
        z, y, x = (max(0, int(stop) - int(start)) for start, stop in zip(a, b))
        out.append((z, y, x))
    return out


def budget_level(level_bytes: Sequence[int], budget: int) -> int:
    """The finest level whose bytes (``level_bytes[k]`` for level ``k``, finest first)
    fit ``budget``; the coarsest when none does."""
    if budget < 1:
        raise InvalidInputError(f"the memory budget must be positive, got {budget} bytes")
    if not level_bytes:
        raise InvalidInputError("budget_level: expected the bytes of at least one level, got none")
    return next((k for k, size in enumerate(level_bytes) if size <= budget), len(level_bytes) - 1)


def goal_level(kind: GoalKind, *, levels: int, shown: int, memory: int, budget: int, level: int | None = None,
               view: int | None = None) -> LevelChoice:
    """The level a goal of ``kind`` refines to. ``shown``: the level in the scene (-1:
    none); ``memory``: the finest level the budget holds (:func:`budget_level`);
    ``level``: the goal's level (``LEVEL``); ``view``: what the view resolves (``AUTO``).
    Never finer than the budget allows (with a warning); never coarser than what is
    shown, except for a preview (which starts again)."""
    if kind is GoalKind.PREVIEW:
        wanted = levels
    elif kind is GoalKind.ONE:
        wanted = (shown if shown >= 0 else levels + 1) - 1
    elif kind is GoalKind.AUTO:
        if view is None:
            raise InvalidInputError("an automatic goal needs the level the view resolves, got none")
        wanted = automatic_level(view, memory)
    else:
        wanted = 0 if level is None else int(level)
    wanted = max(0, min(levels, wanted))
    warning = ""
    if wanted < memory:
        mib = budget / MIB
        warning = (f"level {wanted} of this region is over the memory budget "
                   f"({mib:.0f} MiB): level {memory} instead" if mib >= 10 else
                   f"level {wanted} of this region is over the memory budget ({mib:.2g} MiB): level {memory} instead")
        wanted = memory
    if shown >= 0 and wanted >= shown and kind is not GoalKind.PREVIEW:
        wanted = shown       # nothing finer needed: the refinement ends without work
    return LevelChoice(wanted, warning)

"""Level choice without Blender (haarvol.scene.levels): the region at each level, the
budget, and the level each kind of goal leads to."""

from __future__ import annotations

import math

import pytest

from haarvol.errors import InvalidInputError
from haarvol.scene.levels import GoalKind, LevelChoice, budget_level, goal_level, region_shapes
from haarvol.scene.limits import GRID_VOXEL_BYTES, planes_bytes
from haarvol.scene.views import level_for_memory

SHAPE = (20, 28, 36)
LEVELS = 3
SHAPES = [tuple(-(-n // (1 << k)) for n in SHAPE) for k in range(LEVELS + 1)]


def test_region_shapes_are_the_region_block_at_each_level() -> None:
    assert region_shapes((0, 0, 0), SHAPE, SHAPES) == SHAPES
    # a region starting on odd voxels covers the level voxels it touches
    assert region_shapes((3, 4, 5), (11, 12, 36), SHAPES) == [(8, 8, 31), (5, 4, 16), (3, 2, 8), (2, 2, 5)]


@pytest.mark.parametrize("budget", [1, 4, 100, 4 * 5 * 7 * 9, 4 * 5 * 7 * 9 - 1, 4 * 10 * 14 * 18, 10 ** 9])
def test_the_budget_level_of_grids_is_level_for_memory(budget: int) -> None:
    lo, hi = (0, 0, 0), SHAPE
    sizes = [GRID_VOXEL_BYTES * math.prod(s) for s in region_shapes(lo, hi, SHAPES)]
    assert budget_level(sizes, budget) == level_for_memory(lo, hi, LEVELS, SHAPES, budget)


def test_the_budget_level_is_the_finest_that_fits_else_the_coarsest() -> None:
    sizes = [planes_bytes(s) for s in SHAPES]
    assert sizes == sorted(sizes, reverse=True)
    assert budget_level(sizes, sizes[0]) == 0
    assert budget_level(sizes, sizes[0] - 1) == 1
    assert budget_level(sizes, sizes[2]) == 2
    assert budget_level(sizes, 1) == LEVELS           # nothing fits: the coarsest
    with pytest.raises(InvalidInputError, match="positive, got 0"):
        budget_level(sizes, 0)
    with pytest.raises(InvalidInputError, match="at least one level"):
        budget_level([], 100)


def choose(kind: GoalKind, shown: int, memory: int = 0, **goal: int) -> LevelChoice:
    return goal_level(kind, levels=LEVELS, shown=shown, memory=memory, budget=64 << 20, **goal)


def test_each_goal_kind_leads_to_its_level() -> None:
    assert choose(GoalKind.PREVIEW, -1) == LevelChoice(LEVELS)
    assert choose(GoalKind.PREVIEW, 0) == LevelChoice(LEVELS)            # a preview starts again
    assert choose(GoalKind.ONE, -1) == LevelChoice(LEVELS)               # nothing shown: the coarsest first
    assert choose(GoalKind.ONE, 2) == LevelChoice(1)
    assert choose(GoalKind.ONE, 0) == LevelChoice(0)                     # already at full resolution
    assert choose(GoalKind.LEVEL, 3, level=1) == LevelChoice(1)
    assert choose(GoalKind.LEVEL, 3, level=-4) == LevelChoice(0)         # clamped to the levels there are
    assert choose(GoalKind.LEVEL, 3, level=9) == LevelChoice(3)
    assert choose(GoalKind.LEVEL, 3) == LevelChoice(0)
    assert choose(GoalKind.AUTO, 3, view=1) == LevelChoice(1)


def test_no_goal_coarsens_what_is_shown() -> None:
    assert choose(GoalKind.LEVEL, 1, level=2) == LevelChoice(1)
    assert choose(GoalKind.AUTO, 1, view=3) == LevelChoice(1)


def test_the_budget_wins_with_a_warning() -> None:
    choice = choose(GoalKind.LEVEL, 3, memory=2, level=0)
    assert choice.level == 2
    assert choice.warning == "level 0 of this region is over the memory budget (64 MiB): level 2 instead"
    small = goal_level(GoalKind.ONE, levels=LEVELS, shown=2, memory=2, budget=2000)
    assert small.level == 2 and "(0.0019 MiB): level 2 instead" in small.warning
    # automatic mode takes the budget's level as what it can do, without a warning
    assert choose(GoalKind.AUTO, 3, memory=2, view=0) == LevelChoice(2)
    assert choose(GoalKind.LEVEL, 3, memory=1, level=1) == LevelChoice(1)     # fits: no warning


def test_an_automatic_goal_needs_the_view_level() -> None:
    with pytest.raises(InvalidInputError, match="view resolves"):
        choose(GoalKind.AUTO, 3)


def test_goal_kinds_read_from_their_names() -> None:
    assert [GoalKind(name) for name in ("preview", "one", "level", "auto")] == list(GoalKind)
    with pytest.raises(ValueError):
        GoalKind("finest")

"""What a reader asks of a store and what it gets back: requests, per-level results and
progress reports."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from numpy.typing import NDArray

from haarvol.errors import InvalidInputError
from haarvol.store.meta import LevelInfo


@dataclass(frozen=True)
class Request:
    """What a scene needs: a full-resolution box ``[lo, hi)``, channels, a target level."""

    level: int
    lo: tuple[int, int, int]
    hi: tuple[int, int, int]
    channels: tuple[int, ...] | None = None


@dataclass(frozen=True)
class LevelResult:
    """One refinement: the region at ``level`` and the figures of getting there."""

    level: int
    data: NDArray[Any]          # (z, y, x[, c]) in the source dtype (float64 in average mode)
    lo: tuple[int, int, int]    # the block's position at this level
    bytes_fetched: int          # cumulative, since the refinement started
    chunks_read: int
    seconds: float
    stored: LevelInfo           # the store's bytes and error figures for this level (whole volume)


@dataclass(frozen=True)
class StepReport:
    """Where a refinement stands after one :meth:`~haarvol.stream.refine.Refinement.step`."""

    done: bool
    level: int | None            # the level last completed
    units_done: int
    units_total: int
    bytes_fetched: int


def parse_roi(text: str) -> tuple[tuple[int, int], ...]:
    """``"z0:z1,y0:y1,x0:x1"`` (full-resolution voxels) -> ``((z0, z1), (y0, y1), (x0, x1))``."""
    try:
        parts = [tuple(int(v) for v in part.split(":")) for part in text.split(",")]
    except ValueError:
        raise InvalidInputError(f"roi {text!r}: expected z0:z1,y0:y1,x0:x1 (integers)") from None
    if len(parts) != 3 or any(len(p) != 2 or p[1] <= p[0] or p[0] < 0 for p in parts):
        raise InvalidInputError(f"roi {text!r}: expected z0:z1,y0:y1,x0:x1 with 0 <= start < stop")
    return tuple((a, b) for a, b in parts)

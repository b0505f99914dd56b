"""What a brick task is given (:class:`EncodeJob`) and gives back (:class:`BrickResult`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.metrics import ErrorSums
from haarvol.store.meta import StoreMeta
from haarvol.volume.stats import ValueStatsAccumulator


@dataclass(frozen=True)
class EncodeJob:
    """What every brick task needs: picklable, so it travels to Dask workers."""

    source: str
    store: str
    meta: StoreMeta
    fine: tuple[bool, ...]  # per level 1..L, then the approximation: written by bricks?
    budget: int
    reader_options: tuple[tuple[str, str | int], ...] = ()  # (name, value) for open_source, by name


@dataclass
class BrickResult:
    """What a brick leaves for the coordinator (and its journal entry): the coefficients of
    the coarse arrays, the error sums, the value statistics of its source voxels and, in a
    lossy store, the exceptions."""

    lo: tuple[int, ...]
    coarse: dict[tuple[int, str | None], NDArray[Any]] = field(default_factory=dict)
    partials: list[ErrorSums] = field(default_factory=list)  # per level 0..L
    # lossy stores: the brick's exceptions, (flat position in the volume, value bits) per column
    exceptions: NDArray[np.uint64] = field(default_factory=lambda: np.empty((2, 0), np.uint64))
    values: ValueStatsAccumulator | None = None  # None only before the brick was read

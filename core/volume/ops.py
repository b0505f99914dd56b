"""Whole-volume operations done slab by slab within a memory budget: statistics and
conversion between formats."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError
from haarvol.volume.geometry import Geometry, geometry_of
from haarvol.volume.paged import default_budget
from haarvol.volume.source import VolumeSource, iter_slabs

__all__ = ["ValueRange", "value_range", "convert", "Progress", "SLAB_BYTES", "streaming_budget"]

Progress = Callable[[int, int], None]

# the most a slab holds when slabs stream in file order (each byte read once): larger ones buy
# nothing but memory, and this size stays in the last-level cache for the reductions and under
# glibc's mmap threshold, so that each slab reuses the memory of the one before
SLAB_BYTES = 16 << 20


@dataclass(frozen=True)
class ValueRange:
    """Per-channel minimum and maximum over finite values, and the non-finite count."""

    minimum: tuple[float, ...]
    maximum: tuple[float, ...]
    non_finite: int


def _slab_bytes(budget: int | None, *, streaming: bool) -> int:
    """A quarter of the budget (room for the slab's decoded copy), at most :data:`SLAB_BYTES`
    when ``streaming``; slabs across the file order re-read the source once each, so they are
    as large as the budget allows."""
    quarter = max(1 << 20, (budget or default_budget()) // 4)
    return min(quarter, SLAB_BYTES) if streaming else quarter


def streaming_budget(budget: int | None) -> int:
    """The page-cache budget for a source or writer that one pass goes through in file order:
    it reuses only the pages at slab edges, so a larger cache would only hold memory."""
    return min(budget or default_budget(), 4 * SLAB_BYTES)


def _voxel_bytes(source: VolumeSource) -> int:
    return source.dtype.itemsize * source.channels


def value_range(source: VolumeSource, *, budget: int | None = None, progress: Progress | None = None) -> ValueRange:
    """Min and max per channel, reading the source once in file-order slabs of at most
    :data:`SLAB_BYTES` (as the source returns them: no reordering copy)."""
    axis = getattr(source, "slab_axis", 0)
    boxes = list(iter_slabs(source.shape, axis, _slab_bytes(budget, streaming=True), _voxel_bytes(source)))
    lows = np.full(source.channels, np.inf)
    highs = np.full(source.channels, -np.inf)
    non_finite = 0
    for done, (start, stop) in enumerate(boxes, start=1):
        slab = _in_memory_order(source.read_box(start, stop)).reshape(-1, source.channels)
        if slab.dtype.kind == "f":
            finite = np.isfinite(slab)
            non_finite += int(slab.size - finite.sum())
            slab = np.where(finite, slab, np.nan)
            with np.errstate(invalid="ignore"):
                low, high = np.nanmin(slab, axis=0), np.nanmax(slab, axis=0)
        else:
            low, high = slab.min(axis=0), slab.max(axis=0)
        lows = np.fmin(lows, low)
        highs = np.fmax(highs, high)
        if progress:
            progress(done, len(boxes))
    as_number = (lambda v: int(v)) if source.dtype.kind in "iu" else float
    return ValueRange(tuple(as_number(v) for v in lows), tuple(as_number(v) for v in highs), non_finite)


def _in_memory_order(box: NDArray[Any]) -> NDArray[Any]:
    """``box`` with its spatial axes in the order of its memory (a view): a file-order box seen
    in ``(z, y, x)`` is C-contiguous again, so that reshaping it copies nothing."""
    order = sorted(range(3), key=lambda axis: -abs(box.strides[axis]))
    return box.transpose(order + list(range(3, box.ndim)))


def convert(source: VolumeSource, destination: str | Path, *, budget: int | None = None,
            progress: Progress | None = None, source_paths: Sequence[str | Path] = (),
            geometry: Geometry | None = None) -> Path:
    """Copy ``source`` to ``destination`` (format by extension), slab by slab, with the world
    frame ``geometry`` (default: the source's, :func:`~haarvol.volume.geometry.geometry_of`);
    refuses a destination that is one of the source's files (``source.name`` and ``source_paths``)."""
    from haarvol.io.sources.writers import create_writer

    # the writer's pages are written once, in its file order: a streaming cache
    writer = create_writer(destination, tuple(source.shape), source.dtype, spacing=tuple(source.spacing),
                           budget=streaming_budget(budget), geometry=geometry or geometry_of(source))
    with writer:
        _refuse_writing_over_source([source.name, *source_paths], destination, writer.paths)
        streaming = getattr(source, "slab_axis", 0) == writer.slab_axis
        boxes = list(iter_slabs(source.shape, writer.slab_axis, _slab_bytes(budget, streaming=streaming),
                                _voxel_bytes(source)))
        for done, (start, stop) in enumerate(boxes, start=1):
            writer.write_box(start, source.read_box(start, stop))
            if progress:
                progress(done, len(boxes))
    return Path(destination)


def _refuse_writing_over_source(source_paths: Sequence[str | Path], destination: str | Path,
                                written: Sequence[Path]) -> None:
    """A conversion never rewrites its own source (``written`` are the files the writer
    makes): the writer would read the voxels it is replacing, and the user's file is theirs."""
    for path in written:
        for source_path in source_paths:
            if os.path.exists(path) and os.path.exists(source_path) and os.path.samefile(path, source_path):
                raise InvalidInputError(f"{destination}: would overwrite the source file {source_path}; "
                                        "write the conversion to another path")

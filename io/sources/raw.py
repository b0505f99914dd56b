"""Writing raw-layout volumes (VOL, raw + .hdr, .npy, .nii) box by box within a memory budget.

Data go to a temporary file beside the target through a :class:`PagedFile` (dirty pages
are written back when the budget is full); the target name appears only when the
writer is committed, so a failed or interrupted write leaves no half-written file. A text
sidecar (a ``.hdr``) is written, atomically too, after the data. :class:`AtomicWriter`
is that commit-or-abort life cycle, shared with the TIFF stack writer.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.atomic import atomic_path, atomic_write_text
from haarvol.errors import InvalidInputError
from haarvol.volume.paged import LocalFile, PagedFile
from haarvol.volume.source import RawLayout, RawVolume

__all__ = ["AtomicWriter", "RawVolumeWriter", "slab_ranges"]


class AtomicWriter:
    """A file written under a temporary name beside ``path`` and renamed over it by
    :meth:`commit`; as a context manager it commits on a clean exit and aborts (removing
    the temporary) on an error. Subclasses complete the file in :meth:`_finish` and add
    to ``_closers`` what holds it open, for an abort to close."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.paths: tuple[Path, ...] = (self.path,)
        self._closers: list[Callable[[], object]] = []
        self._atomic = atomic_path(self.path)
        self._temp = self._atomic.__enter__()
        self._open = True

    def _finish(self) -> None:
        """Complete the temporary file; an error aborts the write."""

    def commit(self) -> None:
        if not self._open:
            return
        try:
            self._finish()
        except BaseException as exc:
            self.abort(exc)
            raise
        self._open = False
        self._atomic.__exit__(None, None, None)

    def abort(self, exc: BaseException | None = None) -> None:
        if not self._open:
            return
        self._open = False
        for close in self._closers:
            with contextlib.suppress(OSError):
                close()
        error = exc or RuntimeError("aborted")
        with contextlib.suppress(type(error)):  # atomic_path re-raises what ended its block
            self._atomic.__exit__(type(error), error, error.__traceback__)

    def __enter__(self) -> AtomicWriter:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if exc is None:
            self.commit()
        else:
            self.abort(exc)


class RawVolumeWriter(AtomicWriter):
    """A :class:`~haarvol.io.sources.base.VolumeWriter` of a raw layout: ``write_box``
    voxels (unwritten ones are zero); ``sidecar`` (a path and its text) is written after
    the data."""

    def __init__(
        self,
        path: str | Path,
        layout: RawLayout,
        prefix: bytes,
        *,
        dtype: np.dtype[Any],
        channels: int,
        encode: Callable[[NDArray[Any]], NDArray[Any]] | None = None,
        budget: int | None = None,
        format: str = "raw",
        sidecar: tuple[Path, str] | None = None,
    ) -> None:
        if len(prefix) != layout.offset:
            raise InvalidInputError(f"prefix of {len(prefix)} bytes does not match offset {layout.offset}")
        super().__init__(path)
        try:
            file = LocalFile(self._temp, "w")
            self._closers.append(file.close)
            paged = PagedFile(file, budget=budget)
            paged.write(0, prefix)
        except BaseException as exc:
            self.abort(exc)
            raise
        self.volume = RawVolume(paged, layout, dtype=dtype, channels=channels, format=format, encode=encode)
        self.shape = self.volume.shape
        self.layout = layout
        self.slab_axis = layout.axes.index(0)  # the haarvol axis that is slowest in the file
        self._sidecar = sidecar
        self.paths = (self.path,) + ((sidecar[0],) if sidecar else ())

    def write_box(self, start: Sequence[int], data: NDArray[Any]) -> None:
        self.volume.write_box(start, data)

    def _finish(self) -> None:
        paged = self.volume.paged
        paged.flush()
        file = paged.file
        assert isinstance(file, LocalFile)
        file.truncate(self.layout.offset + self.layout.payload_bytes)  # unwritten voxels are zero
        file.close()

    def commit(self) -> None:
        was_open = self._open
        super().commit()
        if was_open and self._sidecar is not None:
            atomic_write_text(*self._sidecar)

    def __enter__(self) -> RawVolumeWriter:
        return self


def slab_ranges(length: int, slab: int) -> list[tuple[int, int]]:
    """``[start, stop)`` ranges of at most ``slab`` covering ``0..length``."""
    return [(start, min(start + slab, length)) for start in range(0, length, max(1, slab))]

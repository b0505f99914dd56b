"""Writing raw-layout volumes (VOL, raw + .hdr) box by box within a memory budget.

Data go to a temporary file beside the target through a :class:`PagedFile` (dirty pages
are written back when the budget is full); the target name appears only when the
writer is committed, so a failed or interrupted write leaves no half-written file.
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from haarvol.atomic import atomic_path
from haarvol.errors import InvalidInputError
from haarvol.volume.paged import LocalFile, PagedFile
from haarvol.volume.source import RawLayout, RawVolume

__all__ = ["RawVolumeWriter", "slab_ranges"]


class RawVolumeWriter:
    """A context manager: ``write_box`` voxels, committed on a clean exit."""

    def __init__(
        self,
        path: str | Path,
        layout: RawLayout,
        prefix: bytes,
        *,
        dtype: np.dtype,
        channels: int,
        encode: Callable[[np.ndarray], np.ndarray] | None = None,
        budget: int | None = None,
        format: str = "raw",
        after_commit: Callable[[], None] | None = None,
    ) -> None:
        if len(prefix) != layout.offset:
            raise InvalidInputError(f"prefix of {len(prefix)} bytes does not match offset {layout.offset}")
        self.path = Path(path)
        self._atomic = atomic_path(self.path)
        self._temp = self._atomic.__enter__()
        try:
            paged = PagedFile(LocalFile(self._temp, "w"), budget=budget)
            paged.write(0, prefix)
        except BaseException as exc:
            self._atomic.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self.volume = RawVolume(paged, layout, dtype=dtype, channels=channels, format=format, encode=encode)
        self.shape = self.volume.shape
        self.layout = layout
        self._after_commit = after_commit
        self._open = True

    def write_box(self, start: Sequence[int], data: np.ndarray) -> None:
        self.volume.write_box(start, data)

    def commit(self) -> None:
        if not self._open:
            return
        self._open = False
        paged = self.volume.paged
        paged.flush()
        file = paged.file
        assert isinstance(file, LocalFile)
        file.truncate(self.layout.offset + self.layout.payload_bytes)  # unwritten voxels are zero
        file.close()
        self._atomic.__exit__(None, None, None)
        if self._after_commit is not None:
            self._after_commit()

    def abort(self, exc: BaseException | None = None) -> None:
        if not self._open:
            return
        self._open = False
        with contextlib.suppress(OSError):
            self.volume.paged.file.close()
        error = exc or RuntimeError("aborted")
        with contextlib.suppress(type(error)):
            self._atomic.__exit__(type(error), error, error.__traceback__)

    def __enter__(self) -> RawVolumeWriter:
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        if exc is None:
            self.commit()
        else:
            self.abort(exc)


def slab_ranges(length: int, slab: int) -> list[tuple[int, int]]:
    """``[start, stop)`` ranges of at most ``slab`` covering ``0..length``."""
    return [(start, min(start + slab, length)) for start in range(0, length, max(1, slab))]

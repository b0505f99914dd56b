"""NumPy ``.npy`` files: read memory-mapped (the array is in haarvol's order already), written
box by box after a version 1.0 header. ``.npy`` has no spacing: it reads as ``(1, 1, 1)``;
writing one of a volume with a spacing or frame warns that they are dropped
(:mod:`haarvol.io.sources.writers`), and nothing is written beside it (docs/FORMATS.md)."""

from __future__ import annotations

from collections.abc import Sequence
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources.base import Format
from haarvol.io.sources.raw import RawVolumeWriter
from haarvol.volume.geometry import Geometry
from haarvol.volume.source import RawLayout

__all__ = ["NpySource", "open_npy", "create_npy", "FORMAT"]


class NpySource:
    """A ``.npy`` file as a source over its memory map. Boxes are copies, so that no view of
    the map outlives :meth:`close`, which drops it and so releases the file."""

    format = "npy"
    slab_axis = 0  # C order: z slabs are contiguous

    def __init__(self, path: Path, array: NDArray[Any]) -> None:
        if array.ndim not in (3, 4):
            raise InvalidInputError(f"{path}: expected a 3-D or 4-D array, found {array.ndim}-D")
        self.name = str(path)
        self.shape: tuple[int, ...] = tuple(array.shape)
        self.dtype = array.dtype
        self.channels = self.shape[3] if array.ndim == 4 else 1
        self.spacing = (1.0, 1.0, 1.0)  # .npy stores none
        self._array: NDArray[Any] | None = array

    def read_box(self, start: Sequence[int], stop: Sequence[int]) -> NDArray[Any]:
        if self._array is None:
            raise InvalidInputError(f"{self.name}: the .npy source is closed")
        return np.array(self._array[tuple(slice(a, b) for a, b in zip(start, stop))])

    def read_box_into(self, start: Sequence[int], stop: Sequence[int], out: NDArray[Any]) -> NDArray[Any]:
        if self._array is None:
            raise InvalidInputError(f"{self.name}: the .npy source is closed")
        np.copyto(out, self._array[tuple(slice(a, b) for a, b in zip(start, stop))])
        return out

    def close(self) -> None:
        self._array = None  # the last reference: the map and its file descriptor go with it


def open_npy(path: str | Path) -> NpySource:
    """Open a ``.npy`` file memory-mapped."""
    try:
        data = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise FormatError(f"{path}: not a readable .npy file: {exc}") from exc
    return NpySource(Path(path), data)


def create_npy(path: Path, shape: tuple[int, ...], dtype: np.dtype[Any], spacing: tuple[float, float, float],
               budget: int | None, geometry: Geometry) -> RawVolumeWriter:
    """A writer of a C-ordered ``.npy``; ``spacing`` and ``geometry`` are dropped (the format has neither)."""
    stream = BytesIO()
    # numpy.lib.format has no annotations
    descr = np.lib.format.dtype_to_descr(dtype)  # type: ignore[no-untyped-call]
    np.lib.format.write_array_header_1_0(  # type: ignore[no-untyped-call]
        stream, {"descr": descr, "fortran_order": False, "shape": tuple(shape)}
    )
    prefix = stream.getvalue()
    channels = shape[3] if len(shape) == 4 else 1
    layout = RawLayout(len(prefix), (shape[0], shape[1], shape[2]), (0, 1, 2), dtype, channels)
    return RawVolumeWriter(path, layout, prefix, dtype=dtype, channels=channels, budget=budget, format="npy")


FORMAT: Format = Format(
    name="npy", description="NumPy array", suffixes=(".npy",),
    open=lambda path, budget: open_npy(path), writer=create_npy, writes=(".npy",), keeps=(),
)

"""What a volume file format declares: the :class:`Format` record that each format module
fills in and :mod:`haarvol.io.sources.formats` keeps in its table, the
:class:`VolumeWriter` protocol that its writer (if any) follows, and
:func:`checked_spacing`, the one test of a spacing read from a file."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, HaarvolError, InvalidInputError
from haarvol.volume.geometry import Geometry
from haarvol.volume.source import VolumeSource

__all__ = ["Format", "VolumeWriter", "Opener", "WriterFactory", "checked_spacing", "integer_dtype_for"]

_INTEGER_DTYPES = tuple(np.dtype(t) for t in ("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8"))


def checked_spacing(values: object, where: str, error: type[HaarvolError] = FormatError
                    ) -> tuple[float, float, float]:
    """``values`` (a list or tuple) as three floats, if they are three finite real numbers > 0;
    else ``error`` (a FormatError for a file's field, an InvalidInputError for an argument)
    naming ``where`` and what was found. The order is the caller's: a reader checks its
    field in the order the file stores it."""
    items = values if isinstance(values, (list, tuple)) else ()
    spacing = [float(v) for v in items if isinstance(v, numbers.Real) and not isinstance(v, bool)]
    if len(items) != 3 or len(spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in spacing):
        raise error(f"{where}: expected three finite numbers > 0, found {values!r}")
    first, second, third = spacing
    return first, second, third


def integer_dtype_for(low: int, high: int) -> np.dtype[Any] | None:
    """The narrowest integer dtype that holds every integer in ``low..high`` (unsigned at
    equal size where ``low >= 0``), or None past 64 bits."""
    return next((t for t in _INTEGER_DTYPES if np.iinfo(t).min <= low and high <= np.iinfo(t).max), None)


class VolumeWriter(Protocol):
    """A volume being written: ``write_box`` voxels, committed on a clean exit of the
    ``with`` block, abandoned (nothing left at the target) on an error."""

    slab_axis: int                # the haarvol axis along which slabs are cheapest to write, in order
    paths: tuple[Path, ...]       # every file the committed writer creates or replaces

    def write_box(self, start: Sequence[int], data: NDArray[Any]) -> None: ...

    def __enter__(self) -> VolumeWriter: ...

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None: ...


# open(path, budget, **options): the lazy source; ``budget`` bounds the page cache of readers
# that have one; ``options`` are reader options, only ever some of those in ``Format.options``
Opener = Callable[..., VolumeSource]
# the value of a reader option (``series=3``, ``series="T1 axial"``)
ReaderOption = str | int
# writer(path, shape (z, y, x[, c]), dtype, spacing (dz, dy, dx), budget, geometry): ``geometry`` is the
# world frame to record, which a format without one (VOL, .npy, TIFF) drops
WriterFactory = Callable[[Path, tuple[int, ...], np.dtype[Any], tuple[float, float, float], int | None, Geometry],
                         VolumeWriter]


@dataclass(frozen=True)
class Format:
    """One readable volume format.

    A path is this format's when ``detect(path)`` says so (folders, magic numbers, names
    that are not files such as ``phantom:N``; it must be cheap and say False for a missing
    path), or else when its name ends with one of ``suffixes`` (lower case, compared
    case-insensitively). ``writer`` writes the suffixes in ``writes``; ``extra`` is the
    ``haarvol[...]`` pip extra whose backend the format needs; ``options`` names the reader
    options (keywords of :func:`~haarvol.io.sources.formats.open_source`, such as ``series``)
    that ``open`` takes as keywords after the path and budget. ``keeps`` says what of a
    volume's geometry its files hold besides the voxels: ``"spacing"`` and ``"frame"`` (the
    world orientation and origin); writing a volume whose geometry a format drops warns.
    """

    name: str
    description: str
    suffixes: tuple[str, ...]
    open: Opener
    detect: Callable[[Path], bool] | None = None
    writer: WriterFactory | None = None
    writes: tuple[str, ...] = ()
    extra: str | None = None
    options: tuple[str, ...] = ()
    keeps: tuple[str, ...] = ("spacing",)

    def __post_init__(self) -> None:
        where = f"format {self.name!r}"
        if not self.name or not self.description:
            raise InvalidInputError(f"{where}: name and description must not be empty")
        bad = [s for s in self.suffixes + self.writes if not s.startswith(".") or s != s.lower() or len(s) < 2]
        if bad:
            raise InvalidInputError(f"{where}: suffixes {bad} must be lower case and start with '.'")
        if not self.suffixes and self.detect is None:
            raise InvalidInputError(f"{where}: give suffixes or a detect function, or no path is ever this format")
        if (self.writer is not None) != bool(self.writes) or not set(self.writes) <= set(self.suffixes):
            raise InvalidInputError(f"{where}: writes {self.writes} must be some of the suffixes {self.suffixes}, "
                                    "given exactly when there is a writer")

    def suffix_of(self, path: Path, suffixes: Sequence[str] | None = None) -> str | None:
        """The longest of ``suffixes`` (default: all this format's) that ends ``path``'s name."""
        name = path.name.lower()
        return max((s for s in (self.suffixes if suffixes is None else suffixes) if name.endswith(s)),
                   key=len, default=None)

    @property
    def label(self) -> str:
        """The format as listings name it: its suffixes, description and extra."""
        return self._label(self.suffixes)

    @property
    def write_label(self) -> str:
        """The label of what the writer writes."""
        return self._label(self.writes)

    def _label(self, suffixes: tuple[str, ...]) -> str:
        needs = f"needs haarvol[{self.extra}]" if self.extra else ""
        if not suffixes:
            return f"{self.description} ({needs})" if needs else self.description
        return f"{' / '.join(suffixes)} ({'; '.join(filter(None, (self.description, needs)))})"

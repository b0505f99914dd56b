"""Transfer functions: a 1-D colour and opacity lookup over a window of data values.

A :class:`TransferFunction` is a table of ``n`` non-premultiplied RGBA entries spread
evenly over the value window ``[low, high]``; a value is mapped to
``t = clamp((v - low) / (high - low), 0, 1)`` and looked up with linear interpolation
between neighbouring entries (the GL shader does the same arithmetic with two
``texelFetch`` calls, so the numpy reference matches it to float rounding). Window and
level (width and centre, as in radiology) move the window; the table is stretched over it.

Opacity is *per unit length*: an entry's alpha is the opacity of a slab ``unit`` world
units thick (``None``: the rendered volume's smallest spacing). A renderer drawing
planes ``step`` apart uses :func:`correct_opacity` ``1 - (1 - alpha) ** (step / unit)``,
so the image does not change with the plane count, only its sampling does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError
from haarvol.volume.stats import Modality, ValueStats, guess_modality

__all__ = ["TransferFunction", "preset", "PRESETS", "PRESET_CHOICES", "AUTO", "correct_opacity", "auto_window",
           "auto_transfer", "auto_table"]

TABLE_SIZE = 256


@dataclass(frozen=True, eq=False)
class TransferFunction:
    """Colour and opacity per data value; see the module docstring.

    ``low``/``high`` of ``None`` mean "from the data" (:meth:`resolved`): the data
    minimum and its 99.5th percentile, which suits MRI, whose intensities have no units.
    """

    table: NDArray[np.float32]   # (n, 4), non-premultiplied RGBA in [0, 1]
    low: float | None = None     # the value at table[0]
    high: float | None = None    # the value at table[-1]
    unit: float | None = None    # world length the opacities refer to; None: smallest spacing
    name: str = "custom"

    def __post_init__(self) -> None:
        table = np.ascontiguousarray(self.table, dtype=np.float32)
        if table.ndim != 2 or table.shape[1] != 4 or table.shape[0] < 2:
            raise InvalidInputError(f"a transfer table must be (n >= 2, 4) RGBA, got shape {table.shape}")
        if not np.all(np.isfinite(table)) or table.min() < 0 or table.max() > 1:
            raise InvalidInputError("transfer table entries must be finite and within [0, 1]")
        object.__setattr__(self, "table", table)
        if self.low is not None and self.high is not None and not self.high > self.low:
            raise InvalidInputError(f"transfer window needs high > low, got [{self.low}, {self.high}]")
        if self.unit is not None and not self.unit > 0:
            raise InvalidInputError(f"opacity unit must be a positive length, got {self.unit}")

    @classmethod
    def from_points(cls, points: Sequence[Sequence[float]], *, low: float | None = None,
                    high: float | None = None, size: int = TABLE_SIZE, unit: float | None = None,
                    name: str = "custom") -> TransferFunction:
        """A table sampled from piecewise-linear control points ``(t, r, g, b, a)``,
        ``t`` in ``[0, 1]`` across the window (sorted, first 0, last 1)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 5 or len(pts) < 2:
            raise InvalidInputError("control points must be rows of (t, r, g, b, a), at least two")
        if pts[0, 0] != 0 or pts[-1, 0] != 1 or np.any(np.diff(pts[:, 0]) < 0):
            raise InvalidInputError("control point positions must rise from 0 to 1")
        grid = np.linspace(0.0, 1.0, size)
        table = np.stack([np.interp(grid, pts[:, 0], pts[:, 1 + c]) for c in range(4)], axis=1)
        return cls(table.astype(np.float32), low, high, unit, name)

    @property
    def resolved_window(self) -> bool:
        return self.low is not None and self.high is not None

    @property
    def window(self) -> tuple[float, float]:
        """``(width, centre)`` of the window."""
        low, high = self.window_ends()
        return float(high - low), float(high + low) / 2.0

    def with_window(self, width: float, centre: float) -> TransferFunction:
        """The same table over ``[centre - width / 2, centre + width / 2]``."""
        if not width > 0:
            raise InvalidInputError(f"window width must be positive, got {width}")
        return replace(self, low=float(centre) - width / 2.0, high=float(centre) + width / 2.0)

    def with_range(self, low: float, high: float) -> TransferFunction:
        return replace(self, low=float(low), high=float(high))

    def with_unit(self, unit: float | None) -> TransferFunction:
        return replace(self, unit=unit)

    def resolved(self, data: ArrayLike | None = None, *, value_range: tuple[float, float] | None = None
                 ) -> TransferFunction:
        """This function with a concrete window: kept if set, else from ``data`` (its
        minimum and 99.5th percentile, on every second voxel per axis for speed)."""
        if self.resolved_window:
            return self
        if value_range is not None:
            low, high = value_range
        elif data is not None:
            low, high = auto_window(data)
        else:
            raise InvalidInputError(f"transfer function {self.name!r} has no window and no data to take it from")
        low = low if self.low is None else self.low
        high = high if self.high is None else self.high
        if not high > low:
            high = low + 1.0  # a constant volume: any window shows it
        return replace(self, low=float(low), high=float(high))

    def coordinates(self, values: ArrayLike) -> NDArray[np.float64]:
        """Window coordinate ``t`` in ``[0, 1]`` of each value (float64)."""
        low, high = self.window_ends()
        t = (np.asarray(values, np.float64) - low) / (high - low)
        return np.clip(t, 0.0, 1.0)

    def lookup(self, values: ArrayLike) -> NDArray[np.float64]:
        """Non-premultiplied RGBA (float64, shape ``values.shape + (4,)``) of each value."""
        x = self.coordinates(values) * (len(self.table) - 1)
        i0 = np.minimum(np.floor(x).astype(np.int64), len(self.table) - 2)
        w = (x - i0)[..., None]
        table = self.table.astype(np.float64)
        rgba: NDArray[np.float64] = table[i0] * (1.0 - w) + table[i0 + 1] * w
        return rgba

    def window_ends(self) -> tuple[float, float]:
        """``(low, high)`` of the window; refused while it is open (see :meth:`resolved`)."""
        if self.low is None or self.high is None:
            raise InvalidInputError(f"transfer function {self.name!r} has no window yet: call resolved(data)")
        return self.low, self.high


def auto_window(data: ArrayLike) -> tuple[float, float]:
    """The open window's ends for ``data``: its minimum and 99.5th percentile (on every
    second voxel per axis of a large volume, for speed)."""
    sample = np.asarray(data)
    if sample.ndim >= 3 and sample.size > (1 << 20):
        sample = sample[::2, ::2, ::2]
    finite = sample[np.isfinite(sample)] if sample.dtype.kind == "f" else sample.ravel()
    if finite.size == 0:
        raise InvalidInputError("cannot take a transfer window from data with no finite values")
    return float(finite.min()), float(np.percentile(finite, 99.5))


def correct_opacity(alpha: NDArray[Any] | float, ratio: NDArray[Any] | float) -> NDArray[Any]:
    """Opacity of a slab ``ratio`` units thick whose one-unit opacity is ``alpha``."""
    return 1.0 - np.power(1.0 - np.clip(alpha, 0.0, 1.0), ratio)


# Presets. CT: control points in Hounsfield units over a fixed window (air clear, fat
# and soft tissue faint and warm, bone white and dense). MRI: positions across a window
# taken from the data, since MR intensities have no absolute scale; the background
# (the lowest ~12%) is clear so the head surface and what shows through it remain.
_CT_LOW, _CT_HIGH = -1000.0, 2000.0
_CT_POINTS_HU = (
    (-1000.0, 0.00, 0.00, 0.00, 0.000),
    (-400.0, 0.00, 0.00, 0.00, 0.000),
    (-100.0, 0.70, 0.55, 0.40, 0.001),   # fat
    (20.0, 0.80, 0.35, 0.30, 0.002),     # soft tissue, brain
    (80.0, 0.95, 0.55, 0.30, 0.015),     # dense soft tissue, contrast, lesions
    (300.0, 1.00, 0.85, 0.60, 0.040),    # calcification, trabecular bone
    (1200.0, 1.00, 1.00, 0.95, 0.080),   # cortical bone
    (2000.0, 1.00, 1.00, 1.00, 0.200),
)
_MRI_POINTS = (
    (0.00, 0.00, 0.00, 0.00, 0.000),
    (0.12, 0.00, 0.00, 0.00, 0.000),     # air and noise
    (0.30, 0.55, 0.42, 0.36, 0.006),     # CSF, grey matter edge
    (0.55, 0.85, 0.72, 0.62, 0.020),     # grey matter
    (0.80, 1.00, 0.93, 0.85, 0.050),     # white matter, skin
    (1.00, 1.00, 1.00, 1.00, 0.120),     # fat
)


def _ct() -> TransferFunction:
    points = [((hu - _CT_LOW) / (_CT_HIGH - _CT_LOW), *rest) for hu, *rest in _CT_POINTS_HU]
    return TransferFunction.from_points(points, low=_CT_LOW, high=_CT_HIGH, name="ct")


def _mri() -> TransferFunction:
    return TransferFunction.from_points(_MRI_POINTS, name="mri")


PRESETS = {"ct": _ct, "mri": _mri}
AUTO = "auto"
PRESET_CHOICES = (AUTO, *PRESETS)   # what a user may pick: auto, or one of the presets


def auto_table(modality: Modality) -> str:
    """The preset whose table :func:`auto_transfer` uses for ``modality``: ct or mri."""
    return "ct" if modality.name == "CT" else "mri"


def auto_transfer(modality: Modality | None, stats: ValueStats, *, unit: float | None = None) -> TransferFunction:
    """The ``auto`` preset for values with ``stats`` of ``modality`` (None: guessed from
    the stats, :func:`~haarvol.volume.stats.guess_modality`): CT, the ``ct`` preset and its
    fixed Hounsfield window; MR, ``mri`` over ``[p0.5, p99.5]``; unknown, ``mri`` over
    ``[p1, p99.5]``. Its name says which and why, e.g. ``"auto: ct (from the source: DICOM
    Modality CT)"``."""
    if modality is None:
        modality = guess_modality(None, stats)
    chosen = auto_table(modality)
    if chosen == "ct":
        tf = _ct()
        low, high = _CT_LOW, _CT_HIGH
    else:
        tf = _mri()
        if not stats.percentiles:
            raise InvalidInputError("the auto transfer preset needs values with a finite one, found none "
                                    f"({stats.non_finite} NaN or infinite)")
        low, high = stats.percentile(0.5 if modality.name == "MR" else 1.0), stats.percentile(99.5)
        if not high > low:
            high = low + 1.0  # (nearly) constant values: any window shows them
    tf = replace(tf, low=low, high=high, name=f"auto: {chosen} ({modality.name}: {modality.reason})")
    return tf.with_unit(unit) if unit is not None else tf


def preset(name: str, *, window: tuple[float, float] | None = None, unit: float | None = None,
           modality: Modality | None = None, stats: ValueStats | None = None) -> TransferFunction:
    """A preset (``"ct"``, ``"mri"``, or ``"auto"``: :func:`auto_transfer` of ``modality``
    and ``stats``, which it needs), optionally with ``window=(width, centre)``."""
    if name.lower() == AUTO:
        if stats is None:
            raise InvalidInputError("the auto transfer preset needs the data's value statistics (stats=...)")
        tf = auto_transfer(modality, stats)
    else:
        try:
            tf = PRESETS[name.lower()]()
        except KeyError:
            raise InvalidInputError(f"unknown transfer preset {name!r}; choose one of {list(PRESET_CHOICES)}"
                                    ) from None
    if window is not None:
        tf = tf.with_window(*window)
    return tf.with_unit(unit) if unit is not None else tf

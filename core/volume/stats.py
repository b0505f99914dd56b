"""A volume's value statistics (range, the percentiles transfer presets use) and its
modality (CT, MR or unknown), recorded by the encoder and read by ``auto`` presets.

:class:`ValueStatsAccumulator` gathers them block by block (:meth:`~ValueStatsAccumulator.add`),
and accumulators of disjoint blocks merge (:meth:`~ValueStatsAccumulator.merge`):

* 8- and 16-bit integers (and booleans): an exact histogram, 256 or 65536 int64 bins
  (signed values offset by 128 or 32768), so the percentiles are exact;
* other dtypes (floats, 32- and 64-bit integers): the exact finite minimum and maximum,
  the count of NaN and infinite values, and a systematic sample, every 4th voxel per
  axis of the volume (indices divisible by 4, whatever block they arrive in: ``origin``)
  of the finite values, 1/64 of them; the percentiles are those of the sample
  (``exact=False``). A sample longer than :data:`SAMPLE_CAP` is decimated (every second
  value kept, its weight doubled; merging first brings both to the same weight), so an
  accumulator holds at most ``SAMPLE_CAP`` float64 values (8 MiB). Below the cap the
  result does not depend on how the volume was cut into blocks; above it, on the order
  of the merges (the encoder's is brick order, so serial and Dask runs agree).

A percentile is numpy's ``method="lower"``: of the ``n`` values sorted, the one at index
``floor((n - 1) * (q / 100))``, so it is always a value the data holds;
for a histogram it equals ``np.percentile(data, q, method="lower")`` bit for bit.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import FormatError, InvalidInputError

__all__ = ["PERCENTILES", "SAMPLE_CAP", "SAMPLE_STEP", "ValueStats", "ValueStatsAccumulator", "Modality",
           "guess_modality", "dicom_hint", "nifti_hint", "value_stats"]

PERCENTILES: tuple[float, ...] = (0.5, 1.0, 2.0, 5.0, 50.0, 95.0, 98.0, 99.0, 99.5)
SAMPLE_STEP = 4         # the sample takes every 4th voxel per spatial axis
SAMPLE_CAP = 1 << 20    # values the sample holds at most
_HISTOGRAM_BITS = (8, 16)
_SLAB = 1 << 18         # values per bincount call (its int64 copy: 2 MiB)


def _lower_index(count: int, q: float) -> int:
    """numpy's ``method="lower"`` index of percentile ``q`` among ``count`` sorted values
    (the same float64 arithmetic: ``floor((n - 1) * (q / 100))``)."""
    return int(np.floor((count - 1) * np.true_divide(np.float64(q), 100)))


@dataclass(frozen=True)
class ValueStats:
    """The finite values' range and :data:`PERCENTILES` (see the module docstring);
    ``minimum``/``maximum`` are None and ``percentiles`` empty when there is none."""

    minimum: float | None
    maximum: float | None
    percentiles: tuple[tuple[float, float], ...]   # (q, value), q as in PERCENTILES
    count: int           # finite values counted (voxels times channels)
    non_finite: int      # NaN and infinite values, left out of everything else
    exact: bool          # True: from a full histogram; False: the percentiles from a sample

    def percentile(self, q: float) -> float:
        """The recorded percentile ``q`` (one of :data:`PERCENTILES`)."""
        for known, value in self.percentiles:
            if known == q:
                return value
        if not self.percentiles:
            raise InvalidInputError("the values have no finite value: no percentile")
        raise InvalidInputError(f"percentile {q:g} is not recorded; recorded: {[k for k, _ in self.percentiles]}")

    def shifted(self, offset: float) -> ValueStats:
        """The statistics of these values plus ``offset`` (exact where the sums are, e.g.
        integers below 2**53)."""
        if self.minimum is None or self.maximum is None:
            return self
        return replace(self, minimum=self.minimum + offset, maximum=self.maximum + offset,
                       percentiles=tuple((q, v + offset) for q, v in self.percentiles))

    def to_dict(self) -> dict[str, Any]:
        return {"minimum": self.minimum, "maximum": self.maximum,
                "percentiles": [[q, v] for q, v in self.percentiles], "count": self.count,
                "non_finite": self.non_finite, "exact": self.exact}

    @classmethod
    def from_dict(cls, data: Any, where: str = "field values") -> ValueStats:
        """The stats :meth:`to_dict` wrote; a :class:`FormatError` naming ``where`` and the field."""
        if not isinstance(data, dict):
            raise FormatError(f"{where}: expected an object, found {data!r}")
        for name in ("minimum", "maximum", "percentiles", "count", "non_finite", "exact"):
            if name not in data:
                raise FormatError(f"{where}: field {name} is missing")
        low, high = (_number_or_none(data[name], f"{where}.{name}") for name in ("minimum", "maximum"))
        rows = data["percentiles"]
        if not isinstance(rows, list) or not all(isinstance(r, list) and len(r) == 2 for r in rows):
            raise FormatError(f"{where}.percentiles: expected a list of [q, value] pairs, found {rows!r}")
        percentiles = tuple((_number(q, f"{where}.percentiles"), _number(v, f"{where}.percentiles")) for q, v in rows)
        count, non_finite = (_count(data[name], f"{where}.{name}") for name in ("count", "non_finite"))
        if not isinstance(data["exact"], bool):
            raise FormatError(f"{where}.exact: expected true or false, found {data['exact']!r}")
        if (low is None) != (high is None) or (low is None) != (not percentiles) or (low is None) != (count == 0):
            raise FormatError(f"{where}: minimum {low!r}, maximum {high!r}, {len(percentiles)} percentiles and "
                              f"count {count}: expected all present (count > 0) or none (count 0)")
        if low is not None and high is not None and not (low <= min(v for _, v in percentiles)
                                                         and max(v for _, v in percentiles) <= high):
            raise FormatError(f"{where}.percentiles: values outside minimum..maximum {low:g}..{high:g}")
        return cls(low, high, percentiles, count, non_finite, data["exact"])


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FormatError(f"{where}: expected a finite number, found {value!r}")
    return float(value)


def _number_or_none(value: Any, where: str) -> float | None:
    return None if value is None else _number(value, where)


def _count(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise FormatError(f"{where}: expected a non-negative integer, found {value!r}")
    return value


def _histogram_offset(dtype: np.dtype[Any]) -> int | None:
    """Bins below value 0 of a histogram dtype (128 or 32768 signed, 0 unsigned); None for
    a dtype that is sampled."""
    if dtype.kind == "b":
        return 0
    if dtype.kind in "iu" and dtype.itemsize * 8 in _HISTOGRAM_BITS:
        return (1 << (dtype.itemsize * 8 - 1)) if dtype.kind == "i" else 0
    return None


def _histogram_kernel() -> Any:
    """The compiled histogram (:mod:`haarvol.volume._histogram`), or None where it is not built."""
    try:
        import haarvol.volume._histogram as histogram
    except ImportError:  # pragma: no cover - where no compiler was available
        return None
    return histogram


def _numpy_bincount(data: NDArray[Any], dtype: np.dtype[Any], counts: NDArray[np.int64]) -> NDArray[np.int64]:
    """Add the histogram of ``data`` (of the histogram dtype ``dtype``) to ``counts``, in numpy."""
    flat = data.reshape(-1)
    unsigned = np.dtype(f"u{dtype.itemsize}")
    for start in range(0, flat.size, _SLAB):
        piece = np.ascontiguousarray(flat[start:start + _SLAB], dtype)
        if dtype.kind == "b":
            piece = piece.view(np.uint8)
        elif dtype.kind == "i":  # flip the sign bit: -2**(b-1) -> 0, ..., 2**(b-1) - 1 -> 2**b - 1
            piece = piece.view(unsigned) ^ unsigned.type(len(counts) >> 1)
        counts += np.bincount(piece, minlength=len(counts))
    return counts


class ValueStatsAccumulator:
    """Value statistics of one dtype's blocks (see the module docstring), mergeable;
    its state is plain numpy arrays (:meth:`to_arrays`, :meth:`from_arrays`)."""

    def __init__(self, dtype: np.dtype[Any] | type | str) -> None:
        self.dtype = np.dtype(dtype).newbyteorder("=")
        offset = _histogram_offset(self.dtype)
        self.histogram: NDArray[np.int64] | None = None
        self.sample: NDArray[np.float64] | None = None
        if offset is not None:
            self.histogram = np.zeros(1 << (8 * self.dtype.itemsize) if self.dtype.kind != "b" else 2, np.int64)
        else:
            self.sample = np.empty(0, np.float64)
        self.weight = 1            # sampled values each sample value stands for (a power of 2)
        self.count = 0             # finite values seen (sampled dtypes; a histogram sums its bins)
        self.non_finite = 0
        self.minimum: float | None = None   # sampled dtypes: the exact finite range
        self.maximum: float | None = None

    def add(self, array: ArrayLike, origin: Sequence[int] = (0, 0, 0)) -> None:
        """Count the values of ``array`` (``(z, y, x[, c])``; its first voxel at ``origin``
        of the volume, which places the sample's grid)."""
        data = np.asarray(array)
        if data.dtype.newbyteorder("=") != self.dtype:
            raise InvalidInputError(f"value statistics of {self.dtype} were given {data.dtype} values")
        if self.histogram is not None:
            self.histogram += self._bincount(data)
            return
        flat = data.reshape(-1)
        if data.dtype.kind == "f":
            finite_mask = np.isfinite(flat)
            finite = flat if finite_mask.all() else flat[finite_mask]  # no copy of the usual all-finite block
            self.non_finite += int(flat.size - finite.size)
        else:
            finite = flat
        if finite.size:
            self.count += int(finite.size)
            self._widen(float(finite.min()), float(finite.max()))
        starts = [(-int(o)) % SAMPLE_STEP for o in tuple(origin)[:3]]
        picked = data[tuple(slice(s, None, SAMPLE_STEP) for s in starts)].reshape(-1)
        if data.dtype.kind == "f":
            picked = picked[np.isfinite(picked)]
        self._join(picked.astype(np.float64), 1)

    def _widen(self, low: float, high: float) -> None:
        self.minimum = low if self.minimum is None else min(self.minimum, low)
        self.maximum = high if self.maximum is None else max(self.maximum, high)

    def _bincount(self, data: NDArray[Any]) -> NDArray[np.int64]:
        """The histogram of ``data``: counted in place by the compiled pass where it is
        built, else in slabs of :data:`_SLAB` values (``np.bincount`` copies its input to
        int64, which for a whole brick would be 8 times its size); the same counts."""
        assert self.histogram is not None
        counts = np.zeros(len(self.histogram), np.int64)
        kernel = _histogram_kernel()
        if kernel is not None and self.dtype.kind != "b":
            kernel.add_counts(np.ascontiguousarray(data, self.dtype), counts)
            return counts
        return _numpy_bincount(data, self.dtype, counts)

    def _join(self, values: NDArray[np.float64], weight: int) -> None:
        """Append ``values`` of ``weight`` to the sample (decimating the finer of the two to
        the coarser's weight), keeping its cap; sorted only by :meth:`result`."""
        assert self.sample is not None
        while weight < self.weight:
            values, weight = values[::2], weight * 2
        current = self.sample
        while self.weight < weight:
            current, self.weight = current[::2], self.weight * 2
        joined = np.concatenate([current, values])
        while joined.size > SAMPLE_CAP:
            joined, self.weight = joined[::2], self.weight * 2
        self.sample = np.ascontiguousarray(joined)

    def merge(self, other: ValueStatsAccumulator) -> None:
        """Add the counts of ``other`` (blocks disjoint from this one's)."""
        if other.dtype != self.dtype:
            raise InvalidInputError(f"cannot merge value statistics of {other.dtype} into {self.dtype}")
        if self.histogram is not None and other.histogram is not None:
            self.histogram += other.histogram
            return
        assert other.sample is not None
        self.count += other.count
        self.non_finite += other.non_finite
        if other.minimum is not None and other.maximum is not None:
            self._widen(other.minimum, other.maximum)
        self._join(other.sample, other.weight)

    def result(self) -> ValueStats:
        """The statistics of every value added."""
        if self.histogram is not None:
            offset = _histogram_offset(self.dtype) or 0
            count = int(self.histogram.sum())
            present = np.flatnonzero(self.histogram)
            if count == 0:
                return ValueStats(None, None, (), 0, 0, True)
            cumulative = np.cumsum(self.histogram)
            # the bin holding sorted index i is the first whose cumulative count exceeds i
            rows = tuple((q, float(int(np.searchsorted(cumulative, _lower_index(count, q), side="right")) - offset))
                         for q in PERCENTILES)
            return ValueStats(float(present[0] - offset), float(present[-1] - offset), rows, count, 0, True)
        assert self.sample is not None
        if self.minimum is None or self.maximum is None or not self.sample.size:
            return ValueStats(None, None, (), 0, self.non_finite, False)
        ordered = np.sort(self.sample)
        rows = tuple((q, float(ordered[_lower_index(ordered.size, q)])) for q in PERCENTILES)
        return ValueStats(self.minimum, self.maximum, rows, self.count, self.non_finite, False)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """The state as plain arrays (for the encode journal); :meth:`from_arrays` reads it.
        A histogram is kept sparse: its non-empty bins and their counts."""
        head = np.array([self.weight, self.count, self.non_finite], np.int64)
        out: dict[str, NDArray[Any]] = {"dtype": np.array(self.dtype.str), "head": head}
        if self.histogram is not None:
            bins = np.flatnonzero(self.histogram)
            out.update(bins=bins.astype(np.int64), counts=self.histogram[bins])
        else:
            assert self.sample is not None
            out["sample"] = self.sample
            if self.minimum is not None and self.maximum is not None:
                out["range"] = np.array([self.minimum, self.maximum], np.float64)
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> ValueStatsAccumulator:
        """The accumulator :meth:`to_arrays` wrote; an :class:`InvalidInputError` for arrays
        that are not one (a missing key, a bin out of range...)."""
        try:
            acc = cls(str(arrays["dtype"][()]))
            weight, count, non_finite = (int(v) for v in np.asarray(arrays["head"], np.int64))
            if acc.histogram is not None:
                bins, counts = np.asarray(arrays["bins"]), np.asarray(arrays["counts"])
                if bins.shape != counts.shape or bins.ndim != 1 or (bins.size and not (
                        0 <= bins.min() and bins.max() < len(acc.histogram))) or (counts < 0).any():
                    raise InvalidInputError(f"histogram bins {bins.shape} / counts {counts.shape} do not fit "
                                            f"{len(acc.histogram)} bins")
                acc.histogram[bins.astype(np.int64)] = counts
                return acc
            sample = np.asarray(arrays["sample"], np.float64)
            value_range = arrays.get("range")
            if sample.ndim != 1 or weight < 1 or (value_range is None) != (count == 0):
                raise InvalidInputError(f"sample of shape {sample.shape}, weight {weight}, count {count}, range "
                                        f"{value_range!r}: not a sampled accumulator")
            acc.sample, acc.weight, acc.count, acc.non_finite = sample, weight, count, non_finite
            if value_range is not None:
                acc.minimum, acc.maximum = float(value_range[0]), float(value_range[1])
            return acc
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            if isinstance(exc, InvalidInputError):
                raise
            raise InvalidInputError(f"not value statistics arrays: {type(exc).__name__}: {exc}") from None


def value_stats(array: ArrayLike) -> ValueStats:
    """The :class:`ValueStats` of one whole array (its first voxel the volume's)."""
    data = np.asarray(array)
    acc = ValueStatsAccumulator(data.dtype)
    acc.add(data)
    return acc.result()


# -- modality ---------------------------------------------------------------------

ModalityName = Literal["CT", "MR", "unknown"]
_NAMES: tuple[ModalityName, ...] = ("CT", "MR", "unknown")
DICOM_HINT = "DICOM Modality "      # how a DICOM source's hint starts (then the tag's value)
_WORDS: dict[str, ModalityName] = {"CT": "CT", "MR": "MR", "MRI": "MR", "T1": "MR", "T2": "MR"}


@dataclass(frozen=True)
class Modality:
    """What the values are (``name``) and why haarvol thinks so (``reason``)."""

    name: ModalityName
    reason: str

    def __post_init__(self) -> None:
        if self.name not in _NAMES:
            raise InvalidInputError(f"field modality.name: expected 'CT', 'MR' or 'unknown', found {self.name!r}")

    def to_dict(self) -> dict[str, str]:
        return {"name": self.name, "reason": self.reason}

    @classmethod
    def from_dict(cls, data: Any, where: str = "field modality") -> Modality:
        if not isinstance(data, dict) or not isinstance(data.get("reason"), str):
            raise FormatError(f"{where}: expected an object with name and reason strings, found {data!r}")
        name = data.get("name")
        for known in _NAMES:
            if name == known:
                return cls(known, data["reason"])
        raise FormatError(f"{where}.name: expected one of {list(_NAMES)}, found {name!r}")


def dicom_hint(tag: str) -> str | None:
    """A DICOM source's ``modality_hint``: its Modality tag (``"CT"``, ``"MR"``, ``"PT"``...)."""
    tag = tag.strip()
    return f"{DICOM_HINT}{tag}" if tag else None


def nifti_hint(intent_name: str, descrip: str) -> str | None:
    """A NIfTI source's ``modality_hint``: its intent_name and descrip texts, where set."""
    parts = [f"NIfTI {name} {text.strip()!r}" for name, text in (("intent_name", intent_name), ("descrip", descrip))
             if text.strip()]
    return "; ".join(parts) or None


def guess_modality(hint: str | None, stats: ValueStats | None) -> Modality:
    """The modality of values with ``stats`` from a source whose ``modality_hint`` is ``hint``.

    A DICOM hint (:func:`dicom_hint`) decides: CT, MR (also "MRI"), else unknown, naming the
    tag. Another hint (a NIfTI's texts) decides when it holds a word CT, MR, MRI, T1 or T2
    (whole words, any case). Otherwise the values: a signed range whose 0.5th percentile
    is at most -500 and whose maximum is at most 5000 looks like Hounsfield units (CT).
    """
    if hint is not None and hint.startswith(DICOM_HINT):
        tag = hint[len(DICOM_HINT):].strip().upper()
        name = _WORDS.get(tag) if tag in ("CT", "MR", "MRI") else None
        if name is not None:
            return Modality(name, f"from the source: {hint}")
        return Modality("unknown", f"from the source: {hint} is neither CT nor MR")
    if hint is not None:
        for word in re.findall(r"[A-Za-z0-9]+", hint):
            found = _WORDS.get(word.upper())
            if found is not None:
                return Modality(found, f"from the source: {hint} names {word}")
    if stats is not None and stats.minimum is not None and stats.maximum is not None and stats.percentiles:
        low = stats.percentile(0.5)
        if stats.minimum < 0 and low <= -500 and stats.maximum <= 5000:
            return Modality("CT", f"values look like Hounsfield units (p0.5 {low:g} <= -500, maximum "
                                  f"{stats.maximum:g} <= 5000)")
        return Modality("unknown", f"no modality in the source, and values {stats.minimum:g} .. {stats.maximum:g} "
                                   f"(p0.5 {low:g}) do not look like Hounsfield units")
    return Modality("unknown", "no modality in the source and no finite values")

"""Error-bounded pre-quantisation: source values <-> integer indices within ``max_error``.

The lossy mode quantises the VALUES before the lossless Haar transform and dequantises
after the inverse, so any lossless store codec codes the indices and the bound holds
whatever the codec (``docs/FORMAT.md``, "Error-bounded lossy stores").

Integer sources, ``E = min(floor(max_error), (max - min) // 2, 2**61)`` and ``d = 2E + 1``::

    q = floor((v + E) / d)          (as v // d + (v % d + E) // d: no overflow in int64/uint64)
    v' = clip(q * d, min, max)      (|v - v'| <= E: v lies in [q*d - E, q*d + E], and clipping
                                     onto the dtype range, which holds v, only moves v' nearer)

Float sources, ``s = 2 * min(max_error, finfo.max / 2) * (1 - 2**-10)``::

    q = rint(v / s)                 (in float64)
    v' = source_dtype(float64(q) * s)

``|v - v'| <= s/2 + 2**-52 |v| + 2**-p |v'|`` (``p`` the source's significand bits), so the
slightly smaller step keeps every voxel with ``|v| <= 2**(p-10) * E`` within ``E`` by
construction; every other voxel is checked while encoding and stored exactly as an
*exception* if it is not within ``E`` (:mod:`haarvol.store.exceptions`). NaN and +-Inf pass through exactly: the four
common patterns (+Inf, -Inf, the quiet NaN with either sign) have reserved indices
(the four lowest of the index dtype), any other NaN payload is an exception. The index
dtype is the narrowest for the source's value range; a value whose index does not fit
it (of a source that changed after its range was read) is an exception as well.
"""


from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import NDArray

from haarvol.codecs.base import ValueTransform, refuse_unknown_parameters
from haarvol.codecs.registry import register_transform
from haarvol.errors import FormatError, InvalidInputError

__all__ = ["Quantizer", "MAX_EXCEPTION_FRACTION"]


BLOCK = 1 << 18  # voxels quantised at a time: a few MB of temporaries


# A brick with more exceptions than this fraction of its voxels means E is too small for
# its values (index range, float precision): refused, since exceptions cost 16 bytes each.
MAX_EXCEPTION_FRACTION = 1 / 64


STEP_SHRINK = 1 - 2.0**-10   # float step = 2E * STEP_SHRINK: headroom for the rounding of q * s


SPECIAL_CODES = 4            # reserved lowest indices of a float quantiser: +Inf, -Inf, +NaN, -NaN


_INDEX_DTYPES: tuple[np.dtype[Any], ...] = (np.dtype(np.int8), np.dtype(np.int16), np.dtype(np.int32),
                                            np.dtype(np.int64))


_FLOAT_INDEX: dict[int, np.dtype[Any]] = {2: np.dtype(np.int16), 4: np.dtype(np.int32), 8: np.dtype(np.int64)}


_INT_E_CAP = 1 << 61  # keeps v % d + E and q * d inside int64 / uint64


def _narrowest(low: int, high: int, fallback: np.dtype[Any]) -> np.dtype[Any]:
    """The narrowest index dtype holding ``[low, high]``, else ``fallback``."""
    return next((t for t in _INDEX_DTYPES if np.iinfo(t).min <= low and high <= np.iinfo(t).max), fallback)


def _specials(dtype: np.dtype[Any]) -> NDArray[Any]:
    """The reserved non-finite values of a float dtype, in code order, as unsigned bits."""
    bits = dtype.itemsize * 8
    mant = np.finfo(dtype).nmant
    sign = 1 << (bits - 1)
    inf = ((1 << (bits - 1 - mant)) - 1) << mant
    quiet = inf | (1 << (mant - 1))
    return np.array([inf, sign | inf, quiet, sign | quiet], dtype=f"u{dtype.itemsize}")


@register_transform
@dataclass(frozen=True)
class Quantizer(ValueTransform):
    """A uniform scalar quantiser with a guaranteed per-voxel bound ``max_error``.

    ``step`` is ``d = 2E + 1`` (an odd integer) for integer sources and ``s`` for float
    sources; ``index_dtype`` is the signed integer dtype of the indices the Haar
    transform codes; ``exceptions`` counts the voxels stored exactly beside them.
    """

    name: ClassVar[str] = "uniform"

    source_dtype: np.dtype[Any]
    index_dtype: np.dtype[Any]
    max_error: float
    step: float | int
    exceptions: int = 0

    def __post_init__(self) -> None:
        src, idx = np.dtype(self.source_dtype), np.dtype(self.index_dtype)
        object.__setattr__(self, "source_dtype", src.newbyteorder("="))
        object.__setattr__(self, "index_dtype", idx.newbyteorder("="))
        if src.kind not in "iuf" or idx not in _INDEX_DTYPES:
            raise InvalidInputError(f"quantizer: source dtype {src} / index dtype {idx}: expected an integer or "
                                    "float source and an int8/16/32/64 index")
        if src.kind in "iu" and idx.itemsize > src.itemsize:  # indices of integers are at most 1/3 of their range
            raise InvalidInputError(f"quantizer: index dtype {idx} is wider than the source dtype {src}")
        if not (math.isfinite(self.max_error) and self.max_error > 0):
            raise InvalidInputError(f"quantizer: max_error {self.max_error!r} must be a finite number > 0")
        if isinstance(self.exceptions, bool) or not isinstance(self.exceptions, int) or self.exceptions < 0:
            raise InvalidInputError(f"quantizer: exceptions {self.exceptions!r} must be a non-negative integer")
        if src.kind == "f":
            if not (isinstance(self.step, float) and 0 < self.step <= 2 * self.max_error and math.isfinite(self.step)):
                raise InvalidInputError(f"quantizer: step {self.step!r} must be a float in (0, 2 * max_error]")
        elif (isinstance(self.step, bool) or not isinstance(self.step, int) or self.step < 3 or self.step % 2 == 0
              or (self.step - 1) // 2 > self.max_error or (self.step - 1) // 2 > _INT_E_CAP):
            raise InvalidInputError(f"quantizer: step {self.step!r} must be an odd integer 2E + 1 >= 3 with "
                                    f"E <= max_error {self.max_error}")

    # --- construction ------------------------------------------------------------------

    @classmethod
    def for_source(cls, dtype: np.dtype[Any] | str, max_error: float,
                   value_range: tuple[float, float] | None = None) -> Self | None:
        """The quantiser for ``dtype`` and the bound ``max_error``; ``None`` when the only
        reconstruction within the bound is the exact one (then the lossless path is used).

        ``value_range`` (the finite minimum and maximum of the data) picks the narrowest
        index dtype for them (narrower coefficients compress better); values outside it
        still come back within the bound, as exceptions. Without it the index dtype holds
        the whole dtype's range (floats: the same-width integer).
        """
        if isinstance(max_error, bool) or not isinstance(max_error, (int, float, np.integer, np.floating)):
            raise InvalidInputError(f"max_error must be a number, got {max_error!r}")
        if not math.isfinite(max_error) or max_error < 0:
            raise InvalidInputError(f"max_error must be a finite number >= 0, got {max_error!r}")
        dt = np.dtype(dtype).newbyteorder("=")
        if dt.kind == "f":
            finfo = np.finfo(dt)
            if float(max_error) < float(finfo.smallest_subnormal):  # distinct floats differ by more: exact only
                return None
            step = 2 * min(float(max_error), float(finfo.max) / 2) * STEP_SHRINK
            index = _FLOAT_INDEX[dt.itemsize]
            if value_range is not None:
                low, high = value_range
                if not low <= high:  # no finite value at all
                    low = high = 0.0
                limit = float(1 << 62)
                ends = [min(limit, max(-limit, float(np.rint(np.float64(v) / step)))) for v in (low, high)]
                index = _narrowest(int(ends[0]) - SPECIAL_CODES, int(ends[1]), np.dtype(np.int64))
            return cls(dt, index, float(max_error), step)
        if dt.kind not in "iu":
            raise InvalidInputError(f"max_error needs an integer or float source, not {dt}")
        info = np.iinfo(dt)
        e = min(int(math.floor(max_error)), (int(info.max) - int(info.min)) // 2, _INT_E_CAP)
        if e < 1:  # integer errors below 1 are 0: lossless
            return None
        d = 2 * e + 1
        low, high = int(info.min), int(info.max)
        if value_range is not None and dt.itemsize < 8:  # float64 holds these ranges exactly
            low, high = (int(v) for v in value_range) if value_range[0] <= value_range[1] else (0, 0)
        index = _narrowest((low + e) // d, (high + e) // d, np.dtype(np.int64))
        return cls(dt, index, float(max_error), d)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "source_dtype": self.source_dtype.str, "index_dtype": self.index_dtype.str,
                "max_error": self.max_error, "step": self.step, "exceptions": self.exceptions}

    @classmethod
    def from_dict(cls, data: Any) -> Self:
        if not isinstance(data, dict) or data.get("name") != cls.name:
            raise FormatError(f"field quantizer: expected {{'name': {cls.name!r}, ...}}, found {data!r}")
        refuse_unknown_parameters(data, tuple(f.name for f in fields(cls)), "field quantizer")
        try:
            step = data["step"]
            return cls(np.dtype(data["source_dtype"]), np.dtype(data["index_dtype"]), float(data["max_error"]),
                       step if isinstance(step, int) and not isinstance(step, bool) else float(step),
                       data["exceptions"])
        except KeyError as exc:
            raise FormatError(f"field quantizer: {exc.args[0]!r} is missing") from None
        except (TypeError, ValueError) as exc:  # InvalidInputError is a ValueError
            raise FormatError(f"field quantizer {data!r}: {exc}") from None

    def with_exceptions(self, count: int) -> Self:
        return replace(self, exceptions=count)

    def describe(self) -> str:
        return f"step {self.step:g}, {self.index_dtype} indices"

    # --- the maps --------------------------------------------------------------------------

    @property
    def _wide(self) -> np.dtype[Any]:
        # 8/16-bit sources: |v| + 3E and |index| * d stay below 2**31 (E <= 32767, |index| <= 2**15)
        if self.source_dtype.itemsize <= 2:
            return np.dtype(np.int32)
        return np.dtype(np.uint64 if self.source_dtype == np.uint64 else np.int64)

    def quantize(self, data: NDArray[Any]) -> tuple[NDArray[Any], NDArray[Any], NDArray[Any]]:
        """``(indices, positions, bits)``: the index of every voxel, and the flat positions
        (C order in ``data``) and unsigned bit patterns of the exceptions. Works in blocks
        of :data:`BLOCK` voxels, so its float64/int64 temporaries stay small."""
        flat = np.asarray(data).astype(self.source_dtype, copy=False).reshape(-1)
        index = np.empty(flat.shape, self.index_dtype)
        positions, bits = [np.empty(0, np.int64)], [np.empty(0, np.uint64)]
        for start in range(0, flat.size, BLOCK):
            part = flat[start : start + BLOCK]
            index[start : start + part.size], found = self._quantize_block(part)
            positions.append(found + start)
            bits.append(part.view(f"u{part.itemsize}")[found].astype(np.uint64))
        return index.reshape(np.shape(data)), np.concatenate(positions), np.concatenate(bits)

    def _quantize_block(self, data: NDArray[Any]) -> tuple[NDArray[Any], NDArray[Any]]:
        """Indices of a 1-D block and the positions of its exceptions."""
        info = np.iinfo(self.index_dtype)
        if self.source_dtype.kind in "iu":
            wide, d = data.astype(self._wide), self._wide.type(self.step)
            q = wide // d + (wide % d + self._wide.type((self.step - 1) // 2)) // d
            if q.dtype == np.uint64:  # uint64 sources: the index dtype holds the whole range
                return q.astype(self.index_dtype), np.empty(0, np.int64)
            # outside the index range (a value range narrower than the data): stored exactly
            outside = np.flatnonzero((q < info.min) | (q > info.max))
            return np.clip(q, info.min, info.max).astype(self.index_dtype), outside
        low = info.min + SPECIAL_CODES
        with np.errstate(over="ignore", invalid="ignore"):
            ratio = np.rint(data.astype(np.float64) / self.step)
            # the largest float64 that converts to the index dtype without overflow (2**63 does not)
            top = float(np.nextafter(np.float64(info.max), 0)) if info.bits == 64 else float(info.max)
            index = np.clip(np.nan_to_num(ratio, nan=0.0), low, top).astype(self.index_dtype)
        bits = data.view(f"u{self.source_dtype.itemsize}")
        special = np.zeros(data.shape, bool)
        for code, pattern in enumerate(_specials(self.source_dtype)):
            match = bits == pattern
            index[match] = info.min + code
            special |= match
        restored = self._dequantize_block(index)
        with np.errstate(over="ignore", invalid="ignore"):
            # fl(|a - b|) <= E (1 - 2**-50) implies |a - b| < E exactly; overflow fails it
            within = np.abs(restored.astype(np.float64) - data.astype(np.float64)) <= self.max_error * (1 - 2.0**-50)
        return index, np.flatnonzero(~special & ~(np.isfinite(data) & within))

    def dequantize(self, indices: NDArray[Any]) -> NDArray[Any]:
        """Values in the source dtype for indices (or floor averages of indices: coarse
        levels), in blocks of :data:`BLOCK` voxels."""
        flat = np.asarray(indices).reshape(-1)
        out = np.empty(flat.shape, self.source_dtype)
        for start in range(0, flat.size, BLOCK):
            out[start : start + BLOCK] = self._dequantize_block(flat[start : start + BLOCK])
        return out.reshape(np.shape(indices))

    def _dequantize_block(self, indices: NDArray[Any]) -> NDArray[Any]:
        if self.source_dtype.kind in "iu":
            info, d = np.iinfo(self.source_dtype), int(self.step)
            q = indices.astype(self._wide)
            if self._wide == np.int32:  # no overflow (see _wide): clip the product directly
                return np.clip(q * np.int32(d), info.min, info.max).astype(self.source_dtype)
            with np.errstate(over="ignore"):  # wrapped products are replaced by the clip below
                out = q * self._wide.type(d)
            out = np.where(q > int(info.max) // d, self._wide.type(info.max),
                           np.where(q < -(-int(info.min) // d), self._wide.type(info.min), out))
            return out.astype(self.source_dtype)
        with np.errstate(over="ignore"):
            out = np.multiply(indices, self.step, dtype=np.float64).astype(self.source_dtype)
        low = np.iinfo(self.index_dtype).min
        special = indices < low + SPECIAL_CODES
        if special.any():
            table = _specials(self.source_dtype).view(self.source_dtype)
            out[special] = table[(indices[special].astype(np.int64) - low)]
        return out

    def reconstruct(self, indices: NDArray[Any], positions: NDArray[Any], bits: NDArray[Any]) -> NDArray[Any]:
        """Full-resolution values: dequantised indices with the exceptions put back."""
        out = self.dequantize(indices)
        if positions.size:
            out.reshape(-1)[positions] = bits.astype(f"u{self.source_dtype.itemsize}").view(self.source_dtype)
        return out

    def check_exceptions(self, count: int, voxels: int, where: str) -> None:
        """Refuse a brick whose exceptions show ``max_error`` below the data's precision."""
        if count > max(64, voxels * MAX_EXCEPTION_FRACTION):
            raise InvalidInputError(
                f"{where}: max_error {self.max_error:g} is too small for {count} of {voxels} voxels (their "
                f"{self.source_dtype} values exceed the {self.index_dtype} indices or the float precision; they "
                "would be stored exactly, 16 bytes each): use a larger --max-error or the lossless mode")

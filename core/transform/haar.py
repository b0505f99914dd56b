"""The 3-D (n-D) Haar transform: one lifting step per axis, n-D by looping axes.

``mode="lossless"`` is the S-transform, reversible in integer arithmetic::

    high = a - b                 low = b + floor(high / 2)   (= floor((a + b) / 2))
    b = low - floor(high / 2)    a = high + b

Floats are first mapped bit for bit to same-width signed integers by an
order-preserving map (sign-magnitude to two's complement), so NaN payloads, +-Inf,
-0.0 and subnormals survive exactly. 64-bit inputs lift modulo 2**64 (see
:func:`haarvol.transform.plan.coefficient_dtypes`). ``mode="average"`` is the seed thesis'
transform in float64: ``low = (a + b) / 2``, ``high = (a - b) / 2``.

Shapes, odd lengths and axis order are described in :mod:`haarvol.transform.plan`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import InvalidInputError, UnsupportedDtypeError
from haarvol.transform.plan import Mode, Plan, plan, subband_keys

try:  # the fused C kernel; the numpy path below is the reference and the fallback
    import haarvol.transform._kernel as _kernel
except ImportError:  # pragma: no cover - exercised where no compiler was available
    _kernel = None

Backend = Literal["auto", "numpy", "compiled"]

__all__ = ["Decomposition", "forward", "inverse", "decompose", "inverse_cycle_block", "to_work_domain",
           "from_work_domain", "compiled_kernel_available", "compiled_kernel"]

# Bytes of input per slab: keeps the numpy path's temporaries small and cache-friendly.
_SLAB_BYTES = 1 << 20


@dataclass(frozen=True, eq=False)
class Decomposition:
    """A Haar decomposition: the coarsest approximation and the details per cycle.

    ``details[k - 1]`` holds the subbands of cycle ``k`` (1 = finest), keyed as in
    :mod:`haarvol.transform.plan`. Coefficient arrays keep the input's axis order; in lossless mode
    they are integers (floats in their order-preserving integer map).
    """

    plan: Plan
    approx: NDArray[Any]
    details: tuple[dict[str, NDArray[Any]], ...]

    @property
    def levels(self) -> int:
        return self.plan.levels

    @property
    def mode(self) -> str:
        return self.plan.mode

    @property
    def shape(self) -> tuple[int, ...]:
        return self.plan.shape

    @property
    def dtype(self) -> np.dtype[Any]:
        return self.plan.dtype


def compiled_kernel_available() -> bool:
    """Whether the fused C kernel was built and may be used."""
    return _kernel is not None and os.environ.get("HAARVOL_KERNEL", "") != "numpy"


def compiled_kernel() -> Any | None:
    """The C kernel module (its other loops too: ``unzigzag``), or None where it is not built
    or ``HAARVOL_KERNEL=numpy`` asks for the numpy reference."""
    return _kernel if compiled_kernel_available() else None


# --- the working integer domain ------------------------------------------------------


def _float_to_ordered(bits: NDArray[np.signedinteger[Any]]) -> NDArray[np.signedinteger[Any]]:
    """Order-preserving, self-inverse map of float bit patterns viewed as signed ints."""
    width = bits.dtype.itemsize * 8
    magnitude_mask = bits.dtype.type((1 << (width - 1)) - 1)
    bits ^= (bits >> (width - 1)) & magnitude_mask
    return bits


def _to_work(data: NDArray[Any], approx_dtype: np.dtype[Any]) -> NDArray[Any]:
    native = data.astype(data.dtype.newbyteorder("="), copy=False)
    if native.dtype.kind == "f":
        return _float_to_ordered(native.view(approx_dtype).copy())
    return native.view(approx_dtype) if native.dtype.itemsize == 8 else native


def _from_work(work: NDArray[Any], dtype: np.dtype[Any]) -> NDArray[Any]:
    if dtype.kind == "f":
        return _float_to_ordered(work.copy()).view(dtype.newbyteorder("="))
    return work.view(dtype.newbyteorder("=")) if dtype.itemsize == 8 else work


# --- one lifting step along one axis (numpy) ------------------------------------------


def _along(axis: int, index: slice) -> tuple[slice, ...]:
    return (slice(None),) * axis + (index,)


def _split(x: NDArray[Any], axis: int, detail_dtype: np.dtype[Any], lossless: bool
           ) -> tuple[NDArray[Any], NDArray[Any]]:
    n = x.shape[axis]
    m = n // 2
    even = x[_along(axis, slice(0, 2 * m, 2))]
    odd = x[_along(axis, slice(1, 2 * m, 2))]
    low_shape = list(x.shape)
    low_shape[axis] = n - m
    low = np.empty(low_shape, x.dtype)
    if lossless:
        high = np.subtract(even, odd, dtype=detail_dtype)
        low[_along(axis, slice(0, m))] = odd + (high >> 1)
    else:
        with np.errstate(over="ignore"):  # overflowed sums are redone by _halved
            high = _halved(np.subtract(even, odd), even, -odd)
            low[_along(axis, slice(0, m))] = _halved(np.add(even, odd), even, odd)
    if n % 2:
        low[_along(axis, slice(m, m + 1))] = x[_along(axis, slice(n - 1, n))]
    return low, high


def _halved(total: NDArray[Any], a: NDArray[Any], b: NDArray[Any]) -> NDArray[Any]:
    """``total / 2`` for ``total = a + b``; where the sum overflowed, ``a / 2 + b / 2``.

    Halving first everywhere would flush subnormals to zero; adding first overflows
    near the float64 maximum; this keeps both ends exact where float64 can.
    """
    total /= 2
    overflow = np.isinf(total) & np.isfinite(a) & np.isfinite(b)
    if overflow.any():
        total[overflow] = a[overflow] / 2 + b[overflow] / 2
    return total


def _merge(low: NDArray[Any], high: NDArray[Any], axis: int, n: int, out_dtype: np.dtype[Any], lossless: bool
           ) -> NDArray[Any]:
    m = n // 2
    pair_low = low[_along(axis, slice(0, m))]
    shape = list(low.shape)
    shape[axis] = n
    out = np.empty(shape, out_dtype)
    if lossless:
        odd = pair_low - (high >> 1)
        even = high + odd
    else:
        odd = pair_low - high
        even = pair_low + high
    out[_along(axis, slice(0, 2 * m, 2))] = even
    out[_along(axis, slice(1, 2 * m, 2))] = odd
    if n % 2:
        out[_along(axis, slice(n - 1, n))] = low[_along(axis, slice(m, m + 1))]
    return out


def _slab_planes(shape: tuple[int, ...], itemsize: int) -> int:
    """An even number of planes along axis 0 per slab, about ``_SLAB_BYTES`` of input."""
    plane = max(1, int(np.prod(shape[1:], dtype=np.int64)) * itemsize)
    return 2 * max(1, _SLAB_BYTES // (2 * plane))


# --- one cycle over all transformed axes ----------------------------------------------
# Inside these functions arrays are canonical: transformed axes first, channels last.


def _forward_cycle_numpy(src: NDArray[Any], n_axes: int, p: Plan, level: int
                         ) -> tuple[NDArray[Any], dict[str, NDArray[Any]]]:
    lossless = p.mode == "lossless"
    shapes = _canonical_shapes(p, level)
    approx = np.empty(_canonical(p, p.approx_shape(level)), p.approx_dtype)
    details = {k: np.empty(s, p.detail_dtype) for k, s in shapes.items()}
    all_low = "a" * n_axes
    step = _slab_planes(src.shape, src.dtype.itemsize)
    for start in range(0, src.shape[0], step):
        bands = {all_low: src[start : start + step]}
        for axis in reversed(range(n_axes)):
            split: dict[str, NDArray[Any]] = {}
            for key, band in bands.items():
                low, high = _split(band, axis, p.detail_dtype, lossless)
                split[key] = low
                split[key[:axis] + "d" + key[axis + 1 :]] = high
            bands = split
        row = start // 2
        for key, band in bands.items():
            target = approx if key == all_low else details[key]
            target[row : row + band.shape[0]] = band
    return approx, details


def _inverse_cycle_numpy(approx: NDArray[Any], details: dict[str, NDArray[Any]], n_axes: int, p: Plan,
                         parent: tuple[int, ...], out: NDArray[Any]) -> NDArray[Any]:
    lossless = p.mode == "lossless"
    all_low = "a" * n_axes
    step = _slab_planes(parent, p.approx_dtype.itemsize)
    for start in range(0, parent[0], step):
        stop = min(start + step, parent[0])
        rows = slice(start // 2, start // 2 + (stop - start + 1) // 2)
        bands = {k: v[rows] for k, v in details.items()}
        bands[all_low] = approx[rows]
        for axis in range(n_axes):
            n = stop - start if axis == 0 else parent[axis]
            merged: dict[str, NDArray[Any]] = {}
            for key, band in bands.items():
                if key[axis] == "d":
                    continue
                partner = bands[key[:axis] + "d" + key[axis + 1 :]]
                dtype = p.approx_dtype if key == all_low else p.detail_dtype
                merged[key] = _merge(band, partner, axis, n, dtype, lossless)
            bands = merged
        out[start:stop] = bands[all_low]
    return out


def _canonical(p: Plan, shape: tuple[int, ...]) -> tuple[int, ...]:
    return tuple(shape[a] for a in p.axes) + (() if p.channel_axis is None else (shape[p.channel_axis],))


def _canonical_shapes(p: Plan, level: int) -> dict[str, tuple[int, ...]]:
    return {k: _canonical(p, s) for k, s in p.subband_shapes(level).items()}


# --- the compiled kernel ----------------------------------------------------------------

# (approximation dtype, detail dtype) -> the kernel's type code
_KERNEL_CODES = {
    ("u1", "i2"): 0, ("i1", "i2"): 1, ("u2", "i4"): 2, ("i2", "i4"): 3,
    ("u4", "i8"): 4, ("i4", "i8"): 5, ("i8", "i8"): 6,
    ("u2", "i2"): 7, ("i2", "i2"): 8, ("u4", "i4"): 9, ("i4", "i4"): 10,  # narrowed by a known span
}


def _kernel_code(p: Plan) -> int | None:
    if p.mode != "lossless" or len(p.axes) > 3:
        return None
    key = (p.approx_dtype.str[1:], p.detail_dtype.str[1:])
    return _KERNEL_CODES.get(key)


def _as_3d(shape: tuple[int, ...], n_axes: int, channels: bool) -> tuple[int, int, int, int]:
    z, y, x = (1,) * (3 - n_axes) + tuple(shape[:n_axes])
    return z, y, x, (shape[-1] if channels else 1)


def _keys_3d(n_axes: int) -> list[str]:
    """The 3-D kernel's seven subbands, each mapped to the n-D key or '' if empty."""
    pad = 3 - n_axes
    return [k[pad:] if k[:pad] == "a" * pad else "" for k in subband_keys(3)]


def _forward_cycle_compiled(src: NDArray[Any], n_axes: int, p: Plan, level: int, code: int
                            ) -> tuple[NDArray[Any], dict[str, NDArray[Any]]]:
    shapes = _canonical_shapes(p, level)
    approx = np.empty(_canonical(p, p.approx_shape(level)), p.approx_dtype)
    details = {k: np.empty(s, p.detail_dtype) for k, s in shapes.items()}
    empty = np.empty(0, p.detail_dtype)
    outs = tuple(details[k] if k else empty for k in _keys_3d(n_axes))
    shape = _as_3d(src.shape, n_axes, p.channel_axis is not None)
    _kernel.forward_cycle(code, shape, np.ascontiguousarray(src), approx, outs)
    return approx, details


def _inverse_cycle_compiled(approx: NDArray[Any], details: dict[str, NDArray[Any]], n_axes: int, p: Plan,
                            parent: tuple[int, ...], code: int, out: NDArray[Any]) -> NDArray[Any]:
    empty = np.empty(0, p.detail_dtype)
    ins = tuple(np.ascontiguousarray(details[k]) if k else empty for k in _keys_3d(n_axes))
    shape = _as_3d(parent, n_axes, p.channel_axis is not None)
    # the kernel writes a C-contiguous buffer; any other target gets the result copied in
    target = out if out.flags.c_contiguous else np.empty(parent, p.approx_dtype)
    _kernel.inverse_cycle(code, shape, np.ascontiguousarray(approx), ins, target)
    if target is not out:
        out[...] = target
    return out


def _use_kernel(p: Plan, backend: Backend) -> int | None:
    if backend not in ("auto", "numpy", "compiled"):
        raise InvalidInputError(f"backend must be 'auto', 'numpy' or 'compiled', got {backend!r}")
    code = _kernel_code(p)
    if backend == "compiled":
        if _kernel is None:
            raise InvalidInputError("the compiled kernel is not built in this installation")
        if code is None:
            raise InvalidInputError(f"the compiled kernel does not handle mode={p.mode!r} with {len(p.axes)} axes")
        return code
    if backend == "numpy" or not compiled_kernel_available():
        return None
    return code


# --- public API ----------------------------------------------------------------------


def _check_array(data: object) -> NDArray[Any]:
    if isinstance(data, np.ndarray):
        array = data
    else:
        try:
            array = np.asarray(data)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"cannot make an array from {type(data).__name__}: {exc}") from exc
    if array.dtype.kind in "cOSUVMmb":
        raise UnsupportedDtypeError(
            f"dtype {array.dtype} cannot be transformed: expected a signed/unsigned integer "
            "or float16/32/64 array"
        )
    if array.ndim == 0:
        raise InvalidInputError("a 0-dimensional array cannot be transformed")
    if array.size == 0:
        raise InvalidInputError(f"the array of shape {array.shape} is empty; nothing to transform")
    return array


def forward(
    data: NDArray[Any],
    levels: int,
    *,
    mode: Mode = "lossless",
    channel_axis: int | None = None,
    backend: Backend = "auto",
) -> Decomposition:
    """Decompose ``data`` by ``levels`` Haar cycles.

    ``channel_axis`` names an axis that is not transformed (e.g. RGBA). ``backend``
    picks the fused C kernel or the numpy reference; ``"auto"`` uses the kernel when it
    is built and handles the case (lossless, up to three axes).
    """
    array = _check_array(data)
    p = plan(array.shape, levels, array.dtype, mode=mode, channel_axis=channel_axis)
    return decompose(array, p, backend=backend)


def decompose(array: NDArray[Any], p: Plan, *, backend: Backend = "auto") -> Decomposition:
    """:func:`forward` for a given plan (which may come from a larger volume: a brick of
    it may have fewer levels than ``p.levels`` would need, and then gets empty cycles)."""
    n_axes = len(p.axes)
    code = _use_kernel(p, backend)
    work = to_work_domain(array, p)
    if p.channel_axis is not None:
        work = np.moveaxis(work, p.channel_axis, -1)
    details: list[dict[str, NDArray[Any]]] = []
    current = work
    for level in range(1, p.levels + 1):
        if code is None:
            current, bands = _forward_cycle_numpy(current, n_axes, p, level)
        else:
            current, bands = _forward_cycle_compiled(current, n_axes, p, level, code)
        details.append({k: _user_axes(p, v) for k, v in bands.items()})
    if p.levels == 0:
        current = np.array(current, dtype=p.approx_dtype, copy=True)
    return Decomposition(p, _user_axes(p, current), tuple(details))


def inverse(decomposition: Decomposition, level: int = 0, *, backend: Backend = "auto") -> NDArray[Any]:
    """Reconstruct the approximation after ``level`` cycles (0 = the full-resolution data).

    Lossless mode returns the input dtype (in native byte order) at every level, exact
    at level 0; average mode returns float64 means.
    """
    p = decomposition.plan
    p.approx_shape(level)  # validates the level
    code = _use_kernel(p, backend)
    current = _canonical_array(p, decomposition.approx)
    if level == p.levels:
        current = current.copy()  # never hand out the decomposition's own buffer
    for k in range(p.levels, level, -1):
        bands = {key: _canonical_array(p, v) for key, v in decomposition.details[k - 1].items()}
        current = _inverse_cycle(current, bands, p, _canonical(p, p.approx_shape(k - 1)), code)
    return from_work_domain(_user_axes(p, current), p)


def _inverse_cycle(approx: NDArray[Any], details: dict[str, NDArray[Any]], p: Plan, parent: tuple[int, ...],
                   code: int | None, out: NDArray[Any] | None = None) -> NDArray[Any]:
    if out is None:
        out = np.empty(parent, p.approx_dtype)
    if code is None:
        return _inverse_cycle_numpy(approx, details, len(p.axes), p, parent, out)
    return _inverse_cycle_compiled(approx, details, len(p.axes), p, parent, code, out)


def inverse_cycle_block(approx: NDArray[Any], details: dict[str, NDArray[Any]], p: Plan, parent: tuple[int, ...],
                        *, backend: Backend = "auto", out: NDArray[Any] | None = None) -> NDArray[Any]:
    """Undo one cycle on a block: ``approx`` and ``details`` cover coefficients
    ``[lo, hi)`` of one level (canonical layout: transformed axes, then channels) and
    ``parent`` is the block's shape one level finer, starting at ``2 * lo``; the result
    is written into ``out`` (of that shape and the approximation dtype) when given, and
    returned.

    Each coefficient yields two samples, and a block that ends at an odd volume edge
    carries its last sample, so the block of the reconstruction is exact.
    """
    parent = tuple(parent)
    if out is not None and (out.shape != parent or out.dtype != p.approx_dtype):
        raise InvalidInputError(f"out is {out.dtype} {out.shape}, expected {p.approx_dtype} {parent}")
    return _inverse_cycle(approx, details, p, parent, _use_kernel(p, backend), out)


def to_work_domain(data: NDArray[Any], p: Plan) -> NDArray[Any]:
    """``data`` in the integers the lossless transform works on (floats bit-mapped)."""
    return _to_work(data, p.approx_dtype) if p.mode == "lossless" else data.astype(np.float64, copy=False)


def from_work_domain(work: NDArray[Any], p: Plan) -> NDArray[Any]:
    """The inverse of :func:`to_work_domain` (average mode stays float64)."""
    return _from_work(work, p.dtype) if p.mode == "lossless" else work


def _canonical_array(p: Plan, array: NDArray[Any]) -> NDArray[Any]:
    return array if p.channel_axis is None else np.moveaxis(array, p.channel_axis, -1)


def _user_axes(p: Plan, array: NDArray[Any]) -> NDArray[Any]:
    return array if p.channel_axis is None else np.moveaxis(array, -1, p.channel_axis)

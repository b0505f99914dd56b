"""Section 3: the transform's forward and inverse throughput per dtype, for the compiled
kernel and the numpy fallback, against PyWavelets and the memory-copy ceiling."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.ceilings import KERNEL_FORWARD, KERNEL_FORWARD_32, KERNEL_INVERSE, KERNEL_INVERSE_32, MEMCPY
from haarvol.bench.report import CEILING, NOT_INSTALLED, Context, Section, Table, Volume, best_of, optional, save_plot

__all__ = ["run", "methods"]

SLOW_SECONDS = 2.0


@dataclass
class Method:
    label: str
    forward: Callable[[NDArray[Any], int], Any]
    inverse: Callable[[Any], NDArray[Any]]
    levels: Callable[[tuple[int, ...], int], int] = lambda shape, levels: levels   # the levels it runs


def methods() -> list[Method | str]:
    """haarvol's backends that run here, then PyWavelets (or why it is missing)."""
    import haarvol

    out: list[Method | str] = []
    if haarvol.compiled_kernel_available():
        out.append(Method("haarvol compiled kernel", lambda x, L: haarvol.forward(x, L, backend="compiled"),
                          lambda d: haarvol.inverse(d, backend="compiled")))
    else:
        out.append("haarvol compiled kernel: not built in this installation")
    out.append(Method("haarvol numpy fallback", lambda x, L: haarvol.forward(x, L, backend="numpy"),
                      lambda d: haarvol.inverse(d, backend="numpy")))
    pywt = optional("pywt")
    if pywt is None:
        out.append(f"PyWavelets: {NOT_INSTALLED}")
    else:
        # PyWavelets stops where a level would have an axis shorter than the filter
        out.append(Method("PyWavelets", lambda x, L: pywt.wavedecn(x, "haar", level=L),
                          lambda c: pywt.waverecn(c, "haar"),
                          lambda shape, L: min(L, pywt.dwtn_max_level(shape, "haar"))))
    return out


def exact(method: Method, x: NDArray[Any], decomposition: Any) -> bool | float:
    """haarvol: bit-exact round trip; PyWavelets (float64 for integers): its max abs error."""
    rec = method.inverse(decomposition)[tuple(slice(0, n) for n in x.shape)]   # pywt pads odd lengths
    if method.label.startswith("haarvol"):
        return rec.dtype == x.dtype and np.array_equal(rec, x)
    return float(np.max(np.abs(rec.astype(np.float64) - x)))


def copy_mb_s(x: NDArray[Any], repeat: int) -> float:
    dst = np.empty_like(x)
    np.copyto(dst, x)   # fault the pages in, untimed
    return x.nbytes / best_of(lambda: np.copyto(dst, x), repeat) / 1e6


def throughput(method: Method, x: NDArray[Any], levels: int, repeat: int) -> tuple[float, float, bool | float, int]:
    """Forward and inverse MB/s, the warm-up round trip's check, and the repeats used:
    one when the warm-up took over :data:`SLOW_SECONDS` (the full run stays short)."""
    t0 = time.perf_counter()
    decomposition = method.forward(x, levels)
    check = exact(method, x, decomposition)
    if time.perf_counter() - t0 > SLOW_SECONDS:
        repeat = 1
    fwd = x.nbytes / best_of(lambda: method.forward(x, levels), repeat) / 1e6
    inv = x.nbytes / best_of(lambda: method.inverse(decomposition), repeat) / 1e6
    return fwd, inv, check, repeat


def run(ctx: Context) -> Section:
    import haarvol

    section = Section("3. The transform")
    repeat = 2 if ctx.quick else 3
    colin, ct = ctx.volumes
    # (name, array, the volume whose kernel ceilings bound it, those ceilings): float32 runs the kernel on int32
    arrays = [(f"uint8 ({colin.name})", colin.data, colin, (KERNEL_FORWARD, KERNEL_INVERSE)),
              (f"int16 ({ct.name})", ct.data, ct, (KERNEL_FORWARD, KERNEL_INVERSE)),
              (f"float32 ({ct.name} as float32)", ct.data.astype(np.float32), ct,
               (KERNEL_FORWARD_32, KERNEL_INVERSE_32))]
    section.text(
        "`haarvol.forward(x, L)` and `haarvol.inverse(d)` with all levels (`haarvol.max_levels`), per backend, "
        "against `pywt.wavedecn` / `pywt.waverecn` ('haar', as many levels up to `pywt.dwtn_max_level`; "
        "integers become float64 there) and "
        "`numpy.copyto` into a preallocated array of the same dtype (the memory-bandwidth ceiling: each byte "
        "read and written once). MB/s = input bytes ÷ 10⁶ ÷ seconds, best of N timed calls (N = "
        f"{repeat}, or 1 where the untimed warm-up round trip, the one checked, took over {SLOW_SECONDS:g} s) "
        "with the garbage collector off inside each. Single process, not pinned; every method is "
        "single-threaded. *÷ ceiling*: against section 0's `numpy.copyto` (memcpy) for the copy, and for the "
        "transforms its compiled kernel alone, one cycle forward or back with preallocated outputs (on an int32 "
        "copy for float32, whose order-preserving map the kernel lifts); all levels do about 8/7 of one "
        "cycle's work.",
        "")
    results: dict[str, dict[str, tuple[float, float]]] = {}
    for name, x, volume, (forward_ceiling, inverse_ceiling) in arrays:
        ctx.log(f"[3] {name}")
        levels = haarvol.max_levels(x.shape)

        def bound(ceiling: str, mb_s: float, x: NDArray[Any] = x, volume: Volume = volume) -> str:
            return ctx.bound(volume, ceiling, x.size, x.nbytes / mb_s / 1e6)

        table = Table(["method", "levels", "forward MB/s", "inverse MB/s", "round trip", "N", f"{CEILING} (forward)",
                       f"{CEILING} (inverse)"])
        copy = copy_mb_s(x, max(repeat, 5))   # cheap: a few more repeats steady the ceiling
        table.add("numpy.copyto", "", copy, copy, "", max(repeat, 5), bound(MEMCPY, copy), bound(MEMCPY, copy))
        results[name] = {"numpy.copyto": (copy, copy)}
        has_pywt = False
        for method in methods():
            if isinstance(method, str):
                label, why = method.split(": ", 1)
                table.add(label, "", why, why, "", "", "", "")
                continue
            runs = method.levels(x.shape, levels)
            fwd, inv, check, used = throughput(method, x, runs, repeat)
            table.add(method.label, runs, fwd, inv,
                      ("bit-exact" if check else "NOT EXACT") if isinstance(check, bool) else f"max abs {check:.3g}",
                      used, bound(forward_ceiling, fwd), bound(inverse_ceiling, inv))
            results[name][method.label] = (fwd, inv)
            has_pywt |= method.label == "PyWavelets"
        table.ratio("forward MB/s", "numpy.copyto")
        table.ratio("inverse MB/s", "numpy.copyto")
        if has_pywt:
            table.ratio("forward MB/s", "PyWavelets")
            table.ratio("inverse MB/s", "PyWavelets")
        section.table(f"{name}, {'×'.join(map(str, x.shape))}, {x.nbytes:,} bytes", table)

    def draw(axes: list[Any]) -> None:
        for ax, direction in zip(axes, (0, 1)):
            labels = list(dict.fromkeys(k for r in results.values() for k in r))
            width = 0.8 / len(labels)
            for i, label in enumerate(labels):
                values = [results[name].get(label, (0.0, 0.0))[direction] for name in results]
                ax.bar([j + i * width for j in range(len(results))], values, width, label=label)
            ax.set_xticks([j + 0.4 - width / 2 for j in range(len(results))])
            ax.set_xticklabels([n.split(" (")[0] for n in results])
            ax.set_yscale("log")
            ax.set_ylabel("MB/s of input")
            ax.set_title("forward" if direction == 0 else "inverse")
            ax.grid(True, axis="y", alpha=0.3)
            ax.legend(fontsize=7)

    save_plot(ctx, section, "bench-transform.png", draw, panels=2, title="Transform throughput per dtype")
    return section

#!/usr/bin/env python
"""Throughput and round-trip benchmark of haarvol's 3-D Haar transform.

Times ``haarvol.forward`` / ``haarvol.inverse`` on a ``size**3`` volume (uint8, uint16,
float32), with one level and with all levels, for

* the fused C kernel (``backend="compiled"``, lossless),
* the pure-numpy reference (``backend="numpy"``, lossless),
* ``mode="average"`` (float64, numpy),
* PyWavelets ``wavedecn`` / ``waverecn`` with the ``'haar'`` wavelet,
* ``numpy.copyto(dst, src)`` of the same array: the memory-bandwidth ceiling,

side by side in one run, on the same array per dtype. Throughput is MB/s (10**6 bytes)
of *input* bytes (``x.nbytes``) for both directions, best of N ``time.perf_counter``
repeats after one untimed warm-up run per method (the warm-up's round trip is also the
one whose reconstruction error is reported). The process is pinned to one CPU when the
OS allows it. The markdown report is printed to stdout and written atomically.

Usage::

    python benchmarks/bench_transform.py [--size 256] [--repeat 3] [-o docs/BENCHMARKS-transform.md]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import gc
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import haarvol
from machine import cpu_model, write_atomic  # noqa: E402 - beside this script

try:
    import resource  # minor page faults per timed call (Unix only)
except ImportError:
    resource = None

try:
    import pywt
except ImportError:  # the report says so; every other row still runs
    pywt = None

TARGET_MB_S = 1000.0  # "at least 1 GB/s forward and inverse for uint8 on one core"
DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))
DEFAULT_OUTPUT = os.path.normpath(
    os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir, "docs", "BENCHMARKS-transform.md")
)


# --- machine and process -----------------------------------------------------------


def pin_to_one_cpu() -> str:
    """Pin this process (all its threads) to one CPU; return a sentence saying what happened."""
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (os.sched_setaffinity is not available on this platform)"
    try:
        allowed = sorted(os.sched_getaffinity(0))
        cpu = allowed[0]
        os.sched_setaffinity(0, {cpu})
        now = sorted(os.sched_getaffinity(0))
    except OSError as exc:
        return f"not pinned (os.sched_setaffinity failed: {exc})"
    if now != [cpu]:
        return f"pinning to CPU {cpu} requested but affinity is {now}"
    return f"pinned to logical CPU {cpu} with os.sched_setaffinity (of {len(allowed)} allowed)"



def machine_lines(pin_note: str) -> list[str]:
    try:
        allowed = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        allowed = None
    kernel = "built" if haarvol.compiled_kernel_available() else "NOT available"
    if os.environ.get("HAARVOL_KERNEL"):
        kernel += f" (HAARVOL_KERNEL={os.environ['HAARVOL_KERNEL']!r})"
    return [
        f"- Date: {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M:%S UTC')}",
        f"- Platform: {platform.platform()} ({platform.machine()})",
        f"- CPU: {cpu_model()}",
        f"- Logical CPUs: {os.cpu_count()}" + (f" (usable by this process now: {allowed})" if allowed else ""),
        f"- Pinning: {pin_note}",
        f"- Python: {platform.python_version()} ({platform.python_implementation()}), {sys.executable}",
        f"- numpy: {np.__version__}; PyWavelets: {pywt.__version__ if pywt else 'not installed'}; "
        f"haarvol: {haarvol.__version__}, compiled kernel {kernel}",
    ]


# --- data ---------------------------------------------------------------------------


def make_field(n: int, seed: int = 20240607) -> np.ndarray:
    """A smooth field plus noise in [0, 1] (float32): Gaussian blobs, a slow ramp, a
    sharp-edged 'dense' region and Gaussian noise (sigma 0.01)."""
    rng = np.random.default_rng(seed)
    t = (np.arange(n, dtype=np.float32) + 0.5) / n
    z, y, x = t[:, None, None], t[None, :, None], t[None, None, :]
    v = 0.15 * z + 0.10 * y + 0.05 * x  # a slow ramp (broadcast to the full volume)
    v = np.broadcast_to(v, (n, n, n)).astype(np.float32)
    for _ in range(6):  # separable Gaussian blobs: one full-volume multiply-add each
        c = rng.uniform(0.15, 0.85, 3).astype(np.float32)
        s = np.float32(rng.uniform(0.08, 0.25))
        w = np.float32(rng.uniform(0.2, 0.6))
        g = [np.exp(-(((t - ci) / s) ** 2)).astype(np.float32) for ci in c]
        v += w * (g[0][:, None, None] * g[1][None, :, None] * g[2][None, None, :])
    v += np.float32(0.25) * (v > np.float32(0.7))  # an edge, as in tissue/bone boundaries
    v -= v.min()
    v /= v.max()
    v += rng.standard_normal(v.shape, dtype=np.float32) * np.float32(0.01)
    np.clip(v, 0.0, 1.0, out=v)
    return v


def quantise(v: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype.kind == "f":
        return np.ascontiguousarray(v, dtype=dtype)
    top = np.iinfo(dtype).max
    return np.ascontiguousarray(np.rint(v * np.float32(top)), dtype=np.float32).astype(dtype)


# --- measurement --------------------------------------------------------------------


def _minor_faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt if resource else -1


def best_time(fn: Callable[[], object], repeats: int) -> tuple[float, int]:
    """Best wall time of ``repeats`` calls and the minor page faults of that call (-1 if
    unknown); the result is dropped outside the timed region."""
    best, best_faults = math.inf, -1
    for _ in range(repeats):
        gc.collect()
        gc.disable()
        try:
            f0 = _minor_faults()
            t0 = time.perf_counter()
            result = fn()
            t1 = time.perf_counter()
            f1 = _minor_faults()
        finally:
            gc.enable()
        del result
        if t1 - t0 < best:
            best, best_faults = t1 - t0, (f1 - f0 if f0 >= 0 else -1)
    return best, best_faults


def errors(rec: np.ndarray, x: np.ndarray) -> tuple[float, float, bool]:
    """(max abs error, RMSE, bit-exact) of ``rec`` against ``x``, in float64, by slabs."""
    if rec.shape != x.shape:
        raise AssertionError(f"reconstruction has shape {rec.shape}, expected {x.shape}")
    exact = rec.dtype == x.dtype and np.array_equal(
        rec.view(f"u{x.dtype.itemsize}"), x.view(f"u{x.dtype.itemsize}")
    )
    worst, sq = 0.0, 0.0
    step = max(1, (1 << 23) // max(1, x[0].size))
    for i in range(0, x.shape[0], step):
        d = rec[i : i + step].astype(np.float64) - x[i : i + step].astype(np.float64)
        worst = max(worst, float(np.max(np.abs(d))))
        sq += float(np.dot(d.ravel(), d.ravel()))
    return worst, math.sqrt(sq / x.size), bool(exact)


@dataclass
class Method:
    key: str
    label: str
    forward: Callable[[np.ndarray, int], object]
    inverse: Callable[[object, np.ndarray], np.ndarray]  # (decomposition, x) -> array shaped like x
    levels: Callable[[tuple[int, ...], int], int]  # (shape, requested) -> levels it runs
    slow: bool = False


def compiled_backend_works() -> bool:
    """Whether ``backend="compiled"`` runs here (it refuses when the kernel is not built)."""
    try:
        haarvol.forward(np.zeros((2, 2, 2), np.uint8), 1, backend="compiled")
    except haarvol.HaarvolError:
        return False
    return True


def haarvol_methods() -> list[Method]:
    same = lambda shape, L: L  # noqa: E731
    methods = []
    if compiled_backend_works():
        methods.append(Method(
            "compiled", "haarvol compiled kernel (lossless)",
            lambda x, L: haarvol.forward(x, L, backend="compiled"),
            lambda d, x: haarvol.inverse(d, backend="compiled"), same))
    methods.append(Method(
        "numpy", "haarvol numpy fallback (lossless)",
        lambda x, L: haarvol.forward(x, L, backend="numpy"),
        lambda d, x: haarvol.inverse(d, backend="numpy"), same))
    methods.append(Method(
        "average", 'haarvol mode="average" (numpy, float64)',
        lambda x, L: haarvol.forward(x, L, mode="average", backend="numpy"),
        lambda d, x: haarvol.inverse(d, backend="numpy"), same))
    if pywt is not None:
        def pywt_levels(shape: tuple[int, ...], L: int) -> int:
            top = pywt.dwtn_max_level(shape, "haar")
            return L if L < haarvol.max_levels(shape) else top

        def pywt_inverse(coeffs: object, x: np.ndarray) -> np.ndarray:
            rec = pywt.waverecn(coeffs, "haar")
            return rec[tuple(slice(0, n) for n in x.shape)]  # odd lengths come back padded

        methods.append(Method(
            "pywt", "PyWavelets wavedecn/waverecn 'haar'",
            lambda x, L: pywt.wavedecn(x, "haar", level=L), pywt_inverse, pywt_levels, slow=True))
    return methods


@dataclass
class Row:
    dtype: str
    levels_label: str
    method: Method | None  # None: numpy.copyto
    levels: int
    fwd_s: float
    inv_s: float
    nbytes: int
    repeats: int
    faults: tuple[int, int] = (-1, -1)
    err: tuple[float, float, bool] | None = None
    out_dtype: str = ""
    notes: list[str] = field(default_factory=list)

    def fwd_mb_s(self) -> float:
        return self.nbytes / self.fwd_s / 1e6

    def inv_mb_s(self) -> float:
        return self.nbytes / self.inv_s / 1e6


def bench_copy(x: np.ndarray, repeats: int) -> tuple[float, int]:
    dst = np.empty_like(x)
    np.copyto(dst, x)  # fault the pages in; untimed
    return best_time(lambda: np.copyto(dst, x), repeats)


def bench_method(m: Method, x: np.ndarray, L: int, repeats: int, slow_seconds: float):
    t0 = time.perf_counter()
    dec = m.forward(x, L)  # warm-up, untimed; also the round trip whose error is reported
    rec = m.inverse(dec, x)
    warm = time.perf_counter() - t0
    err = errors(rec, x)
    out_dtype = str(rec.dtype)
    del rec
    reps = repeats if warm <= slow_seconds else max(1, min(repeats, 2))
    fwd, fwd_faults = best_time(lambda: m.forward(x, L), reps)
    inv, inv_faults = best_time(lambda: m.inverse(dec, x), reps)
    del dec
    return fwd, inv, reps, (fwd_faults, inv_faults), err, out_dtype


# --- report -------------------------------------------------------------------------


def fmt_ratio(a: float, b: float | None) -> str:
    return "—" if b is None or b == 0 else f"{a / b:.2f}×"


def fmt_faults(f: tuple[int, int]) -> str:
    return "n/a" if f[0] < 0 else f"{f[0]:,} / {f[1]:,}"


def fmt_err(v: float) -> str:
    return "0" if v == 0 else f"{v:.3g}"


def render(args: argparse.Namespace, header: list[str], rows: list[Row], command: str, elapsed: float,
           slow_reps_note: str) -> str:
    n = args.size
    out = [
        "# haarvol transform throughput",
        "",
        f"Generated by `benchmarks/bench_transform.py`. Command (run from `{os.getcwd()}`):",
        "",
        "```",
        command,
        "```",
        "",
        "## Machine",
        "",
        *header,
        "",
        "## Method",
        "",
        f"- Volume {n}×{n}×{n}, one C-contiguous array per dtype, the same array for every method "
        "of that dtype: a smooth field (Gaussian blobs, a ramp, one sharp-edged region) plus "
        "Gaussian noise (σ = 1% of range), in [0, 1], quantised to the full uint8 / uint16 range; "
        "float32 keeps the [0, 1] values.",
        "- Throughput = input bytes (`x.nbytes`) / time, in MB/s (10⁶ B/s), for forward and inverse "
        "alike; best of N `time.perf_counter()` runs after one untimed warm-up per method "
        "(gc disabled inside each timed call). Forward = `forward(x, L)` (or `pywt.wavedecn`); "
        "inverse = `inverse(dec)` back to full resolution (or `pywt.waverecn`).",
        f"- N = {args.repeat} (`--repeat`); {slow_reps_note} The `N` column gives what each row used.",
        "- `numpy.copyto(dst, src)` into a preallocated array of the same dtype is the "
        "memory-bandwidth ceiling (it reads and writes each input byte once); it has no "
        "levels, so its one row per dtype is the reference for both level settings.",
        "- Times include allocating the outputs, as a caller sees them. *Page faults* are the "
        "process's minor page faults during the best timed call (`resource.getrusage`): first "
        "touches of memory the allocator freshly mapped from the OS (4 KiB each). They depend "
        "on the C allocator's state, explain most run-to-run and level-to-level differences of "
        "the fast rows, and are part of the measured time.",
        "- \"all\" levels: `haarvol.max_levels(shape)` for haarvol, "
        "`pywt.dwtn_max_level(shape, 'haar')` for PyWavelets (equal for power-of-two sizes).",
        "- PyWavelets converts integer input to float64 (float32 input stays float32) and uses its "
        "default `mode='symmetric'` extension (no padding is needed for even lengths; odd "
        "lengths come back one sample longer and are cropped). `mode=\"average\"` works in float64.",
        "- Reconstruction error: `inverse(forward(x))` (warm-up run) against `x`, differences in "
        "float64; *bit-exact* = same dtype and identical bytes (\"values only\": every value equal, "
        "but returned in another dtype). Lossless rows must be bit-exact.",
        "",
        "## Throughput",
        "",
        "| dtype | levels | method | forward MB/s | inverse MB/s | fwd / copyto | inv / copyto "
        "| fwd / pywt | inv / pywt | N | page faults fwd / inv |",
        "|---|---|---|--:|--:|--:|--:|--:|--:|--:|--:|",
    ]
    copy_mb = {r.dtype: r.fwd_mb_s() for r in rows if r.method is None}
    pywt_rows = {(r.dtype, r.levels_label): r for r in rows if r.method is not None and r.method.key == "pywt"}
    for r in rows:
        c = copy_mb.get(r.dtype)
        if r.method is None:
            label = "numpy.copyto (memory ceiling)"
            levels = "—"
            vs_p_f = vs_p_i = "—"
        else:
            label = r.method.label
            levels = f"{r.levels_label} ({r.levels})" if r.levels_label == "all" else r.levels_label
            pr = pywt_rows.get((r.dtype, r.levels_label))
            vs_p_f = fmt_ratio(r.fwd_mb_s(), pr.fwd_mb_s() if pr else None)
            vs_p_i = fmt_ratio(r.inv_mb_s(), pr.inv_mb_s() if pr else None)
        out.append(
            f"| {r.dtype} | {levels} | {label} | {r.fwd_mb_s():,.0f} | {r.inv_mb_s():,.0f} | "
            f"{fmt_ratio(r.fwd_mb_s(), c)} | {fmt_ratio(r.inv_mb_s(), c)} | {vs_p_f} | {vs_p_i} | {r.repeats} | {fmt_faults(r.faults)} |"
        )
    out += [
        "",
        "## Reconstruction error of inverse(forward(x))",
        "",
        "| dtype | levels | method | output dtype | max abs error | RMSE | bit-exact |",
        "|---|---|---|---|--:|--:|---|",
    ]
    failures = []
    for r in rows:
        if r.method is None or r.err is None:
            continue
        worst, rmse, exact = r.err
        levels = f"{r.levels_label} ({r.levels})" if r.levels_label == "all" else r.levels_label
        out.append(f"| {r.dtype} | {levels} | {r.method.label} | {r.out_dtype} | {fmt_err(worst)} | "
                   f"{fmt_err(rmse)} | {'yes' if exact else ('values only' if worst == 0 else 'no')} |")
        if r.method.key in ("compiled", "numpy") and not exact:
            failures.append(f"{r.method.label}, {r.dtype}, {levels} levels")
    out += ["", "## Target: ≥ 1 GB/s forward and inverse for uint8 on one core", ""]
    target = [r for r in rows if r.method is not None and r.method.key == "compiled" and r.dtype == "uint8"]
    if not target:
        out.append("- Not measured: the compiled kernel is not built in this installation.")
    for r in target:
        ok = r.fwd_mb_s() >= TARGET_MB_S and r.inv_mb_s() >= TARGET_MB_S
        lv = "1 level" if r.levels_label == "1" else f"all ({r.levels}) levels"
        out.append(f"- compiled kernel, uint8, {lv}: forward {r.fwd_mb_s():,.0f} MB/s, "
                   f"inverse {r.inv_mb_s():,.0f} MB/s: **{'met' if ok else 'NOT met'}**"
                   + ("" if args.pinned else " (process was NOT pinned to one core)"))
    if failures:
        out += ["", "**LOSSLESS ROUND TRIP FAILED** for: " + "; ".join(failures)]
    out += ["", f"Total benchmark wall time: {elapsed:.1f} s.", ""]
    return "\n".join(out)



def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=256, help="edge length of the cubic volume (default 256)")
    parser.add_argument("--repeat", type=int, default=3, help="timed repeats per method, best taken (default 3)")
    parser.add_argument("--slow-seconds", type=float, default=2.5,
                        help="a method whose warm-up round trip takes longer than this gets at most 2 "
                             "repeats (default 2.5)")
    parser.add_argument("-o", "--output", default=DEFAULT_OUTPUT, help="markdown report path "
                        "(default docs/BENCHMARKS-transform.md)")
    args = parser.parse_args(argv)
    if args.size < 2:
        parser.error("--size must be at least 2")
    if args.repeat < 1:
        parser.error("--repeat must be at least 1")
    command = shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(["bench_transform", *argv])

    started = time.perf_counter()
    pin_note = pin_to_one_cpu()
    args.pinned = pin_note.startswith("pinned to")
    header = machine_lines(pin_note)
    for line in header:
        print(line, file=sys.stderr)

    n = args.size
    shape = (n, n, n)
    all_levels = haarvol.max_levels(shape)
    level_settings = [("1", 1)] + ([("all", all_levels)] if all_levels != 1 else [])
    methods = haarvol_methods()
    field_ = make_field(n)
    rows: list[Row] = []
    reduced = []
    for dt in DTYPES:
        x = quantise(field_, dt)
        name = str(dt)
        t, flt = bench_copy(x, max(args.repeat, 5))  # cheap: a few extra repeats steady the ceiling
        rows.append(Row(name, "—", None, 0, t, t, x.nbytes, max(args.repeat, 5), (flt, flt)))
        print(f"{name:8s} copyto {x.nbytes / t / 1e6:10,.0f} MB/s", file=sys.stderr)
        for lab, L in level_settings:
            for m in methods:
                ml = m.levels(shape, L)
                fwd, inv, reps, faults, err, out_dtype = bench_method(m, x, ml, args.repeat, args.slow_seconds)
                if reps < args.repeat:
                    reduced.append(f"{m.label} {name} {lab}")
                row = Row(name, lab, m, ml, fwd, inv, x.nbytes, reps, faults, err, out_dtype)
                rows.append(row)
                print(f"{name:8s} L={lab:3s} {m.key:9s} fwd {row.fwd_mb_s():8,.0f} MB/s  inv {row.inv_mb_s():8,.0f} MB/s"
                      f"  N={reps}  faults={faults[0]}/{faults[1]}  maxerr={err[0]:.3g} rmse={err[1]:.3g} exact={err[2]}", file=sys.stderr)
        del x
    elapsed = time.perf_counter() - started
    copy_reps = max(args.repeat, 5)
    slow_note = (f"`numpy.copyto` uses {copy_reps} repeats (it is cheap). A method whose warm-up round trip "
                 f"took over {args.slow_seconds:g} s gets at most 2 repeats (`--slow-seconds`); ")
    slow_note += ("this happened for: " + "; ".join(reduced) + "." if reduced else "none needed that in this run.")
    text = render(args, header, rows, command, elapsed, slow_note)
    print(text)
    write_atomic(args.output, text)
    print(f"wrote {os.path.relpath(args.output)}", file=sys.stderr)
    lossless_ok = all(r.err[2] for r in rows if r.method is not None and r.method.key in ("compiled", "numpy"))
    return 0 if lossless_ok else 1


if __name__ == "__main__":
    sys.exit(main())

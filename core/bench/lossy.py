"""Section 8: the error-bounded lossy mode against SZ3 and ZFP at equal maximum error.

For each volume and bound ``E``: haarvol ``encode(..., max_error=E)`` in each store codec
of :data:`~haarvol.bench.rate.STORE_CODECS` (the compression ratio counts every file of
the store, metadata included; decoding is the progressive read of level 0), SZ3 in
absolute-error mode and ZFP in fixed-accuracy mode with tolerance ``E`` (both from
``imagecodecs``, on float32; integer volumes are cast). Every codec's actual maximum
error is measured on every voxel. One run each, wall time.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.rate import STORE_CODECS
from haarvol.bench.report import NOT_INSTALLED, Context, Section, Table, save_plot
from haarvol.codecs.base import Codec
from haarvol.errors import MissingDependencyError
from haarvol.volume.phantom import shepp_logan

__all__ = ["Row", "synthetic_field", "cases", "measure", "run"]

SZ3, ZFP = "SZ3 abs", "ZFP fixed accuracy"


@dataclass(frozen=True)
class Row:
    """One codec at one bound on one volume; ``error`` says why it has no figures."""

    volume: str
    max_error: float
    codec: str
    nbytes: int = 0
    ratio: float = 0.0
    encode_mb_s: float = 0.0
    decode_mb_s: float = 0.0
    measured_max_error: float = 0.0
    error: str = ""


def synthetic_field(n: int = 256, *, sigma: float = 1.0, seed: int = 0) -> NDArray[np.float32]:
    """A smooth 3-D field (sinusoids and a ramp, amplitude about 100) plus Gaussian noise
    of standard deviation ``sigma``, float32, ``n``**3 voxels."""
    axis = np.linspace(0.0, 1.0, n, dtype=np.float32)
    z, y, x = axis[:, None, None], axis[None, :, None], axis[None, None, :]
    field = 60 * np.sin(7 * x + 2 * z) * np.cos(5 * y) + 40 * z + 20 * np.sin(13 * (x + y))
    noise = np.random.default_rng(seed).normal(0.0, sigma, (n, n, n)).astype(np.float32)
    total: NDArray[np.float32] = (field + noise).astype(np.float32)
    return total


def cases(ctx: Context) -> list[tuple[str, NDArray[Any], tuple[float, ...]]]:
    """``(name, data, bounds)``: a float field, the bench's MRI, a noisy CT phantom
    (tiny with ``quick``, two bounds each)."""
    n = 32 if ctx.quick else 256
    mri = ctx.volumes[0]
    found = [
        (f"synthetic float32 {n}³ (smooth field + N(0, 1) noise)", synthetic_field(n), (0.1, 0.96, 4.0)),
        (f"{mri.name} {mri.data.dtype}", mri.data, (1, 2, 8)),
        (f"CT phantom int16 {n}³ (noise 20 HU)", shepp_logan((n, n, n), noise_hu=20.0, seed=1), (1, 5, 20)),
    ]
    return [(name, data, bounds[::2] if ctx.quick else bounds) for name, data, bounds in found]


def _max_error(reference: NDArray[Any], estimate: NDArray[Any]) -> float:
    return float(np.max(np.abs(reference.astype(np.float64) - estimate.astype(np.float64))))


def _haarvol(data: NDArray[Any], bound: float, label: str, codec: Codec, work: Path) -> Row:
    import haarvol

    source, store = work / "lossy-source.npy", work / "lossy-store.zarr"
    np.save(source, data)
    start = time.perf_counter()
    haarvol.encode(source, store, max_error=bound, codec=codec, overwrite=True)
    encoded = time.perf_counter() - start
    stored = sum(f.stat().st_size for f in store.rglob("*") if f.is_file())
    start = time.perf_counter()
    restored = haarvol.open(str(store)).read()
    decoded = time.perf_counter() - start
    shutil.rmtree(store)
    return Row("", bound, f"haarvol, {label}", stored, data.nbytes / stored, data.nbytes / encoded / 1e6,
               data.nbytes / decoded / 1e6, _max_error(data, restored))


def _imagecodecs(name: str, data: NDArray[Any], bound: float) -> Row:
    try:
        import imagecodecs
    except ImportError:
        raise MissingDependencyError("the lossy benchmark needs imagecodecs; pip install haarvol[bench]") from None
    values = np.ascontiguousarray(data, dtype=np.float32)
    start = time.perf_counter()
    if name == SZ3:
        encoded = imagecodecs.sz3_encode(values, mode="abs", abs=bound)
        coded = time.perf_counter() - start
        start = time.perf_counter()
        restored = imagecodecs.sz3_decode(encoded, shape=values.shape, dtype=values.dtype)
    else:
        # the stub types level as int; in accuracy mode it is the float tolerance
        encoded = imagecodecs.zfp_encode(values, level=bound, mode="accuracy")  # type: ignore[arg-type]
        coded = time.perf_counter() - start
        start = time.perf_counter()
        restored = imagecodecs.zfp_decode(encoded)
    decoded = time.perf_counter() - start
    return Row("", bound, name, len(encoded), data.nbytes / len(encoded), data.nbytes / coded / 1e6,
               data.nbytes / decoded / 1e6, _max_error(data, restored))


def measure(found: Sequence[tuple[str, NDArray[Any], Sequence[float]]], work: Path, *,
            codecs: Sequence[tuple[str, Codec]] = STORE_CODECS,
            progress: Callable[[str], None] | None = None) -> list[Row]:
    """haarvol with each ``(label, store codec)``, SZ3 and ZFP on every ``(name, data,
    bounds)`` case; ratios against ``data.nbytes`` (the source dtype's bytes, also for
    SZ3 and ZFP, which code a float32 copy). Without imagecodecs their rows say so."""
    rows = []
    for name, data, bounds in found:
        for bound in bounds:
            trials: list[tuple[str, Callable[[], Row]]] = [
                (f"haarvol, {label}", partial(_haarvol, data, bound, label, codec, work)) for label, codec in codecs]
            trials += [(codec, partial(_imagecodecs, codec, data, bound)) for codec in (SZ3, ZFP)]
            for label, trial in trials:
                try:
                    row = replace(trial(), volume=name)
                except MissingDependencyError:
                    row = Row(name, bound, label, error=NOT_INSTALLED)
                rows.append(row)
                if progress:
                    progress(f"[8] {name} E={bound:g} {row.codec}: {row.error or f'{row.ratio:.2f}x'}")
    return rows


def run(ctx: Context) -> Section:
    section = Section("8. Error-bounded lossy mode")
    section.text(
        "`haarvol.encode(..., max_error=E)` in each store codec against SZ3 (absolute error bound) and ZFP "
        "(fixed accuracy, tolerance E), both from `imagecodecs` on a float32 copy, at the same bound E. "
        "Compression ratio = source bytes / compressed bytes (haarvol: every file of the store, metadata "
        "included); MB/s of source bytes in wall time, one run each; decoding haarvol is opening the store and "
        "reading level 0. The measured max error is over every voxel, in float64; *within E* checks it "
        "against the bound.",
        "")
    rows = measure(cases(ctx), ctx.work, progress=ctx.log)
    baseline = f"haarvol, {STORE_CODECS[0][0]}"
    curves: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for volume in dict.fromkeys(r.volume for r in rows):
        curves[volume] = {}
        for bound in dict.fromkeys(r.max_error for r in rows if r.volume == volume):
            table = Table(["codec", "compressed bytes", "compression ratio", "encode MB/s", "decode MB/s",
                           "measured max error", "within E"])
            for r in (r for r in rows if r.volume == volume and r.max_error == bound):
                if r.error:
                    table.add(r.codec, r.error, None, None, None, None, None)
                    continue
                table.add(r.codec, r.nbytes, r.ratio, r.encode_mb_s, r.decode_mb_s, r.measured_max_error,
                          r.measured_max_error <= r.max_error)
                curves[volume].setdefault(r.codec, []).append((bound, r.ratio))
            table.ratio("compression ratio", SZ3)
            table.ratio("compression ratio", baseline)
            section.table(f"{volume}, E = {bound:g}", table)
    within = [r for r in rows if not r.error]
    sz3 = {(r.volume, r.max_error): r.ratio for r in within if r.codec == SZ3}
    ours = [r for r in within if r.codec.startswith("haarvol") and (r.volume, r.max_error) in sz3]
    wins = [r for r in ours if r.ratio >= sz3[r.volume, r.max_error]]
    section.text(
        f"The measured max error kept within E in {sum(r.measured_max_error <= r.max_error for r in within)} of "
        f"{len(within)} runs. haarvol reached SZ3's ratio (the target) in {len(wins)} of {len(ours)} runs"
        + (": " + ", ".join(f"{r.codec.removeprefix('haarvol, ')} on {r.volume} at E = {r.max_error:g}"
                            for r in wins) if wins else "") + ".", "")

    def draw(axes: list[Any]) -> None:
        for ax, (volume, plot) in zip(axes, curves.items()):
            for codec, points in plot.items():
                style = "o-" if codec.startswith("haarvol") else "s--"
                ax.plot([e for e, _ in points], [r for _, r in points], style, label=codec, markersize=4)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("max error bound E")
            ax.set_ylabel("compression ratio")
            ax.set_title(volume, fontsize=8)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6)

    save_plot(ctx, section, "bench-lossy.png", draw, panels=len(curves),
              title="Compression ratio against the max error bound: haarvol, SZ3, ZFP")
    return section

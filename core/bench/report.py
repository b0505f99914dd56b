"""The pieces every section of ``haarvol bench`` is made of: tables whose ratio columns
are computed from their absolute columns, number formatting, plots and the run context.

A ratio column is named ``"<absolute column> ÷ <row label>"``: each of its cells is that
row's absolute figure divided by the figure of the row whose first cell is ``<row
label>`` (the baseline, measured in the same run). The smoke test recomputes them from
the printed figures, so the convention is part of the report's format.

A *÷ ceiling* column (its name has no spaced ``÷``: it is not a row ratio) gives each
row's throughput as a multiple of the ceiling that bounds it, a figure of section 0
(:mod:`haarvol.bench.ceilings`), and names that ceiling: :meth:`Context.bound`.
"""

from __future__ import annotations

import gc
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.atomic import atomic_path
from haarvol.codecs.base import Codec

__all__ = ["RATIO", "NOT_INSTALLED", "CEILING", "NO_CEILINGS", "Table", "Section", "Context", "Volume", "fmt",
           "median_of", "best_of", "save_plot", "optional"]

RATIO = " ÷ "
NOT_INSTALLED = "not installed"
CEILING = "÷ ceiling"
NO_CEILINGS = "n/a (ceilings not run)"


def fmt(value: Any) -> str:
    """A cell: integers with thousands separators, floats to 4 significant digits (so a
    ratio recomputed from the printed figures agrees to 0.1%), text as it is."""
    if value is None:
        return "n/a"
    if isinstance(value, (bool, np.bool_)):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}"
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if math.isinf(value):
            return "exact" if value > 0 else "−∞"
        if math.isnan(value):
            return "n/a"
        if value == 0:
            return "0"
        if abs(value) >= 1e4:
            return f"{value:,.0f}"
        return f"{value:.4g}"
    return str(value)


@dataclass
class Table:
    """A markdown table; ``ratios`` maps a ratio column to (absolute column, baseline row
    label) and is filled in when the table is rendered."""

    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)
    ratios: list[tuple[str, str]] = field(default_factory=list)  # (absolute column, baseline row label)

    def add(self, *cells: Any) -> None:
        if len(cells) != len(self.columns):
            raise ValueError(f"row {cells!r} has {len(cells)} cells, the table {len(self.columns)} columns")
        self.rows.append(list(cells))

    def ratio(self, column: str, baseline: str) -> None:
        self.ratios.append((column, baseline))

    def markdown(self) -> list[str]:
        header = list(self.columns) + [f"{c}{RATIO}{b}" for c, b in self.ratios]
        lines = ["| " + " | ".join(header) + " |",
                 "|" + "|".join("---" if i == 0 else "--:" for i in range(len(header))) + "|"]
        labels = [str(r[0]) for r in self.rows]
        for row in self.rows:
            cells = [fmt(v) for v in row]
            for column, baseline in self.ratios:
                index = self.columns.index(column)
                base = self.rows[labels.index(baseline)][index]
                value = row[index]
                ok = all(isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(float(v))
                         for v in (value, base)) and float(base) != 0
                cells.append(f"{float(value) / float(base):.3g}×" if ok else "n/a")
            lines.append("| " + " | ".join(cells) + " |")
        return lines


@dataclass
class Section:
    """One section of the report: its markdown and the plots it saved beside it."""

    title: str
    lines: list[str] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)   # file names beside the report

    def text(self, *lines: str) -> None:
        self.lines.extend(lines)

    def table(self, heading: str, table: Table, note: str = "") -> None:
        self.lines += ([f"**{heading}**", ""] if heading else []) + table.markdown() + [""]
        if note:
            self.lines += [note, ""]


@dataclass
class Volume:
    """A benchmark volume: ``source`` is what :func:`haarvol.encode` and
    :func:`haarvol.io.open_volume` read; ``data`` its voxels, ``(z, y, x)``."""

    name: str
    slug: str
    source: str
    data: NDArray[Any]
    description: str


@dataclass
class Context:
    """What the sections share: mode, folders, volumes, the encoded stores and the
    ceilings (volume name -> ceiling name -> MB/s of the volume's source bytes)."""

    quick: bool
    report_dir: Path
    work: Path
    volumes: list[Volume]
    log: Callable[[str], None]
    stores: dict[tuple[str, str], Path] = field(default_factory=dict)
    encode_seconds: dict[Path, float] = field(default_factory=dict)
    ceilings: dict[str, dict[str, float]] = field(default_factory=dict)

    def store(self, volume: Volume, codec: Codec | None = None) -> Path:
        """The store of ``volume`` with ``codec`` (the default one if None), encoded once."""
        import haarvol
        from haarvol.codecs.blosc import StoreCodec

        codec = StoreCodec() if codec is None else codec
        key = (volume.slug, repr(codec))
        if key not in self.stores:
            path = self.work / f"{volume.slug}-{len(self.stores)}.zarr"
            t0 = time.perf_counter()
            haarvol.encode(volume.source, path, codec=codec)
            self.encode_seconds[path] = time.perf_counter() - t0
            self.stores[key] = path
        return self.stores[key]

    def bound(self, volume: Volume, ceiling: str, voxels: int, seconds: float, *, borrowed: bool = False) -> str:
        """A *÷ ceiling* cell: ``voxels`` in ``seconds`` as a multiple of the ``ceiling``
        measured on ``volume`` (voxels per second against voxels per second). A row on
        another volume ``borrowed`` its ceiling: the cell names the volume."""
        if not self.ceilings:
            return NO_CEILINGS
        measured = self.ceilings[volume.name].get(ceiling)
        if measured is None:
            return f"n/a ({ceiling} not measured)"
        ratio = voxels * volume.data.itemsize / seconds / 1e6 / measured if seconds > 0 else math.inf
        if not math.isfinite(ratio):
            return "n/a"
        return f"{ratio:.3g}× {ceiling}" + (f" of {volume.name}" if borrowed else "")

    def plot_path(self, name: str) -> Path:
        return self.report_dir / name


def median_of(fn: Callable[[], Any], repeat: int) -> float:
    """Median wall time of ``repeat`` calls of ``fn``."""
    times = []
    for _ in range(max(1, repeat)):
        gc.collect()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def best_of(fn: Callable[[], Any], repeat: int) -> float:
    """Best wall time of ``repeat`` calls with the garbage collector off inside each (its
    pauses are not the call's); the result is dropped outside the timed region."""
    best = math.inf
    for _ in range(max(1, repeat)):
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter()
            result = fn()
            best = min(best, time.perf_counter() - t0)
        finally:
            gc.enable()
        del result
    return best


def optional(module: str) -> Any | None:
    """The module, or None when it is not installed (its rows then say so)."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        return None


def save_plot(ctx: Context, section: Section, name: str, draw: Callable[[Any], None], *,
              panels: int = 1, title: str = "") -> None:
    """Draw ``panels`` side by side with matplotlib (Agg) and save ``name`` beside the
    report, atomically; the section references it. Without matplotlib, says so."""
    mpl = optional("matplotlib")
    if mpl is None:
        section.text(f"Plot `{name}`: matplotlib {NOT_INSTALLED}.", "")
        return
    mpl.use("Agg", force=True)
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, panels, figsize=(6.4 * panels, 4.6), squeeze=False)
    try:
        draw(list(axes[0]))
        if title:
            figure.suptitle(title)
        figure.tight_layout()
        with atomic_path(ctx.plot_path(name)) as temp:
            figure.savefig(temp, format="png", dpi=90)
    finally:
        plt.close(figure)
    section.plots.append(name)
    section.text(f"![{title or name}]({name})", "")

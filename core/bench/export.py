"""Section 10: scene exports: every level of the Colin27 store written as OpenVDB (raw
and windowed), a USD stage, a multi-page TIFF, PNG z slices and a pyvista ``.vti``, with
the writers ``haarvol export`` calls: time, bytes and active voxels per level and format,
against the raw level (``.npy``) and the raw-value VDB, every file read back and compared."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.ceilings import MEMCPY
from haarvol.bench.report import CEILING, NOT_INSTALLED, Context, Section, Table, median_of, optional, save_plot
from haarvol.errors import MissingDependencyError

if TYPE_CHECKING:
    from haarvol.stream.refine import HaarStore
    from haarvol.stream.requests import LevelResult

__all__ = ["run"]

RAW = "raw level (.npy)"
VDB = "OpenVDB, raw values"
WINDOW = (0.0, 255.0)     # Colin27's uint8 range: windowed values fill [0, 1]
TOLERANCE = 0.05          # after the window: the MRI's background noise below 12.75 of 255 stays inactive


class Writer:
    """One output kind: ``write(path, result)`` returns what it wrote (a path, or the
    VDB report); ``check(written, result)`` reads it back and says how it compares;
    ``setup(folder, result)``, untimed, writes what the output refers to."""

    def __init__(self, label: str, suffix: str, write: Callable[[Path, Any], Any],
                 check: Callable[[Any, Any], str], setup: Callable[[Path, Any], None] | None = None) -> None:
        self.label, self.suffix, self.write, self.check, self.setup = label, suffix, write, check, setup


def file_bytes(path: Path) -> int:
    """A file's size, or the sum over a folder's files."""
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def equal(back: NDArray[Any], data: NDArray[Any]) -> str:
    return "equal" if back.shape == data.shape and np.array_equal(back, data) else "DIFFERENT"


def writers(store: HaarStore) -> list[Writer | tuple[str, str]]:
    """The outputs, in table order; an output whose module is missing is (label, why)."""
    from haarvol.io.exports.openvdb import level_box, read_vdb, sequence_number, write_vdb
    from haarvol.io.sources.formats import open_volume

    spacing, levels, url = store.spacing, store.levels, store.url

    def level_spacing(result: LevelResult) -> tuple[float, float, float]:
        dz, dy, dx = spacing
        scale = 1 << result.level
        return dz * scale, dy * scale, dx * scale

    def vdb(window: tuple[float, float] | None, tolerance: float) -> Callable[[Path, Any], Any]:
        return lambda path, r: write_vdb(path, r.data, spacing=spacing, level=r.level, lo=r.lo, window=window,
                                         tolerance=tolerance, source=url, levels=levels)

    def check_vdb(windowed: bool) -> Callable[[Any, Any], str]:
        def check(report: Any, r: LevelResult) -> str:
            back = read_vdb(report.path)["density"].data
            if not windowed:
                return equal(back, r.data.astype(np.float32))
            low, high = (np.float32(v) for v in WINDOW)
            want = np.clip((r.data.astype(np.float32) - low) / (high - low), 0, 1)
            want[want <= TOLERANCE] = 0
            return "within 1e-6" if np.allclose(back, want, rtol=0, atol=1e-6) else "DIFFERENT"
        return check

    def npy(path: Path, r: LevelResult) -> Path:
        np.save(path, r.data)
        return path

    def stage_vdb(folder: Path, r: LevelResult) -> Path:
        return folder / f"stage-level{r.level}.vdb"

    def usd_setup(folder: Path, r: LevelResult) -> None:
        vdb(None, 0.0)(stage_vdb(folder, r), r)

    def usd(path: Path, r: LevelResult) -> Path:
        from haarvol.io.exports.usd import UsdLevel, write_usd_stage

        low, high = level_box(r.data.shape, spacing, r.level, (0.0, 0.0, 0.0), r.lo)
        level = UsdLevel(r.level, sequence_number(levels, r.level), stage_vdb(path.parent, r), tuple(low), tuple(high))
        return write_usd_stage(path, [level], name="v")

    def check_usd(path: Path, r: LevelResult) -> str:
        from haarvol.io.exports.usd import validate_stage

        errors, _ = validate_stage(path)
        return "valid" if not errors else f"INVALID: {errors[0]}"

    def tiff(path: Path, r: LevelResult) -> Path:
        from haarvol.io.sources.tiff import write_tiff_stack

        return write_tiff_stack(path, r.data, spacing=level_spacing(r))

    def slices(path: Path, r: LevelResult) -> Path:
        from haarvol.io.sources.slices import write_slices

        return write_slices(path, r.data, axis=0, format="png", name="v", spacing=level_spacing(r)).folder

    def vti(path: Path, r: LevelResult) -> Path:
        from haarvol.io.exports.pyvista import to_pyvista

        to_pyvista(r, spacing).save(str(path))
        return path

    def check_vti(path: Path, r: LevelResult) -> str:
        pyvista = optional("pyvista")
        assert pyvista is not None  # the .vti writer is listed only where pyvista is installed
        back = np.asarray(pyvista.read(str(path)).point_data["density"]).reshape(r.data.shape)
        return equal(back, r.data)

    def read_back(path: Path, r: LevelResult) -> str:
        return equal(open_volume(path)[...], r.data)
    out: list[Writer | tuple[str, str]] = [Writer(RAW, ".npy", npy, lambda path, r: equal(np.load(path), r.data))]
    try:
        from haarvol.io.exports.openvdb import load_openvdb

        load_openvdb()
        out += [Writer(VDB, ".vdb", vdb(None, 0.0), check_vdb(False)),
                Writer(f"OpenVDB, window {WINDOW[0]:g}..{WINDOW[1]:g}, tolerance {TOLERANCE:g}", ".vdb",
                       vdb(WINDOW, TOLERANCE), check_vdb(True))]
    except MissingDependencyError as exc:
        out.append((VDB, f"openvdb {NOT_INSTALLED}: {exc}"))
    try:
        from haarvol.io.exports.usd import require_usd

        require_usd()
        out.append(Writer("USD stage (.usda) over the level's .vdb", ".usda", usd, check_usd, usd_setup))
    except MissingDependencyError as exc:
        out.append(("USD stage", f"usd-core {NOT_INSTALLED}: {exc}"))
    out += [Writer("TIFF stack (zip)", ".tif", tiff, read_back), Writer("PNG z slices", "", slices, read_back)]
    if optional("pyvista") is None:
        out.append(("pyvista ImageData (.vti)", f"pyvista {NOT_INSTALLED}"))
    else:
        out.append(Writer("pyvista ImageData (.vti)", ".vti", vti, check_vti))
    return out


def run(ctx: Context) -> Section:
    import haarvol

    section = Section("10. Scene exports")
    repeat = 1 if ctx.quick else 3
    volume = ctx.volumes[0]   # the Colin27 MRI (its quick crop)
    url = str(ctx.store(volume))
    refine = []
    results: dict[int, LevelResult] = {}
    for _ in range(repeat):
        store = haarvol.open(url)
        t0 = time.perf_counter()
        for result in store.refine(store.request(0)):
            results[result.level] = result
        refine.append(time.perf_counter() - t0)
    outputs = writers(store)
    section.text(
        f"Every level of the {volume.name} store (lossless, default codec), refined (all levels in "
        f"{statistics.median(refine) * 1e3:.1f} ms, median of {repeat}; in no figure below), then written one "
        "output per call, with the store's spacing, by the writers `haarvol export` calls: `write_vdb` (one `density` "
        f"FloatGrid, background 0: raw values prune only exact zeros; the window maps {WINDOW[0]:g}..{WINDOW[1]:g} "
        f"to [0, 1] and tolerance {TOLERANCE:g} leaves every voxel within it of 0 inactive), `write_usd_stage` "
        "over that level's raw-value `.vdb` (the stage alone: its `.vdb` is the VDB row), `write_tiff_stack` "
        "(zip) and `write_slices` (PNG, z slices, and their `slices.json`); by pyvista's `ImageData.save` of "
        "`haarvol.io.exports.pyvista.to_pyvista(level)` (VTK XML, its default compression); and, as the "
        "**baseline**, by `numpy.save` of the "
        f"level's voxels (the raw bytes). *ms*: median of {repeat} write(s), after one untimed write per output "
        "(its imports), each to a temporary name renamed into place where the writer does so; *active voxels*: "
        "the grid's `activeVoxelCount()`; *read back*: every file read with haarvol (openvdb for the VDBs, "
        "pyvista for the `.vti`, usdchecker's validators for the stage) and compared with the level. "
        "*÷ ceiling*: the level's voxels per second against section 0's memcpy of the volume (writing a file "
        "into the page cache is at least a copy).",
        "")
    coarsest = results[max(results)]
    for writer in outputs:   # untimed: each writer's imports and first-call costs
        if isinstance(writer, Writer):
            if writer.setup is not None:
                writer.setup(ctx.work, coarsest)
            writer.write(ctx.work / f"export-warm-up{writer.suffix}", coarsest)
    plot: dict[str, dict[int, tuple[float, int]]] = {}
    counter = 0
    for level in sorted(results, reverse=True):
        result = results[level]
        ctx.log(f"[10] level {level}")
        table = Table(["output", "ms", "file bytes", "active voxels", "% active", "read back", CEILING])
        for writer in outputs:
            if isinstance(writer, tuple):
                table.add(writer[0], writer[1], None, None, None, None, "")
                continue
            if writer.setup is not None:
                writer.setup(ctx.work, result)
            written: list[Any] = []

            def once(writer: Writer = writer, written: list[Any] = written, level: int = level,
                     result: LevelResult = result) -> None:
                nonlocal counter
                counter += 1
                written.append(writer.write(ctx.work / f"export-L{level}-{counter}{writer.suffix}", result))

            seconds = median_of(once, repeat)
            last = written[-1]
            path = getattr(last, "path", last)   # a VdbReport, or the path written
            size = file_bytes(Path(path))
            active = getattr(last, "active_voxels", None)
            table.add(writer.label, seconds * 1e3, size, "" if active is None else active,
                      "" if active is None else 100.0 * active / last.dense_voxels, writer.check(last, result),
                      ctx.bound(volume, MEMCPY, result.data.size, seconds))
            plot.setdefault(writer.label, {})[level] = (seconds * 1e3, size)
        table.ratio("file bytes", RAW)
        if any(isinstance(w, Writer) and w.label == VDB for w in outputs):
            table.ratio("ms", VDB)
        shape = "×".join(map(str, result.data.shape))
        section.table(f"Level {level}: {shape} {result.data.dtype}, {result.data.size:,} voxels", table)

    def draw(axes: list[Any]) -> None:
        for ax, (index, ylabel) in zip(axes, ((1, "file bytes"), (0, "ms to write"))):
            for label, by_level in plot.items():
                levels = sorted(by_level, reverse=True)
                ax.plot(levels, [by_level[k][index] for k in levels], marker="o", label=label)
            ax.set_xlabel("level (0 = full resolution)")
            ax.invert_xaxis()
            ax.set_xticks(sorted(results))
            ax.set_yscale("log")
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6)

    save_plot(ctx, section, "bench-export.png", draw, panels=2,
              title=f"Scene exports of {volume.name}: bytes and write time per level and format")
    return section

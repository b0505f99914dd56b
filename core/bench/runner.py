"""Runs the sections in order, prints each as it finishes and writes the report (and
its plots, beside it) atomically at the end.

Fifteen sections (:data:`SECTIONS`), on the Colin27 MRI sample and a 512³ CT phantom
(tiny versions with ``quick``) and, for the codecs, more samples: the ceilings (first:
later sections divide by them), rate against distortion, speed against error, the
transform, out-of-core encoding, rendering, Blender, coefficient coding
(``haarvol-coef``), the error-bounded lossy mode, paged access, scene exports, full
resolution over HTTP, the OME-Zarr view, the integrity checks' cost and a source past
4 GiB.
Every comparison is measured in the same run and shown as absolute figures and as
ratios; plots are PNGs beside the report.
Heavy backends (matplotlib, imagecodecs, PyWavelets, moderngl, bpy, dask) load lazily.
"""

from __future__ import annotations

import importlib
import re
import shlex
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from haarvol.atomic import atomic_write_text
from haarvol.bench.data import load_volumes
from haarvol.bench.machine import Load, machine_lines
from haarvol.bench.report import NO_CEILINGS, Context, Section
from haarvol.errors import InvalidInputError

__all__ = ["SECTIONS", "DEFAULT_REPORT", "run"]

# section key -> module of haarvol.bench with a run(ctx) -> Section, in report order
SECTIONS = {"ceilings": "ceilings", "rate": "rate", "speed": "speed", "transform": "transform",
            "outofcore": "outofcore", "render": "render", "blender": "blender", "codec": "codec", "lossy": "lossy",
            "read": "read", "export": "export", "http": "http", "ngff": "ngff",
            "integrity": "integrity", "scale": "scale"}
CEILINGS_NOTE = (
    "A `÷ ceiling` column gives each row's throughput as a multiple of the ceiling it names. Section 0 measures, "
    "on each volume's own bytes, the plain steps every operation is made of: a memory copy, `numpy.load` and a "
    "file-order read of the raw file, the store codec compressing and decompressing the store's own chunks on one "
    "thread and on every core, the compiled Haar kernel alone and crc32c. Nothing built from these steps can run "
    "faster than the slowest it needs, so the column shows how much of the gap is haarvol's own overhead and "
    "keeps it in view from run to run (0.5× is half the ceiling's speed; a row on another volume names the "
    f"volume whose ceiling it borrows). Run without section 0 it says `{NO_CEILINGS}`.")
DEFAULT_REPORT = Path("haarvol-bench.md")  # the working folder: never the repository's shipped report
REPORT_TITLE = "# haarvol benchmarks"
READING = re.compile(r"<!-- reading -->\n(.*?)<!-- /reading -->", re.S)
NO_READING = ("*No reading has been written for this report yet: it is kept from the previous report at the "
              "same path, between the `reading` markers.*\n")


def run(output: str | Path = DEFAULT_REPORT, *, quick: bool = False, only: Sequence[str] | None = None,
        log: Callable[[str], None] | None = None, command: str | None = None) -> Path:
    """Run the sections (``only``: a subset of :data:`SECTIONS` keys) and write the report."""
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    keys = list(SECTIONS) if not only else list(only)
    unknown = [k for k in keys if k not in SECTIONS]
    if unknown:
        raise InvalidInputError(f"bench sections {unknown}: expected some of {list(SECTIONS)}")
    output = Path(output)
    _refuse_replacing_other_files(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    command = command or shlex.join(["haarvol", "bench", *sys.argv[2:]])
    load = Load()
    started = time.perf_counter()
    sections: list[Section] = []
    with tempfile.TemporaryDirectory(prefix="haarvol-bench-") as folder:
        work = Path(folder)
        volumes = load_volumes(work, quick)
        ctx = Context(quick, output.parent, work, volumes, log)
        for key in keys:
            t0 = time.perf_counter()
            section = importlib.import_module(f"{__package__}.{SECTIONS[key]}").run(ctx)
            section.text(f"*Section time: {time.perf_counter() - t0:.0f} s.*", "")
            print("\n".join([f"## {section.title}", "", *section.lines]), flush=True)
            sections.append(section)
    elapsed = time.perf_counter() - started
    old = output.read_text() if output.is_file() else ""
    kept = READING.search(old)
    lines = [
        REPORT_TITLE + (" (quick run: tiny inputs, for checking the command)" if quick else ""),
        "",
        "<!-- reading -->",
        (kept.group(1) if kept else NO_READING).rstrip("\n"),
        "<!-- /reading -->",
        "",
        "Every comparison below was measured side by side in this one run. A ratio column "
        "`<column> ÷ <row>` divides each row's figure by that of the row named (the baseline, same table).",
        "",
        CEILINGS_NOTE,
        "",
        *machine_lines(command),
        load.line(elapsed),
        f"- Total run time: {elapsed:.0f} s",
        "",
        "## Volumes",
        "",
        *[f"- **{v.name}**: {v.description}." for v in volumes],
        "",
    ]
    for section in sections:
        lines += [f"## {section.title}", "", *section.lines]
    atomic_write_text(output, "\n".join(lines).rstrip("\n") + "\n")
    log(f"wrote {output} and {sum(len(s.plots) for s in sections)} plots beside it ({elapsed:.0f} s)")
    return output


def _refuse_replacing_other_files(output: Path) -> None:
    """The report replaces only an earlier report (its first line is the title), never a
    file of the user's."""
    if output.exists():
        try:
            with output.open("rb") as handle:
                first = handle.readline(256).decode("utf-8", "replace")
        except OSError as exc:
            raise InvalidInputError(f"{output}: cannot read it to check that it is a benchmark report: "
                                    f"{exc.strerror}") from None
        if not first.startswith(REPORT_TITLE):
            raise InvalidInputError(f"{output}: exists and is not a haarvol benchmark report (its first line does "
                                    f"not start with {REPORT_TITLE!r}); choose another -o")

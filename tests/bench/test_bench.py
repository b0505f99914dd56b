"""`haarvol bench --quick`: a smoke test of the whole report, run once (not a timing test).

Checks what the report promises: every section, the machine header, every plot a real
PNG with content, every figure in every table finite, and every ratio column equal to
its absolute column divided by the named baseline row, recomputed from the printed
figures.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SECTIONS = ["1. Rate against distortion", "2. Speed against error", "3. The transform", "4. Out-of-core encoding",
            "5. Rendering", "6. Blender", "7. Coefficient coding", "8. Error-bounded lossy mode", "9. Paged access",
            "10. Scene exports", "11. Full resolution over HTTP", "12. The OME-Zarr view over HTTP",
            "13. Integrity checks in read time", "14. Scale: a real scan tiled past 4 GiB"]
PLOTS = ["bench-rate-distortion.png", "bench-speed-error.png", "bench-transform.png", "bench-outofcore.png",
         "bench-render.png", "bench-blender.png", "bench-codec.png", "bench-lossy.png", "bench-read.png",
         "bench-export.png"]
NUMBER = re.compile(r"^[−-]?[\d,]*\.?\d+(?:e[+-]?\d+)?×?$")


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    folder = tmp_path_factory.mktemp("bench")
    output = folder / "REPORT.md"
    result = subprocess.run([sys.executable, "-m", "haarvol.cli", "bench", "--quick", "-o", str(output)],
                            capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, f"haarvol bench failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    assert "## 1. Rate against distortion" in result.stdout   # printed as it goes, not only written
    return output, output.read_text()


def tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every markdown table: (header, rows of cells)."""
    found, lines = [], text.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and re.match(r"^\|(-+:?\|)+$", lines[i + 1]):
            header = [c.strip() for c in lines[i].strip("|").split("|")]
            rows, i = [], i + 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            found.append((header, rows))
        else:
            i += 1
    return found


def number(cell: str) -> float | None:
    cell = cell.replace("**", "")
    if not NUMBER.match(cell):
        return None
    return float(cell.replace(",", "").replace("×", "").replace("−", "-"))


def test_sections_machine_header_and_no_missing_backend(report: tuple[Path, str]) -> None:
    _, text = report
    headings = re.findall(r"^## (.+)$", text, re.M)
    assert headings[:2] == ["Machine", "Volumes"]
    assert headings[2:] == ["0. Ceilings", *SECTIONS]   # the ceilings first: tests/bench/test_ceilings.py
    for field in ("- Date: ", "- Platform: ", "- CPU: ", "- Python ", "- numpy ", "- Other load: ", "- Command: "):
        assert field in text, field
    assert "Colin27" in text and "CT phantom 64³" in text
    # CI installs every backend: none may be missing, nothing may have failed
    for bad in ("not installed", "Not measured", "NOT EXACT", "failed:", "not available"):
        assert bad not in text, bad
    assert text.count("| bit-exact |") == 6   # two haarvol backends x three dtypes
    assert "### The thesis' timings, for context (seed, Tables 5.1-5.6)" in text
    for number_ in ("5.1", "5.2", "5.3", "5.4", "5.5", "5.6"):
        assert f"**Table {number_}: " in text


def test_plots_are_pngs_with_content(report: tuple[Path, str]) -> None:
    from PIL import Image

    path, text = report
    assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text) == PLOTS
    for name in PLOTS:
        file = path.parent / name
        assert file.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        with Image.open(file) as image:
            image.verify()
        with Image.open(file) as image:
            pixels = np.asarray(image.convert("RGB"))
        assert pixels.shape[0] > 200 and pixels.shape[1] > 400, (name, pixels.shape)
        colours = np.unique(pixels.reshape(-1, 3), axis=0)
        assert len(colours) > 20, (name, len(colours))           # lines and text, not a blank canvas
        assert (pixels.min(axis=2) < 200).mean() > 0.01, name    # some ink on it


def test_every_table_figure_is_finite(report: tuple[Path, str]) -> None:
    _, text = report
    found = tables(text)
    assert len(found) >= 20, len(found)
    figures = 0
    for header, rows in found:
        for row in rows:
            assert len(row) == len(header), (header, row)
            for cell in row:
                assert not re.search(r"\b(nan|inf)\b", cell, re.I), (header, row)
                value = number(cell)
                if value is not None:
                    assert math.isfinite(value), (header, row)
                    figures += 1
    assert figures > 500, figures


def test_ratio_columns_agree_with_absolute_columns(report: tuple[Path, str]) -> None:
    _, text = report
    checked = 0
    for header, rows in tables(text):
        labels = [row[0] for row in rows]
        for index, column in enumerate(header):
            if " ÷ " not in column:
                continue
            absolute, baseline = column.rsplit(" ÷ ", 1)
            assert absolute in header, (absolute, header)
            assert baseline in labels, (baseline, labels)
            a = header.index(absolute)
            base = number(rows[labels.index(baseline)][a])
            for row in rows:
                value, ratio = number(row[a]), number(row[index])
                if ratio is None:
                    assert row[index] == "n/a" and (value is None or base is None), (column, row)
                    continue
                assert row[index].endswith("×"), row[index]
                assert ratio == pytest.approx(value / base, rel=0.01, abs=1e-3), (column, row)
                checked += 1
            assert number(rows[labels.index(baseline)][index]) == pytest.approx(1.0), column
    assert checked > 100, checked


def section(text: str, title: str) -> str:
    """The body of the report's section ``title``."""
    return text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


def headed_tables(text: str) -> list[tuple[str, list[str], list[list[str]]]]:
    """Every table under a bold heading line: (heading, header, rows)."""
    parts = re.split(r"^\*\*(.+)\*\*$", text, flags=re.M)
    return [(heading, *table) for heading, body in zip(parts[1::2], parts[2::2]) for table in tables(body)[:1]]


def test_store_codecs_side_by_side_in_the_rate_section(report: tuple[Path, str]) -> None:
    from haarvol.bench.rate import STORE_CODECS

    labels = [label for label, _ in STORE_CODECS]
    assert any(label.startswith("haarvol-coef") for label in labels), labels
    body = section(report[1], SECTIONS[0])
    endpoints = [(h, header, rows) for h, header, rows in headed_tables(body) if "the lossless endpoint" in h]
    assert len(endpoints) == 2, [h for h, _, _ in headed_tables(body)]
    for heading, header, rows in endpoints:
        by_label = {row[0]: dict(zip(header, row)) for row in rows}
        for label in labels:   # every store codec's Haar store and box pyramid, read back exactly
            assert by_label[f"haarvol, {label}"]["exact round trip"] == "yes", (heading, label)
            assert by_label[f"box pyramid, {label}, every level"]["exact round trip"] == "yes", (heading, label)
        for anchor in ("JPEG-LS lossless, z slices", "HTJ2K lossless, z slices", "zstd level 3, whole volume"):
            assert by_label[anchor]["exact round trip"] == "yes", (heading, anchor)


def test_coefficient_coding_section(report: tuple[Path, str]) -> None:
    from haarvol.bench.rate import STORE_CODECS

    body = section(report[1], SECTIONS[6])
    sizes = [(h, header, rows) for h, header, rows in headed_tables(body) if h.endswith("lossless size")]
    assert len(sizes) == 3, [h for h, _, _ in headed_tables(body)]   # quick: the MRI crop and two phantoms
    for heading, header, rows in sizes:
        by_label = {row[0]: dict(zip(header, row)) for row in rows}
        wanted = ["JPEG-LS, z slices", "JPEG 2000 reversible, z slices", "HTJ2K reversible, z slices",
                  "zstd level 3, whole volume", *[f"store: {label}" for label, _ in STORE_CODECS],
                  "store: haarvol-coef"]   # the default codec predicts; this row is it without prediction
        assert list(by_label) == wanted, (heading, list(by_label))
        for label, row in by_label.items():
            assert row["exact round trip"] == "yes", (heading, label)
            bits = number(row["bits/voxel"])
            assert bits == pytest.approx(number(row["bytes"]) * 8 / 64 ** 3, rel=1e-3), (heading, label)
    speeds = [(h, header, rows) for h, header, rows in headed_tables(body) if h.endswith("decode and encode speed")]
    assert len(speeds) == 2
    for heading, header, rows in speeds:
        assert [row[0] for row in rows] == [label for label, _ in STORE_CODECS], heading
        for row in rows:
            assert all(number(row[header.index(c)]) > 0 for c in ("decode MB/s", "encode MB/s")), row
    assert "Tried while building the codec" in body and "**Findings (computed from this run's figures)**" in body


def test_lossy_section_keeps_every_bound(report: tuple[Path, str]) -> None:
    from haarvol.bench.rate import STORE_CODECS

    body = section(report[1], SECTIONS[7])
    found = headed_tables(body)
    assert len(found) == 6, [h for h, _, _ in found]   # quick: three volumes, two bounds each
    for heading, header, rows in found:
        bound = float(re.search(r", E = ([\d.]+)$", heading).group(1))
        assert [row[0] for row in rows] == [*[f"haarvol, {label}" for label, _ in STORE_CODECS], "SZ3 abs",
                                            "ZFP fixed accuracy"], heading
        for row in rows:
            cells = dict(zip(header, row))
            assert cells["within E"] == "yes" and number(cells["measured max error"]) <= bound, (heading, row)
            assert number(cells["compression ratio"]) > 1, (heading, row)
    assert f"kept within E in {len(found) * 4} of {len(found) * 4} runs" in body


def test_paged_access_section_against_memmap(report: tuple[Path, str]) -> None:
    body = section(report[1], SECTIONS[8])
    found = headed_tables(body)
    speeds = [(h, header, rows) for h, header, rows in found if h.startswith("Colin27 T1 MRI, OS cache")]
    assert speeds and speeds[0][0] == "Colin27 T1 MRI, OS cache warm", [h for h, _, _ in found]
    for heading, header, rows in speeds:
        labels = [row[0] for row in rows]
        assert labels[0] == "np.memmap" and any(label.startswith("haarvol, cold") for label in labels), heading
        assert labels[-1] == "numpy.fromfile (file order)", heading
        for row in rows[:-1]:   # every reader but fromfile, every pattern: a positive rate
            assert all(number(row[i]) > 0 for i, c in enumerate(header) if c.endswith(" MB/s")), (heading, row)
    (heading, header, rows), = [t for t in found if t[0].startswith("Colin27 T1 MRI: what haarvol")]
    by_pattern = {row[0]: dict(zip(header, row)) for row in rows}
    assert list(by_pattern) == ["x slabs", "y slabs", "z slabs", "random 64³ boxes", "whole volume"]
    size = (Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols").stat().st_size
    for pattern in ("x slabs", "whole volume"):   # contiguous: each page read once, the header's page too
        assert number(by_pattern[pattern]["MB read"]) == pytest.approx(size / 1e6, rel=1e-3), pattern
    # a y slab touches every page, more than the budget holds: its boxes are gathered run by run
    # from the file (only the bytes a box spans), so nothing is read twice
    assert number(by_pattern["y slabs"]["read per byte delivered"]) == pytest.approx(1.0, abs=0.01)


def test_scene_exports_section_reads_every_file_back(report: tuple[Path, str]) -> None:
    body = section(report[1], SECTIONS[9])
    found = headed_tables(body)
    assert [h.split(":")[0] for h, _, _ in found] == ["Level 1", "Level 0"], [h for h, _, _ in found]
    for heading, header, rows in found:
        by_label = {row[0]: dict(zip(header, row)) for row in rows}
        assert list(by_label) == ["raw level (.npy)", "OpenVDB, raw values", "OpenVDB, window 0..255, tolerance 0.05",
                                  "USD stage (.usda) over the level's .vdb", "TIFF stack (zip)", "PNG z slices",
                                  "pyvista ImageData (.vti)"], heading
        voxels = int(heading.split(", ")[-1].split()[0].replace(",", ""))
        assert number(by_label["raw level (.npy)"]["file bytes"]) > voxels   # uint8 voxels and the .npy header
        for label, row in by_label.items():
            assert row["read back"] in ("equal", "within 1e-6", "valid"), (heading, label, row["read back"])
            assert number(row["ms"]) > 0 and number(row["file bytes"]) > 0, (heading, label)
            if label.startswith("OpenVDB"):
                active = number(row["active voxels"])
                assert 0 < active <= voxels
                assert number(row["% active"]) == pytest.approx(100 * active / voxels, rel=1e-3)


def test_scale_section_sizes_and_times(report: tuple[Path, str]) -> None:
    body = section(report[1], SECTIONS[13])
    found = {heading: (header, rows) for heading, header, rows in headed_tables(body)}
    assert list(found) == ["Sizes", "Times"], list(found)
    sizes = {row[0].split(" (")[0]: number(row[1]) for row in found["Sizes"][1]}
    raw = sizes["raw int16"]
    assert raw == 256 * 256 * 512 * 2   # the quick source: 64 MiB of int16
    assert 0 < sizes["haarvol store"] < sizes["zstd level 1, whole file"] < raw, sizes  # lossless, below zstd
    times = {row[0].split(" (")[0]: number(row[1]) for row in found["Times"][1]}
    assert set(times) == {"encode", "first preview, folder", "full resolution, folder", "first preview, loopback HTTP",
                          "full resolution, loopback HTTP"}, times
    assert all(t is not None and t > 0 for t in times.values()), times
    assert times["first preview, folder"] < times["full resolution, folder"]


def test_blender_section_reports_the_longest_slice_and_a_render_per_target(report: tuple[Path, str]) -> None:
    body = section(report[1], SECTIONS[5])
    (heading, header, rows), = [t for t in headed_tables(body) if t[0].startswith("Longest UI slice")]
    by_case = {row[0]: dict(zip(header, row)) for row in rows}
    assert len(by_case) == 4 and {case.rsplit(", ", 1)[1] for case in by_case} == {"volume", "planes"}, by_case
    for case, row in by_case.items():
        assert number(row["longest slice ms"]) > 0 and number(row["render of level 0 s"]) > 0, (case, row)
        if case.endswith("volume"):
            assert row[".vdb writer"] == "worker process", row   # the write never holds Blender's GIL
    for heading, header, rows in headed_tables(body):
        if heading.endswith((" target", "target")) and "render s" in header:
            renders = [number(dict(zip(header, row))["render s"]) for row in rows]
            assert all(r is not None and r > 0 for r in renders), (heading, rows)  # every level rendered

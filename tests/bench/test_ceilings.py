"""Section 0 of ``haarvol bench``: the ceilings, and the *÷ ceiling* cells later sections
build from them (in-process on the quick volumes; no timing assertions)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from haarvol.bench import ceilings, transform
from haarvol.bench.data import load_volumes
from haarvol.bench.report import CEILING, NO_CEILINGS, Context, Volume

CELL = re.compile(r"^([\d.]+(?:e[+-]?\d+)?)× (.+)$")


def quick_context(work: Path) -> Context:
    return Context(True, work, work, load_volumes(work, True), lambda text: None)


def tables(lines: list[str]) -> dict[str, tuple[list[str], list[list[str]]]]:
    """Every table under a bold heading: heading -> (header, rows of cells)."""
    found: dict[str, tuple[list[str], list[list[str]]]] = {}
    for i, line in enumerate(lines):
        if line.startswith("**") and i + 2 < len(lines) and lines[i + 2].startswith("|"):
            rows = []
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                rows.append([c.strip() for c in row.strip().strip("|").split("|")])
            found[line.strip("*")] = (rows[0], rows[2:])
    return found


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> tuple[Context, list[str]]:
    ctx = quick_context(tmp_path_factory.mktemp("ceilings"))
    section = ceilings.run(ctx)
    assert section.title == "0. Ceilings"
    return ctx, section.lines


def test_every_ceiling_of_every_volume_is_a_finite_positive_rate(measured: tuple[Context, list[str]]) -> None:
    ctx, lines = measured
    found = tables(lines)
    assert len(found) == len(ctx.volumes) == 2, list(found)
    for volume, (heading, (header, rows)) in zip(ctx.volumes, found.items()):
        assert heading.startswith(volume.name), heading
        assert [row[0] for row in rows] == list(ceilings.CEILINGS), heading
        assert list(ctx.ceilings[volume.name]) == list(ceilings.CEILINGS), volume.name
        for row in rows:
            cells = dict(zip(header, row))
            rate = ctx.ceilings[volume.name][row[0]]
            assert math.isfinite(rate) and rate > 0, (volume.name, row)
            # the table prints what the context holds: the rate, and the bytes it was timed on
            assert float(cells["MB/s"].replace(",", "")) == pytest.approx(rate, rel=1e-3), row
            ms = float(cells["ms"].replace(",", ""))
            assert volume.data.nbytes / (ms / 1e3) / 1e6 == pytest.approx(rate, rel=2e-3), row
        handled = {row[0]: int(dict(zip(header, row))["bytes handled"].replace(",", "")) for row in rows}
        assert handled[ceilings.MEMCPY] == handled[ceilings.CRC32C] == volume.data.nbytes
        assert handled[ceilings.KERNEL_FORWARD_32] == volume.data.size * 4
        # the store's chunks: every coefficient in a type at least as wide as the voxels'
        assert handled[ceilings.COMPRESS_1] == handled[ceilings.DECOMPRESS_ALL] >= volume.data.nbytes
        threads = {row[0]: int(row[1]) for row in rows}
        assert threads[ceilings.COMPRESS_1] == threads[ceilings.DECOMPRESS_1] == 1
        assert threads[ceilings.COMPRESS_ALL] == threads[ceilings.DECOMPRESS_ALL] >= 1
    assert any(line.startswith("- Other load: ") for line in lines)


def test_store_chunks_are_the_stores_files(measured: tuple[Context, list[str]]) -> None:
    ctx, _ = measured
    store = ctx.store(ctx.volumes[0])
    chunks = ceilings.store_chunks(store)
    files = sorted(p for p in store.rglob("*") if p.is_file() and p.name != "zarr.json")
    assert sorted(store / key for key, _, _ in chunks) == files
    assert all((store / key).read_bytes() == raw for key, _, raw in chunks)


def test_a_bound_cell_divides_voxel_rates(tmp_path: Path) -> None:
    import numpy as np

    ctx = Context(True, tmp_path, tmp_path, [], lambda text: None)
    volume = Volume("v", "v", "", np.zeros((10, 10, 10), np.int16), "")
    assert ctx.bound(volume, ceilings.MEMCPY, 1000, 1.0) == NO_CEILINGS
    ctx.ceilings["v"] = {ceilings.MEMCPY: 0.008}   # MB/s of int16 bytes: 4,000 voxels per second
    assert ctx.bound(volume, ceilings.MEMCPY, 1000, 1.0) == f"0.25× {ceilings.MEMCPY}"
    assert ctx.bound(volume, ceilings.MEMCPY, 6000, 0.5, borrowed=True) == f"3× {ceilings.MEMCPY} of v"
    assert ctx.bound(volume, ceilings.CRC32C, 1000, 1.0) == f"n/a ({ceilings.CRC32C} not measured)"


def test_a_section_run_alone_says_the_ceilings_did_not_run(tmp_path: Path) -> None:
    section = transform.run(quick_context(tmp_path))
    columns = [f"{CEILING} (forward)", f"{CEILING} (inverse)"]
    found = tables(section.lines)
    assert len(found) == 3, list(found)
    for heading, (header, rows) in found.items():
        by_label = {row[0]: dict(zip(header, row)) for row in rows}
        for label, cells in by_label.items():   # a missing backend's row has no figure to divide
            assert all(cells[c] in (NO_CEILINGS, "") for c in columns), (heading, label)
        for label in ("numpy.copyto", "haarvol compiled kernel", "haarvol numpy fallback"):
            assert [by_label[label][c] for c in columns] == [NO_CEILINGS] * 2, (heading, label)


def test_sections_divide_by_the_ceilings_when_they_ran(measured: tuple[Context, list[str]]) -> None:
    ctx, _ = measured
    section = transform.run(ctx)
    for heading, (header, rows) in tables(section.lines).items():
        by_label = {row[0]: dict(zip(header, row)) for row in rows}
        copy = CELL.match(by_label["numpy.copyto"][f"{CEILING} (forward)"])
        assert copy is not None and copy.group(2) == ceilings.MEMCPY, heading
        kernel = CELL.match(by_label["haarvol compiled kernel"][f"{CEILING} (inverse)"])
        expected = ceilings.KERNEL_INVERSE_32 if heading.startswith("float32") else ceilings.KERNEL_INVERSE
        assert kernel is not None and kernel.group(2) == expected, heading
        assert float(kernel.group(1)) > 0

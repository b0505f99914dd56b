"""The store commands of the ``haarvol`` console script, run as subprocesses:
encode, info (store), stream, decode, serve."""

from __future__ import annotations

import json
import math
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.io.sources.formats import open_volume
from haarvol.store.meta import LevelInfo

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"
ROI_TEXT = "10:60,20:80,30:90"
ROI = ((10, 60), (20, 80), (30, 90))
TINY = "phantom:40x36x44"  # int16; --levels 2 --chunk 16 gives 2x2x2 bricks of 32


def exe() -> str:
    path = shutil.which("haarvol", path=str(Path(sys.executable).parent))
    assert path, "the console script 'haarvol' is not installed beside this Python"
    return path


def haarvol_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([exe(), *map(str, args)], capture_output=True, text=True, timeout=timeout)


def files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def table(out: str) -> list[list[str]]:
    """The rows of a markdown table whose first cell is a level number."""
    return [[c.strip() for c in line.split("|")[1:-1]] for line in out.splitlines() if re.match(r"^\| \d+ \|", line)]


def number(cell: str) -> int:
    return int(cell.replace(",", ""))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "colin27.haar"
    result = haarvol_cli("encode", SAMPLE, path, "--chunk", "64")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"encoded {SAMPLE} -> {path}: 3 levels, brick 128, ")
    return path


def test_info_json_describes_the_store(store) -> None:
    result = haarvol_cli("info", store, "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    assert info["format"] == "haarvol store" and info["complete"] is True
    assert info["levels"] == 3 and info["shape"] == [181, 217, 181] and info["dtype"] == "|u1"
    assert info["brick"] == 128 and info["mode"] == "lossless"
    levels = info["level_info"]
    assert [i["level"] for i in levels] == [3, 2, 1, 0]
    assert [i["shape"] for i in levels] == [[23, 28, 23], [46, 55, 46], [91, 109, 91], [181, 217, 181]]
    # stored bytes are the chunk files on disk: the approximation, then each level's details
    on_disk = lambda folder: sum(p.stat().st_size for p in (store / folder).rglob("*")  # noqa: E731
                                 if p.is_file() and p.name != "zarr.json")
    assert [i["stored_bytes"] for i in levels] == [on_disk("approx")] + [on_disk(f"levels/{k}") for k in (3, 2, 1)]
    exact = LevelInfo.from_dict(levels[-1])  # however the JSON spells an infinite PSNR
    assert exact.max_abs == 0 and exact.rmse == 0 and exact.psnr == math.inf
    assert all(math.isfinite(LevelInfo.from_dict(i).psnr) for i in levels[:-1])
    rmse = [i["rmse"] for i in levels]
    assert rmse == sorted(rmse, reverse=True) and rmse[0] > 0


def test_info_table_has_one_row_per_level(store) -> None:
    result = haarvol_cli("info", store)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"store: {store} (format 1, source {SAMPLE})")
    rows = table(result.stdout)
    assert [int(r[0]) for r in rows] == [3, 2, 1, 0]
    assert [r[1] for r in rows] == ["23x28x23", "46x55x46", "91x109x91", "181x217x181"]
    meta = haarvol.open(store).meta
    stored = [number(r[2]) for r in rows]
    assert stored == [i.stored_bytes for i in meta.level_info]
    assert [number(r[3]) for r in rows] == list(np.cumsum(stored))
    assert rows[-1][5:] == ["0", "0", "inf"]
    total = re.search(r"^raw volume: ([\d,]+) bytes; store: ([\d,]+) bytes", result.stdout, re.M)
    assert total and number(total.group(1)) == 181 * 217 * 181 and number(total.group(2)) == sum(stored)


def test_stream_reports_every_level_coarse_to_fine(store) -> None:
    result = haarvol_cli("stream", store)
    assert result.returncode == 0, result.stderr
    assert "streaming to level 0, region [(0, 181), (0, 217), (0, 181)]" in result.stdout
    rows = table(result.stdout)
    assert [int(r[0]) for r in rows] == [3, 2, 1, 0]
    assert [r[1] for r in rows] == ["23x28x23", "46x55x46", "91x109x91", "181x217x181"]
    fetched = [number(r[2]) for r in rows]
    chunks = [int(r[3]) for r in rows]
    assert fetched == sorted(fetched) and chunks == sorted(chunks)
    chunk_files = [p for p in store.rglob("*") if p.is_file() and "c" in p.relative_to(store).parts]
    assert chunks[-1] == len(chunk_files) and fetched[-1] == sum(p.stat().st_size for p in chunk_files)
    assert rows[-1][5:] == ["0", "0", "inf"]
    assert all(float(r[5]) > 0 for r in rows[:-1])


def test_stream_of_a_region_fetches_what_the_api_fetches(store) -> None:
    result = haarvol_cli("stream", store, "--roi", ROI_TEXT)
    assert result.returncode == 0, result.stderr
    assert "region [(10, 60), (20, 80), (30, 90)]" in result.stdout
    rows = table(result.stdout)
    opened = haarvol.open(store)
    expected = list(opened.refine(opened.request(0, roi=ROI)))
    assert [int(r[0]) for r in rows] == [r.level for r in expected] == [3, 2, 1, 0]
    assert [r[1] for r in rows] == ["x".join(map(str, r.data.shape)) for r in expected]
    assert rows[-1][1] == "50x60x60"
    assert [(number(r[2]), int(r[3])) for r in rows] == [(r.bytes_fetched, r.chunks_read) for r in expected]
    whole = table(haarvol_cli("stream", store, "--level", "2").stdout)
    assert [int(r[0]) for r in whole] == [3, 2]  # --level stops early


def test_decode_a_region_of_level_1(store, tmp_path) -> None:
    expected = haarvol.open(store).read(1, roi=ROI)
    assert expected.dtype == np.uint8 and expected.shape == (25, 30, 30)
    out = tmp_path / "out.npy"
    result = haarvol_cli("decode", store, "--level", "1", "--roi", ROI_TEXT, "-o", out)
    assert result.returncode == 0, result.stderr
    assert "wrote level 1 (25, 30, 30)" in result.stdout
    got = np.load(out)
    assert got.dtype == expected.dtype and np.array_equal(got, expected)

    vols = tmp_path / "out.vols"
    result = haarvol_cli("decode", store, "--level", "1", "--roi", ROI_TEXT, "-o", vols)
    assert result.returncode == 0, result.stderr
    volume = open_volume(vols)
    assert volume.source.format.lower() == "vols"
    assert np.array_equal(volume[...], expected)
    assert tuple(volume.spacing) == (2.0, 2.0, 2.0)  # level 1: twice the source spacing, in the .hdr sidecar


def test_decode_full_resolution_is_the_source(store, tmp_path) -> None:
    out = tmp_path / "full.vols"
    result = haarvol_cli("decode", store, "-o", out)
    assert result.returncode == 0, result.stderr
    assert out.read_bytes() == SAMPLE.read_bytes()  # the same VOLS file, header and all


def test_encode_refuses_an_existing_store(store) -> None:
    before = files(store)
    result = haarvol_cli("encode", SAMPLE, store)
    assert result.returncode == 2
    assert result.stdout == ""
    assert "haarvol encode: error:" in result.stderr and "already exists" in result.stderr
    assert "--overwrite" in result.stderr
    assert files(store) == before


def test_encode_overwrite_replaces_a_store(tmp_path) -> None:
    target = tmp_path / "tiny.haar"
    assert haarvol_cli("encode", TINY, target, "--levels", "1").returncode == 0
    assert haarvol_cli("encode", TINY, target, "--levels", "2", "--chunk", "16").returncode == 2
    result = haarvol_cli("encode", TINY, target, "--levels", "2", "--chunk", "16", "--overwrite")
    assert result.returncode == 0, result.stderr
    opened = haarvol.open(target)
    assert opened.levels == 2 and opened.meta.brick == 32
    assert np.array_equal(opened.read(0), open_volume(TINY)[...])


@pytest.mark.parametrize("command", ["stream", "decode"])
@pytest.mark.parametrize("roi", ["10:60,20", "a:b,1:2,3:4", "60:10,20:80,30:90", "10-60,20-80,30-90"])
def test_bad_roi_is_an_argparse_error(store, tmp_path, command, roi) -> None:
    extra = ["-o", str(tmp_path / "never.npy")] if command == "decode" else []
    result = haarvol_cli(command, store, "--roi", roi, *extra)
    assert result.returncode == 2
    assert f"usage: haarvol {command}" in result.stderr
    assert "argument --roi" in result.stderr and "z0:z1,y0:y1,x0:x1" in result.stderr
    assert result.stdout == "" and not (tmp_path / "never.npy").exists()


def test_serve_on_port_0_prints_its_url_and_serves_the_store(store) -> None:
    process = subprocess.Popen([exe(), "serve", str(store), "--port", "0"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: lines.put(process.stdout.readline()), daemon=True).start()
        try:
            first = lines.get(timeout=30)
        except queue.Empty:
            pytest.fail("haarvol serve printed nothing within 30 s")
        match = re.match(r"serving (.+) read-only at (http://127\.0\.0\.1:(\d+))/ ", first)
        assert match, first
        assert match.group(1) == str(store) and int(match.group(3)) != 0
        base = match.group(2)
        with urllib.request.urlopen(f"{base}/zarr.json", timeout=10) as response:
            assert response.status == 200
            assert response.read() == (store / "zarr.json").read_bytes()
        with pytest.raises(urllib.error.HTTPError) as listing:
            urllib.request.urlopen(f"{base}/", timeout=10)
        assert listing.value.code == 404
        remote = haarvol.open(base)
        assert np.array_equal(remote.read(2), haarvol.open(store).read(2))

        process.send_signal(signal.SIGINT)  # Ctrl-C: a clean stop
        out, err = process.communicate(timeout=20)
        assert process.returncode == 0, err
        assert '"GET /zarr.json HTTP/1.1" 200' in err  # --verbose request log on stderr
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate(timeout=10)


def test_encode_with_workers_writes_the_serial_bytes(tmp_path) -> None:
    pytest.importorskip("distributed", reason="encode --workers needs haarvol[dask]")
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    options = ["--levels", "2", "--chunk", "16"]
    assert haarvol_cli("encode", TINY, serial, *options).returncode == 0
    result = haarvol_cli("encode", TINY, parallel, *options, "--workers", "2", timeout=180)
    assert result.returncode == 0, result.stderr
    a, b = files(serial), files(parallel)
    assert sorted(a) == sorted(b) and len(a) > 8
    assert [name for name in a if a[name] != b[name]] == []

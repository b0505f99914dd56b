"""A full disk: an encode into a 1 MiB tmpfs (the store needs about 1.9 MB) ends with a
:class:`DiskFullError` that names the store, the space still needed and ``--resume``;
the command line prints it as one line and exits 2; once the tmpfs is remounted larger,
``encode --resume`` finishes the store, which reads back bit-exact and verifies.

The tmpfs is mounted by the test (CI runs as root): a mount that is not permitted fails
the test, it does not skip it.
"""

from __future__ import annotations

import errno
import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import DiskFullError
from haarvol.store.verify import verify
from haarvol.volume.phantom import shepp_logan

SHAPE = (96, 128, 128)  # int16: 3 MiB raw, a store of about 1.9 MB in 48 bricks of 32^3
OPTIONS = ["--levels", "3", "--chunk", "32"]


def _mount(*args: str) -> None:
    done = subprocess.run(["mount", *args], capture_output=True, text=True)
    assert done.returncode == 0, f"mount {' '.join(args)} failed (this test needs root): {done.stderr.strip()}"


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs of 1 MiB, unmounted when the test ends."""
    folder = tmp_path / "disk"
    folder.mkdir()
    _mount("-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder))
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], check=True)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "haarvol.cli", *args], capture_output=True, text=True, timeout=300)


def _needed(message: str) -> int:
    found = re.search(r"needs about ([\d,]+) bytes more", message)
    assert found, message
    return int(found.group(1).replace(",", ""))


def _chunk_bytes(store: Path) -> int:
    """Bytes of the store's chunk files (no metadata, no journal)."""
    return sum(f.stat().st_size for f in store.rglob("*")
               if f.is_file() and f.name != "zarr.json" and ".haarvol-encode" not in f.parts)


def test_a_full_disk_is_one_clear_error_and_the_encode_resumes(tmp_path: Path, small_disk: Path) -> None:
    data = shepp_logan(SHAPE, noise_hu=10.0)
    np.save(tmp_path / "ct.npy", data)
    store = small_disk / "ct.zarr"

    with pytest.raises(DiskFullError) as caught:
        haarvol.encode(tmp_path / "ct.npy", store, levels=3, chunk=32)
    error = caught.value
    assert isinstance(error, OSError) and error.errno == errno.ENOSPC
    message = str(error)
    assert message.startswith(f"{store}: the disk is full (No space left on device): the store needs about "), message
    assert "chunks written are kept" in message and "run the same command with --resume to finish the store" in message
    root = json.loads((store / "zarr.json").read_text())
    assert root["attributes"]["haarvol"]["complete"] is False  # kept, to be resumed
    written = _chunk_bytes(store)

    # still full: the command line's resume fails the same way, in one line, keeping the store
    done = _cli("encode", str(tmp_path / "ct.npy"), str(store), *OPTIONS, "--resume")
    assert done.returncode == 2, done
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert lines[0].startswith(f"haarvol encode: error: {store}: the disk is full"), lines[0]
    assert "--resume" in lines[0]

    _mount("-o", "remount,size=64m", str(small_disk))
    done = _cli("encode", str(tmp_path / "ct.npy"), str(store), *OPTIONS, "--resume")
    assert done.returncode == 0, done.stderr
    assert np.array_equal(haarvol.open(str(store)).read(0), data)
    report = verify(str(store))
    assert report.ok and report.identity == "checked", report.to_dict()
    total = _chunk_bytes(store)
    # the estimate is the missing chunks' share: within a factor 2 of what was still to write
    remaining = total - written
    assert remaining / 2 <= _needed(message) <= 2 * remaining, (message, total, written)
    print(f"\n{message}\nchunk bytes: {written} when full, {total} once resumed")

"""Bombs and oversized slices in bounded memory: each case runs in a fresh interpreter
(the ``fresh_process`` fixture of tests/conftest.py) that measures its own baseline
(interpreter, numpy, haarvol and OpenImageIO imported) and its peak ``ru_maxrss``.

* a ``.nii.gz`` declaring 512 voxel bytes whose stream inflates to 3.2 GiB (200 gzip
  members of 16 MiB of zeros, 3.3 MB in all) is refused at its 865th inflated byte, within
  16 MiB of the baseline;
* a ``.nii.gz`` declaring (and holding) 256 MiB is read whole, slab by slab, through a
  16 MiB budget within 64 MiB of the baseline (budget + 4 x the 8 MiB slab + 16 MiB slack;
  the old reader held the whole 256 MiB);
* a one-page TIFF of 32 MiB (zip, strips of 32 rows) is read exactly through an 8 MiB
  budget in bands, within 24 MiB of the baseline (budget + 16 MiB slack: decoding the page
  whole would hold 32 MiB).
"""

from __future__ import annotations

import gzip
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from haarvol.errors import FormatError

MiB = 1 << 20


def nifti_header(shape_xyz: tuple[int, int, int]) -> bytes:
    header = bytearray(352)
    struct.pack_into("<i", header, 0, 348)
    struct.pack_into("<8h", header, 40, 3, *shape_xyz, 1, 1, 1, 1)
    struct.pack_into("<2h", header, 70, 2, 8)  # uint8
    struct.pack_into("<8f", header, 76, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    struct.pack_into("<f", header, 108, 352.0)
    struct.pack_into("<2f", header, 112, 1.0, 0.0)
    header[344:348] = b"n+1\x00"
    return bytes(header)


@pytest.fixture(scope="module")
def zero_member() -> bytes:
    """One gzip member of 16 MiB of zeros (about 16 KB): concatenated, members are one stream."""
    return gzip.compress(bytes(16 * MiB), 9)


NIFTI_SCRIPT = r'''
import json, sys
import numpy as np
from haarvol.errors import FormatError
from haarvol.io.sources.nifti import open_nifti

path, budget = sys.argv[1], int(sys.argv[2])
baseline = rss_kib()
report = {"baseline_kib": baseline}
try:
    volume = open_nifti(path, budget=budget)
except FormatError as exc:
    report["error"] = str(exc)
else:
    z = volume.shape[0]
    nonzero = 0
    for z0 in range(0, z, 8):
        nonzero += int(np.count_nonzero(volume.read_box((z0, 0, 0), (min(z, z0 + 8),) + volume.shape[1:])))
        assert volume.paged.cached_bytes <= budget
    report.update(shape=list(volume.shape), nonzero=nonzero, points=volume.paged.file.index_points)
report["peak_kib"] = rss_kib()
print(json.dumps(report))
'''


def test_a_nii_gz_that_inflates_to_gigabytes_is_refused_in_bounded_memory(
        tmp_path: Path, zero_member: bytes, fresh_process: Callable[..., dict]) -> None:
    path = tmp_path / "bomb.nii.gz"
    path.write_bytes(gzip.compress(nifti_header((8, 8, 8)) + bytes(512)) + zero_member * 200)
    assert path.stat().st_size < 4 * MiB
    report = fresh_process(NIFTI_SCRIPT, path, 64 * MiB)
    assert report["error"] == (
        f"{path}: the gzip stream inflates past the 864 bytes its header declares: inflated byte 864 comes from "
        f"the compressed bytes at offset {len(gzip.compress(nifti_header((8, 8, 8)) + bytes(512)))} or later "
        "(a gzip bomb, or a header that declares too little)")
    assert (report["peak_kib"] - report["baseline_kib"]) * 1024 < 16 * MiB, report


def test_a_nii_gz_of_256_mib_is_read_within_a_16_mib_budget(
        tmp_path: Path, zero_member: bytes, fresh_process: Callable[..., dict]) -> None:
    path = tmp_path / "large.nii.gz"
    path.write_bytes(gzip.compress(nifti_header((1024, 1024, 256))) + zero_member * 16)
    report = fresh_process(NIFTI_SCRIPT, path, 16 * MiB)
    assert "error" not in report, report
    assert report["shape"] == [256, 1024, 1024] and report["nonzero"] == 0
    assert (report["peak_kib"] - report["baseline_kib"]) * 1024 < 16 * MiB + 4 * 8 * MiB + 16 * MiB, report


TIFF_SCRIPT = r'''
import json, sys
import numpy as np
import OpenImageIO
from haarvol.io.sources.tiff import open_tiff_stack

path, budget = sys.argv[1], int(sys.argv[2])
baseline = rss_kib()
stack = open_tiff_stack(path, budget=budget)
_, height, width = stack.shape
wrong = 0
for y0 in range(0, height, 128):
    box = stack.read_box((0, y0, 0), (1, y0 + 128, width))
    y = np.arange(y0, y0 + 128, dtype=np.uint32)[:, None]
    x = np.arange(width, dtype=np.uint32)[None, :]
    wrong += int(np.count_nonzero(box[0] != ((y * 7 + x * 3) & 0xFFFF).astype(np.uint16)))
print(json.dumps({"baseline_kib": baseline, "peak_kib": rss_kib(), "band": stack.band, "wrong": wrong}))
'''


def test_a_tiff_page_larger_than_the_budget_is_read_in_bands(tmp_path: Path, fresh_process: Callable[..., dict]
                                                              ) -> None:
    pytest.importorskip("OpenImageIO")
    from haarvol.io.sources.tiff import write_tiff_stack

    y = np.arange(4096, dtype=np.uint32)[:, None]
    x = np.arange(4096, dtype=np.uint32)[None, :]
    page = ((y * 7 + x * 3) & 0xFFFF).astype(np.uint16)
    path = write_tiff_stack(tmp_path / "big.tif", page[None], compression="zip")
    del page
    report = fresh_process(TIFF_SCRIPT, path, 8 * MiB)
    assert report["wrong"] == 0 and report["band"] == 256, report  # 2 MiB bands: a quarter of the budget
    assert (report["peak_kib"] - report["baseline_kib"]) * 1024 < 8 * MiB + 16 * MiB, report


def test_a_png_slice_larger_than_the_budget_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("OpenImageIO")
    from haarvol.io.sources.slices import open_slices, write_slices

    write_slices(tmp_path / "s", np.zeros((1, 2048, 2048), np.uint16), format="png")
    with pytest.raises(FormatError, match=r"slice_0000\.png: a slice of 8388608 bytes is larger than the memory "
                                          r"budget of 4194304 bytes, and its format decodes it as a whole"):
        open_slices(tmp_path / "s", budget=4 * MiB)
    assert open_slices(tmp_path / "s", budget=64 * MiB).read_box((0, 5, 5), (1, 6, 6)).tolist() == [[[0]]]

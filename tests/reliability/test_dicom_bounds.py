"""DICOM in bounded memory: deflated files (transfer syntax 1.2.840.10008.1.2.1.99, which
pydicom inflates whole in one call, even for a header) are inflated by haarvol in pieces
(:mod:`haarvol.io.sources.dicom_deflate`), and frames larger than the budget are refused
(pydicom decodes a frame whole, so it cannot be read in tiles). Every file is written by
pydicom; the bombs are its deflated files with 256 MiB of zeros deflated into them (about
250 kB), after the pixel data or inside the header. Each bomb runs in a fresh interpreter
(tests/conftest.py's ``fresh_process``) that measures its own peak RSS above a baseline
taken once pydicom is imported.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.data import get_testdata_file
from pydicom.uid import DeflatedExplicitVRLittleEndian, ExplicitVRLittleEndian

from haarvol.errors import FormatError
from haarvol.io.sources.dicom import open_dicom_series
from haarvol.volume.source import VolumeProxy

MiB = 1 << 20
PIXEL_DATA_TAG = b"\xe0\x7f\x10\x00"  # (7FE0,0010), little-endian


def deflated_ct(path: Path) -> Path:
    """pydicom's CT_small.dcm (128 x 128 int16), written by pydicom with the deflated syntax."""
    dataset = pydicom.dcmread(get_testdata_file("CT_small.dcm"))
    dataset.file_meta.TransferSyntaxUID = DeflatedExplicitVRLittleEndian
    dataset.save_as(path, enforce_file_format=True)
    return path


def with_zeros(path: Path, out: Path, where: str, zeros: int = 256 * MiB) -> Path:
    """``path`` (deflated) with an OB element of ``zeros`` zero bytes deflated into its
    dataset: a trailing padding element after the pixel data, or a private element before it."""
    with open(path, "rb") as handle:
        pydicom.filereader.read_preamble(handle, False)
        pydicom.filereader._read_file_meta_info(handle)
        meta_end = handle.tell()
    raw = path.read_bytes()
    dataset = zlib.decompress(raw[meta_end:], -zlib.MAX_WBITS)
    tag = b"\xfc\xff\xfc\xff" if where == "after" else b"\x09\x00\x01\x10"  # (FFFC,FFFC) or (0009,1001)
    cut = len(dataset) if where == "after" else dataset.index(PIXEL_DATA_TAG)
    deflate = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    block = bytes(16 * MiB)
    body = deflate.compress(dataset[:cut] + tag + b"OB\x00\x00" + zeros.to_bytes(4, "little"))
    for _ in range(zeros // len(block)):
        body += deflate.compress(block)
    body += deflate.compress(dataset[cut:]) + deflate.flush()
    out.write_bytes(raw[:meta_end] + body)
    return out


SCRIPT = r'''
import json, sys
import pydicom, pydicom.pixels  # imported before the baseline: the readers import them lazily
from haarvol.errors import FormatError
from haarvol.io.sources.dicom import open_dicom_series

path, budget = sys.argv[1], int(sys.argv[2])
baseline = rss_kib()
report = {"baseline_kib": baseline}
try:
    series = open_dicom_series(path, budget=budget)
    report["shape"] = list(series.shape)
    series.read_box((0, 0, 0), series.shape)
except FormatError as exc:
    report["error"] = str(exc)
report["peak_kib"] = rss_kib()
print(json.dumps(report))
'''


def test_a_deflated_file_reads_as_pydicom_reads_it(tmp_path: Path) -> None:
    for name in ("image_dfl.dcm", None):
        path = Path(get_testdata_file(name)) if name else deflated_ct(tmp_path / "ct.dcm")
        dataset = pydicom.dcmread(path)
        expected = pydicom.pixels.apply_rescale(dataset.pixel_array, dataset)  # haarvol reads modality values
        volume = VolumeProxy(open_dicom_series(path, budget=16 * MiB))
        assert np.array_equal(volume[...][0], expected), name


def test_a_deflate_bomb_after_the_pixel_data_is_refused_in_bounded_memory(
        tmp_path: Path, fresh_process: Callable[..., dict]) -> None:
    bomb = with_zeros(deflated_ct(tmp_path / "ct.dcm"), tmp_path / "bomb.dcm", "after")
    assert bomb.stat().st_size < 1 * MiB
    report = fresh_process(SCRIPT, bomb, 64 * MiB)
    assert report["shape"] == [1, 128, 128], report  # the header alone is read at opening
    assert "bomb.dcm: the deflated dataset inflates past the " in report["error"], report
    assert "its header declares (pixel data of 32768 bytes at offset " in report["error"], report
    assert (report["peak_kib"] - report["baseline_kib"]) * 1024 < 8 * MiB, report
    print(f"\n{bomb.stat().st_size} bytes, peak {report['peak_kib'] - report['baseline_kib']} KiB above the baseline")


def test_a_deflate_bomb_inside_the_header_is_refused_at_the_budget(
        tmp_path: Path, fresh_process: Callable[..., dict]) -> None:
    bomb = with_zeros(deflated_ct(tmp_path / "ct.dcm"), tmp_path / "bomb.dcm", "before")
    report = fresh_process(SCRIPT, bomb, 16 * MiB)
    assert "shape" not in report, report  # refused at opening: the header never ends within the budget
    assert report["error"].endswith("bomb.dcm: the deflated dataset inflates past an eighth of the memory budget "
                                    "(2097152 bytes) before its pixel data ends its header (a deflate bomb, or a "
                                    "header that declares too little)"), report
    assert (report["peak_kib"] - report["baseline_kib"]) * 1024 < 16 * MiB, report  # the budget
    print(f"\n{bomb.stat().st_size} bytes, peak {report['peak_kib'] - report['baseline_kib']} KiB above the baseline")


def test_a_truncated_deflated_file_is_a_clear_error(tmp_path: Path) -> None:
    path = deflated_ct(tmp_path / "ct.dcm")
    path.write_bytes(path.read_bytes()[:-2000])
    with pytest.raises(FormatError, match=r"ct\.dcm: (the deflated dataset ends early|.*cannot decode pixel data)"):
        open_dicom_series(path).read_box((0, 0, 0), (1, 128, 128))


def test_a_frame_larger_than_the_budget_is_refused_clearly(tmp_path: Path) -> None:
    """pydicom decodes a frame whole: one larger than the budget is refused, naming both sizes."""
    for syntax in (ExplicitVRLittleEndian, DeflatedExplicitVRLittleEndian):
        dataset = pydicom.dcmread(get_testdata_file("CT_small.dcm"))
        dataset.Rows = dataset.Columns = 1024
        dataset.PixelData = np.zeros((1024, 1024), np.int16).tobytes()
        dataset.file_meta.TransferSyntaxUID = syntax
        path = tmp_path / f"big-{syntax}.dcm"
        dataset.save_as(path, enforce_file_format=True)
        with pytest.raises(FormatError, match=r"Rows 1024 x Columns 1024 x 1 samples of 16 bits .*2097152 bytes.* "
                                              r"memory budget of 1048576 bytes"):
            open_dicom_series(path, budget=1 * MiB)
        corner = open_dicom_series(path, budget=4 * MiB).read_box((0, 5, 5), (1, 7, 7))
        assert corner.tolist() == [[[-1024] * 2] * 2]  # zeros, rescaled by the intercept -1024


def test_an_encapsulated_fragment_longer_than_the_file_is_refused_before_pydicom_reads_it(tmp_path: Path) -> None:
    """pydicom reads a fragment with one ``read(length)`` (found by the random fuzz: a 7 kB
    RLE file made it allocate 4 GiB); haarvol checks every item header against the file first."""
    raw = bytearray(Path(get_testdata_file("MR_small_RLE.dcm")).read_bytes())
    pixels = raw.index(PIXEL_DATA_TAG + b"OB\x00\x00\xff\xff\xff\xff")
    table = pixels + 12  # the basic offset table's item, then the first fragment's
    assert raw[table:table + 4] == b"\xfe\xff\x00\xe0"
    fragment = table + 8 + int.from_bytes(raw[table + 4:table + 8], "little")
    assert raw[fragment:fragment + 4] == b"\xfe\xff\x00\xe0"
    raw[fragment + 4:fragment + 8] = (1 << 31).to_bytes(4, "little")
    path = tmp_path / "rle.dcm"
    path.write_bytes(raw)
    series = open_dicom_series(path)
    with pytest.raises(FormatError, match=rf"rle\.dcm: a pixel data fragment at offset {fragment} declares "
                                          rf"2147483648 bytes; the file has {len(raw) - fragment - 8} after it"):
        series.read_box((0, 0, 0), series.shape)

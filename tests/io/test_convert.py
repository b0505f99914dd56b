"""Conversion between formats (slab by slab) and the info/convert commands."""

from __future__ import annotations

import json
from pathlib import Path

import nibabel
import numpy as np
import pytest

from haarvol.cli import main
from haarvol.errors import InvalidInputError
from haarvol.io import open_volume
from haarvol.io.sources.writers import create_writer
from haarvol.volume.ops import convert, value_range
from haarvol.volume.phantom import shepp_logan

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "data"


@pytest.mark.parametrize("target", ["a.vols", "a.hdr", "a.npy", "a.nii"])
def test_real_sample_converts_exactly_with_a_small_budget(tmp_path: Path, target: str) -> None:
    source = open_volume(SAMPLES / "colin27_t1.nii.gz")
    convert(source.source, tmp_path / target, budget=1 << 20)  # 1 MiB: many slabs
    copy = open_volume(tmp_path / target)
    assert copy.shape == source.shape and copy.dtype == source.dtype
    np.testing.assert_array_equal(copy[...], source[...])


def test_int16_ct_through_every_raw_format_keeps_values_and_spacing(tmp_path: Path) -> None:
    ct = shepp_logan((9, 10, 11), noise_hu=10)
    np.save(tmp_path / "ct.npy", ct)
    (tmp_path / "ct.hdr").unlink(missing_ok=True)
    source = open_volume(tmp_path / "ct.npy").source
    source.spacing = (3.0, 0.5, 0.25)
    convert(source, tmp_path / "ct.nii")
    nifti = open_volume(tmp_path / "ct.nii")
    assert nifti.spacing == (3.0, 0.5, 0.25)
    np.testing.assert_array_equal(nifti[...], ct)
    image = nibabel.load(tmp_path / "ct.nii")  # an independent reader of what we wrote
    np.testing.assert_array_equal(np.asarray(image.dataobj).transpose(), ct)
    assert image.header.get_zooms() == (0.25, 0.5, 3.0)
    convert(nifti.source, tmp_path / "ct2.hdr")
    raw = open_volume(tmp_path / "ct2.hdr")
    assert raw.spacing == (3.0, 0.5, 0.25)
    np.testing.assert_array_equal(raw[...], ct)


def test_vol_refuses_what_it_cannot_hold(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"VOLS holds 1 channel\(s\) of uint8; the volume has 1 of int16"):
        create_writer(tmp_path / "x.vols", (2, 2, 2), np.int16)
    with pytest.raises(InvalidInputError, match="cannot write this format"):
        create_writer(tmp_path / "x.png", (2, 2, 2), np.uint8)


def test_value_range_per_channel_and_non_finite(tmp_path: Path) -> None:
    data = np.random.default_rng(5).standard_normal((6, 5, 4, 2)).astype(np.float32)
    data[1, 2, 3, 1] = np.nan
    data[0, 0, 0, 0] = np.inf
    np.save(tmp_path / "f.npy", data)
    found = value_range(open_volume(tmp_path / "f.npy").source, budget=1 << 20)
    finite = np.where(np.isfinite(data), data, np.nan)
    assert found.minimum == tuple(float(v) for v in np.nanmin(finite.reshape(-1, 2), axis=0))
    assert found.maximum == tuple(float(v) for v in np.nanmax(finite.reshape(-1, 2), axis=0))
    assert found.non_finite == 2


def test_info_and_convert_commands(tmp_path: Path, capsys) -> None:
    assert main(["info", str(SAMPLES / "colin27_t1.vols"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "vols" and info["shape"] == [181, 217, 181] and info["dtype"] == "uint8"
    assert info["spacing"] == [1.0, 1.0, 1.0] and info["min"] == [0] and info["max"] == [254]
    assert main(["convert", str(SAMPLES / "colin27_t1.vols"), str(tmp_path / "c.npy"), "--memory-budget", "2M"]) == 0
    assert "wrote" in capsys.readouterr().out
    np.testing.assert_array_equal(np.load(tmp_path / "c.npy"), open_volume(SAMPLES / "colin27_t1.nii.gz")[...])
    assert main(["info", str(tmp_path / "c.npy")]) == 0
    text = capsys.readouterr().out
    assert "format: npy" in text and "max: [254]" in text
    assert main(["info", str(tmp_path / "nothing.vols")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_the_shipped_vol_sample_equals_the_nifti_sample() -> None:
    vol = open_volume(SAMPLES / "colin27_t1.vols")
    nifti = open_volume(SAMPLES / "colin27_t1.nii.gz")
    assert vol.spacing == nifti.spacing
    np.testing.assert_array_equal(vol[...], nifti[...])


def test_convert_to_a_tiff_stack_streams_pages_and_keeps_spacing(tmp_path: Path, capsys) -> None:
    source = open_volume(SAMPLES / "colin27_t1.vols")
    assert main(["convert", str(SAMPLES / "colin27_t1.vols"), str(tmp_path / "c.tif")]) == 0
    copy = open_volume(tmp_path / "c.tif")
    assert copy.shape == source.shape and copy.spacing == source.spacing
    np.testing.assert_array_equal(copy[...], source[...])


@pytest.mark.parametrize("name, destination", [("a.hdr", "a.hdr"), ("a.vols", "a.vols"), ("a.npy", "a.npy"),
                                               ("a.nii", "./a.nii"), ("a.npy", "link.npy")])
def test_convert_never_writes_over_its_source(tmp_path: Path, monkeypatch, capsys, name: str,
                                              destination: str) -> None:
    """``convert a.hdr a.hdr`` (or through a symlink) would rewrite the user's own file."""
    monkeypatch.chdir(tmp_path)
    convert(open_volume(SAMPLES / "colin27_t1.vols").source, tmp_path / name)
    (tmp_path / "link.npy").symlink_to(tmp_path / name)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file() and not p.is_symlink()}
    assert main(["convert", name, destination]) == 2
    assert "would overwrite the source file" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file() and not p.is_symlink()} == before

"""The encoder records value statistics and modality; ``info`` shows them; stores written
before them still open; serial, Dask and resumed encodes record the same."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pydicom
import pytest

import haarvol
from haarvol.cli import main
from haarvol.io import open_volume
from haarvol.io.sources.writers import create_writer
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.store.meta import INTEGRITY_FIELDS
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.stats import value_stats

CT_SERIES = Path(pydicom.__file__).parent / "data" / "test_files" / "dicomdirtests" / "98892001" / "CT5N"
SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"


def _nifti(path: Path, data: np.ndarray, descrip: bytes = b"", intent_name: bytes = b"") -> Path:
    with create_writer(path, data.shape, data.dtype, spacing=(1.0, 1.0, 1.0)) as writer:
        writer.write_box((0, 0, 0), data)
    with open(path, "r+b") as handle:  # the header's text fields, as a scanner's converter writes them
        handle.seek(148)
        handle.write(struct.pack("80s", descrip))
        handle.seek(328)
        handle.write(struct.pack("16s", intent_name))
    return path


def test_a_dicom_ct_records_its_values_and_the_modality_tag(tmp_path: Path) -> None:
    meta = haarvol.encode(CT_SERIES, tmp_path / "ct.zarr", levels=1, chunk=4)
    assert meta.modality is not None and meta.modality.name == "CT"
    assert meta.modality.reason == "from the source: DICOM Modality CT"
    assert meta.values is not None
    assert meta.values.to_dict() == value_stats(open_volume(CT_SERIES)[...]).to_dict()
    reopened = haarvol.open(tmp_path / "ct.zarr").meta  # what the store says, read back
    assert reopened.values == meta.values and reopened.modality == meta.modality


def test_a_nifti_t1_description_says_mr_over_hounsfield_like_values(tmp_path: Path) -> None:
    data = shepp_logan((12, 14, 16))   # int16 with air at -1000: alone it would read as CT
    plain = haarvol.encode(_nifti(tmp_path / "plain.nii", data), tmp_path / "plain.zarr", levels=1)
    assert plain.modality is not None and plain.modality.name == "CT"
    assert "Hounsfield" in plain.modality.reason
    described = haarvol.encode(_nifti(tmp_path / "t1.nii", data, b"T1 MPRAGE"), tmp_path / "t1.zarr", levels=1)
    assert described.modality is not None and described.modality.name == "MR"
    assert described.modality.reason == "from the source: NIfTI descrip 'T1 MPRAGE' names T1"
    assert described.values is not None and described.values.exact
    assert list(described.values.percentiles) == [(q, float(np.percentile(data, q, method="lower")))
                                                  for q, _ in described.values.percentiles]
    intent = haarvol.encode(_nifti(tmp_path / "i.nii", data, intent_name=b"mri"), tmp_path / "i.zarr", levels=1)
    assert intent.modality is not None and intent.modality.name == "MR"


def test_the_bundled_sample_records_exact_uint8_percentiles(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    meta = haarvol.encode(SAMPLE, tmp_path / "colin.zarr")
    data = open_volume(SAMPLE)[...]
    assert meta.values is not None and meta.values.to_dict() == value_stats(data).to_dict()
    assert meta.values.exact and meta.values.count == data.size
    assert meta.modality is not None and meta.modality.name == "unknown"   # a .vols says nothing; 0..255
    assert main(["info", str(tmp_path / "colin.zarr")]) == 0
    text = capsys.readouterr().out
    p = {q: meta.values.percentile(q) for q in (0.5, 1.0, 99.5)}
    assert (f"value range: {data.min():g} .. {data.max():g} (p0.5 {p[0.5]:g}, p1 {p[1.0]:g}, p99.5 {p[99.5]:g}; "
            "exact histogram)") in text
    assert f"modality: unknown ({meta.modality.reason})" in text
    assert main(["info", str(tmp_path / "colin.zarr"), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["values"] == meta.values.to_dict() and shown["modality"] == meta.modality.to_dict()


def _drop_recorded(store: Path) -> None:
    """Make ``store`` look written before values and modality were recorded (so before
    manifests too, which came later)."""
    document = json.loads((store / "zarr.json").read_text())
    for name in ("values", "modality", *INTEGRITY_FIELDS):
        del document["attributes"]["haarvol"][name]
    (store / "zarr.json").write_text(json.dumps(document))


def test_a_store_written_before_values_still_opens_and_says_so(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    store = tmp_path / "old.zarr"
    haarvol.encode("phantom:16", store, levels=1)
    _drop_recorded(store)
    meta = read_group_meta(open_byte_store(str(store)))
    assert meta.values is None and meta.modality is None
    assert np.array_equal(haarvol.open(store).read(0), open_volume("phantom:16")[...])
    assert main(["info", str(store)]) == 0
    assert "modality and value range: not recorded" in capsys.readouterr().out


def test_a_malformed_values_field_is_refused_naming_it(tmp_path: Path) -> None:
    store = tmp_path / "bad.zarr"
    haarvol.encode("phantom:8", store, levels=1)
    document = json.loads((store / "zarr.json").read_text())
    document["attributes"]["haarvol"]["values"]["count"] = "many"
    (store / "zarr.json").write_text(json.dumps(document))
    with pytest.raises(haarvol.errors.FormatError, match=r"zarr.json: field values\.count: expected a non-negative"):
        read_group_meta(open_byte_store(str(store)))


def _float_source(tmp_path: Path) -> Path:
    data = np.random.default_rng(4).normal(50, 20, (24, 20, 28)).astype(np.float32)
    data[3, 4, 5] = np.nan
    return _nifti(tmp_path / "float.nii", data)


@pytest.mark.parametrize("kind, chunk", [("uint8", 32), ("float32", 8)])
def test_resume_records_the_stats_of_a_one_shot_encode(tmp_path: Path, kind: str, chunk: int) -> None:
    source = str(SAMPLE) if kind == "uint8" else str(_float_source(tmp_path))
    one_shot = haarvol.encode(source, tmp_path / "one.zarr", levels=2, chunk=chunk)

    def stop_after_two(done: int, total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        haarvol.encode(source, tmp_path / "resumed.zarr", levels=2, chunk=chunk, progress=stop_after_two)
    resumed = haarvol.encode(source, tmp_path / "resumed.zarr", levels=2, chunk=chunk, resume=True)
    assert one_shot.values is not None and resumed.values is not None
    assert json.dumps(resumed.values.to_dict()) == json.dumps(one_shot.values.to_dict())
    assert resumed.modality == one_shot.modality


def test_dask_records_the_same_stats_as_serial(tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed", reason="needs haarvol[dask]")
    source = str(_float_source(tmp_path))
    serial = haarvol.encode(source, tmp_path / "serial.zarr", levels=1, chunk=8)
    dask = haarvol.encode(source, tmp_path / "dask.zarr", levels=1, chunk=8, workers=2)
    assert serial.values is not None and dask.values is not None
    assert json.dumps(dask.values.to_dict()) == json.dumps(serial.values.to_dict())
    assert serial.values.non_finite == 1 and not serial.values.exact

"""The add-on's default transfer function is AUTO: the store's recorded modality and values
choose it (real bpy, a process per case)."""

from __future__ import annotations

from pathlib import Path

import pydicom

import haarvol

CT_SERIES = Path(pydicom.__file__).parent / "data" / "test_files" / "dicomdirtests" / "98892001" / "CT5N"


def test_the_default_preset_is_auto_and_a_ct_store_gets_the_ct_window(bpy_case, tmp_path: Path) -> None:
    store = tmp_path / "ct.zarr"
    haarvol.encode(CT_SERIES, store, levels=1)
    out = bpy_case("auto_preset", store=str(store))
    assert (out["default"], out["preset"], out["table"]) == ("AUTO", "AUTO", "ct")
    assert out["transfer"] == "auto: ct (CT: from the source: DICOM Modality CT)"
    assert out["window"] == out["map_range"] == [-1000.0, 2000.0]


def test_auto_on_an_mri_store_uses_its_recorded_percentiles(bpy_case, colin) -> None:
    recorded = haarvol.open(colin.url).meta.values
    assert recorded is not None
    out = bpy_case("auto_preset", store=colin.url)
    assert (out["preset"], out["table"]) == ("AUTO", "mri")
    assert out["transfer"].startswith("auto: mri (unknown: ")
    assert out["window"] == [recorded.percentile(1.0), recorded.percentile(99.5)]

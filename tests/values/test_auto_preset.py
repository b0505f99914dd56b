"""The ``auto`` transfer preset: what it resolves to from a modality and value statistics,
in the renderers' resolve_transfer and in the scene logic the add-on uses."""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.cli.render import PRESET_CHOICES as CLI_CHOICES
from haarvol.errors import InvalidInputError
from haarvol.render.geometry import prepare
from haarvol.render.reference import resolve_transfer
from haarvol.render.transfer import PRESET_CHOICES, auto_transfer, preset
from haarvol.scene.shading import scene_transfer
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.stats import Modality, value_stats

MR_DATA = np.random.default_rng(1).integers(0, 4096, (10, 12, 14)).astype(np.uint16)


def lower(data: np.ndarray, q: float) -> float:
    return float(np.percentile(data, q, method="lower"))


def test_ct_is_the_ct_preset_with_its_hounsfield_window() -> None:
    tf = auto_transfer(Modality("CT", "from the source: DICOM Modality CT"), value_stats(MR_DATA))
    assert tf.window_ends() == (-1000.0, 2000.0)
    assert np.array_equal(tf.table, preset("ct").table)
    assert tf.name == "auto: ct (CT: from the source: DICOM Modality CT)"


def test_mr_is_mri_over_p05_to_p995_and_unknown_over_p1_to_p995() -> None:
    stats = value_stats(MR_DATA)
    mr = auto_transfer(Modality("MR", "test"), stats)
    assert mr.window_ends() == (lower(MR_DATA, 0.5), lower(MR_DATA, 99.5))
    assert np.array_equal(mr.table, preset("mri").table)
    unknown = auto_transfer(None, stats)   # guessed: 0..4095 unsigned is not Hounsfield
    assert unknown.window_ends() == (lower(MR_DATA, 1), lower(MR_DATA, 99.5))
    assert unknown.name.startswith("auto: mri (unknown: no modality in the source")


def test_constant_values_get_a_window_and_nothing_finite_is_refused() -> None:
    tf = auto_transfer(None, value_stats(np.full((2, 2, 2), 7, np.uint8)))
    assert tf.window_ends() == (7.0, 8.0)
    with pytest.raises(InvalidInputError, match="needs values with a finite one"):
        auto_transfer(None, value_stats(np.full((2, 2, 2), np.nan, np.float32)))


def test_preset_auto_needs_stats_and_the_named_presets_stay() -> None:
    with pytest.raises(InvalidInputError, match="needs the data's value statistics"):
        preset("auto")
    assert preset("AUTO", stats=value_stats(MR_DATA), window=(100, 50)).window_ends() == (0.0, 100.0)
    assert preset("ct").window_ends() == (-1000.0, 2000.0) and not preset("mri").resolved_window
    with pytest.raises(InvalidInputError, match=r"unknown transfer preset 'pet'; choose one of \['auto', 'ct'"):
        preset("pet")
    assert CLI_CHOICES == PRESET_CHOICES  # the parser's own copy (it loads no renderer)


def test_resolve_transfer_defaults_to_auto_from_the_texels() -> None:
    ct = prepare(shepp_logan((12, 14, 16)))
    assert resolve_transfer(None, ct).window_ends() == (-1000.0, 2000.0)   # Hounsfield-like values
    mr = prepare(MR_DATA)
    assert resolve_transfer("auto", mr).window_ends() == (lower(MR_DATA, 1), lower(MR_DATA, 99.5))
    # a source's hint (or a store's recorded modality) wins over the values
    said_mr = resolve_transfer(None, ct, hint="NIfTI descrip 'T2 FLAIR'")
    assert said_mr.name.startswith("auto: mri (MR: ")
    assert said_mr.window_ends()[0] == lower(shepp_logan((12, 14, 16)), 0.5)
    recorded = value_stats(np.array([[[0, 10, 20, 30]]], np.uint8))   # p99.5: index floor(3 * 0.995) = 2
    assert resolve_transfer(None, mr, stats=recorded, modality=Modality("MR", "x")).window_ends() == (0.0, 20.0)
    assert resolve_transfer(None, mr, window=(10, 5)).window_ends() == (0.0, 10.0)   # --window/--center replace it


def test_texel_stats_are_the_datas_for_integers_of_any_offset() -> None:
    data = (MR_DATA.astype(np.int32) - 30000)   # int32 data becomes nu2 offsets from -30000
    prepared = prepare(data)
    assert prepared.gl_dtype == "nu2"
    assert prepared.value_stats().to_dict() == value_stats(data.astype(np.int16)).to_dict()


def test_scene_transfer_uses_recorded_stats_and_says_which_table() -> None:
    ct_values = value_stats(shepp_logan((8, 8, 8)))
    tf, table = scene_transfer("auto", MR_DATA, ct_values, Modality("CT", "from the source: DICOM Modality CT"))
    assert (table, tf.window_ends()) == ("ct", (-1000.0, 2000.0))
    tf, table = scene_transfer("auto", MR_DATA)   # a store without recorded values: the level's data
    assert (table, tf.window_ends()) == ("mri", (lower(MR_DATA, 1), lower(MR_DATA, 99.5)))
    tf, table = scene_transfer("mri", MR_DATA)
    assert (table, tf.window_ends()) == ("mri", (float(MR_DATA.min()), float(np.percentile(MR_DATA, 99.5))))

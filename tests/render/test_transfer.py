"""Transfer functions: table lookup, windows, presets and the opacity correction."""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.errors import InvalidInputError
from haarvol.render.transfer import PRESETS, TransferFunction, correct_opacity, preset


def test_lookup_interpolates_between_entries_and_clamps_outside_the_window() -> None:
    table = np.array([[0, 0, 0, 0], [1, 0.5, 0, 0.2], [1, 1, 1, 1]], np.float32)
    tf = TransferFunction(table, low=10.0, high=30.0)
    rgba = tf.lookup(np.array([10.0, 15.0, 20.0, 25.0, 30.0, -1e9, 1e9]))
    np.testing.assert_allclose(rgba[1], 0.5 * table[0] + 0.5 * table[1], atol=1e-7)
    np.testing.assert_allclose(rgba[3], 0.5 * table[1] + 0.5 * table[2], atol=1e-7)
    np.testing.assert_allclose(rgba[[0, 2, 4]], table, atol=1e-7)
    np.testing.assert_allclose(rgba[5], table[0])
    np.testing.assert_allclose(rgba[6], table[2])


def test_from_points_is_piecewise_linear() -> None:
    tf = TransferFunction.from_points([(0, 0, 0, 0, 0), (0.5, 1, 1, 1, 0.5), (1, 1, 1, 1, 1)], low=0, high=100,
                                      size=101)
    np.testing.assert_allclose(tf.lookup(np.array([25.0, 50.0, 75.0]))[:, 3], [0.25, 0.5, 0.75], atol=1e-6)


def test_window_and_level() -> None:
    tf = preset("ct", window=(400, 40))
    assert (tf.low, tf.high) == (-160.0, 240.0)
    assert tf.window == (400.0, 40.0)
    assert tf.with_range(0, 10).window == (10.0, 5.0)
    with pytest.raises(InvalidInputError):
        tf.with_window(0, 40)


def test_presets() -> None:
    assert set(PRESETS) == {"ct", "mri"}
    ct = preset("ct")
    assert (ct.low, ct.high) == (-1000.0, 2000.0)
    air, brain, bone = ct.lookup(np.array([-1000.0, 30.0, 1200.0]))[:, 3]
    assert air == 0 and 0 < brain < bone
    mri = preset("mri")
    assert not mri.resolved_window
    data = np.arange(1000, dtype=np.float64)
    resolved = mri.resolved(data)
    assert resolved.low == 0 and resolved.high == pytest.approx(np.percentile(data, 99.5))
    assert resolved.lookup(np.array([0.0]))[0, 3] == 0  # the background is clear
    with pytest.raises(InvalidInputError, match="unknown transfer preset"):
        preset("pet")
    with pytest.raises(InvalidInputError, match="no window"):
        mri.lookup(np.array([1.0]))


def test_opacity_correction_composes_over_thickness() -> None:
    alpha = np.linspace(0, 1, 11)
    # two slabs of r1 and r2 units are one slab of r1 + r2
    a1, a2 = correct_opacity(alpha, 0.3), correct_opacity(alpha, 1.7)
    np.testing.assert_allclose(1 - (1 - a1) * (1 - a2), correct_opacity(alpha, 2.0), atol=1e-12)
    np.testing.assert_allclose(correct_opacity(alpha, 1.0), alpha, atol=1e-15)


@pytest.mark.parametrize("table", [np.zeros((1, 4)), np.zeros((4, 3)), np.full((4, 4), 2.0)])
def test_bad_tables_are_refused(table: np.ndarray) -> None:
    with pytest.raises(InvalidInputError):
        TransferFunction(table)


def test_bad_windows_and_units_are_refused() -> None:
    with pytest.raises(InvalidInputError):
        TransferFunction(np.zeros((4, 4)), low=1, high=1)
    with pytest.raises(InvalidInputError):
        TransferFunction(np.zeros((4, 4)), unit=0)

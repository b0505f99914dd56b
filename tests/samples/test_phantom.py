"""The synthetic CT phantom: HU values, geometry, reproducibility, and exact transform."""

from __future__ import annotations

import numpy as np
import pytest

import haarvol
from haarvol.errors import InvalidInputError
from haarvol.volume.phantom import AIR_HU, shepp_logan


def test_tissue_values_and_geometry() -> None:
    volume = shepp_logan((40, 48, 56))
    assert volume.shape == (40, 48, 56) and volume.dtype == np.int16
    assert set(np.unique(volume)) <= {AIR_HU, 1200, 30, 8, 45, 60, 70, 75, 300}
    assert volume[0, 0, 0] == AIR_HU and volume[20, 24, 28] != AIR_HU
    # the skull is a closed shell: along the x axis through the centre, bone comes before brain
    row = volume[20, 24]
    first = int(np.argmax(row != AIR_HU))
    assert row[first] == 1200 and 30 in row


def test_noise_is_seeded_and_clipped() -> None:
    a = shepp_logan((16, 16, 16), noise_hu=20.0, seed=3)
    b = shepp_logan((16, 16, 16), noise_hu=20.0, seed=3)
    c = shepp_logan((16, 16, 16), noise_hu=20.0, seed=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert a.min() >= -1024 and a.max() <= 3071


def test_bad_arguments() -> None:
    with pytest.raises(InvalidInputError, match="three positive lengths"):
        shepp_logan((4, 4))
    with pytest.raises(InvalidInputError, match="noise_hu"):
        shepp_logan((4, 4, 4), noise_hu=-1)


def test_lossless_transform_of_the_noisy_phantom_is_exact() -> None:
    volume = shepp_logan((33, 40, 47), noise_hu=15.0)
    decomposition = haarvol.forward(volume, haarvol.max_levels(volume.shape))
    assert np.array_equal(haarvol.inverse(decomposition), volume)

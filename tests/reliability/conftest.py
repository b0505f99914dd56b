"""Shared by the reliability tests: real stores of the noisy CT phantom."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.volume.phantom import shepp_logan


@pytest.fixture(scope="module")
def phantom_store(tmp_path_factory) -> Callable[..., tuple[Path, np.ndarray]]:
    """``make(shape, levels, chunk)``: a store encoded from the phantom, and the phantom."""

    def make(shape: tuple[int, int, int], levels: int, chunk: int) -> tuple[Path, np.ndarray]:
        tmp = tmp_path_factory.mktemp("phantom")
        data = shepp_logan(shape, noise_hu=10.0)
        np.save(tmp / "ct.npy", data)
        haarvol.encode(tmp / "ct.npy", tmp / "ct.zarr", levels=levels, chunk=chunk)
        return tmp / "ct.zarr", data

    return make

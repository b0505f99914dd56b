"""Stores the export tests share: the real Colin27 MRI sample and small phantoms whose
three axis lengths differ (so that any swap of axes shows)."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.io import open_volume
from haarvol.volume.phantom import shepp_logan

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"


@dataclass
class Store:
    url: str
    levels: int
    data: np.ndarray          # the full-resolution source
    spacing: tuple[float, float, float]

    def level(self, k: int, roi=None) -> np.ndarray:
        return haarvol.open(self.url).read(k, roi=roi)


@pytest.fixture(scope="session")
def colin(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """The 181x217x181 uint8 Colin27 T1 MRI (1 mm), 3 levels."""
    folder = tmp_path_factory.mktemp("colin")
    meta = haarvol.encode(SAMPLE, folder / "colin.zarr")
    data = np.asarray(open_volume(SAMPLE)[...])
    return Store(str(folder / "colin.zarr"), meta.levels, data, meta.spacing)


@pytest.fixture(scope="session")
def phantom(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """A 20x27x34 int16 CT phantom (HU, air -1000), 2 levels: z divides by 4, y and x do not."""
    folder = tmp_path_factory.mktemp("phantom")
    data = shepp_logan((20, 27, 34))
    np.save(folder / "phantom.npy", data)
    meta = haarvol.encode(folder / "phantom.npy", folder / "phantom.zarr", levels=2)
    return Store(str(folder / "phantom.zarr"), meta.levels, data, meta.spacing)


@pytest.fixture(scope="session")
def rgba(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """A 12x14x16 RGBA uint8 volume with distinct channels, 1 level."""
    folder = tmp_path_factory.mktemp("rgba")
    z, y, x = np.mgrid[0:12, 0:14, 0:16]
    data = np.stack([x * 15, y * 17, z * 20, (x + y + z) % 7 * 30], axis=-1).astype(np.uint8)
    np.save(folder / "rgba.npy", data)
    meta = haarvol.encode(folder / "rgba.npy", folder / "rgba.zarr", levels=1)
    return Store(str(folder / "rgba.zarr"), meta.levels, data, meta.spacing)


def _run_python(code: str, *, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full_env,
                          timeout=timeout)


@pytest.fixture(scope="session")
def run_python():
    """Run code in a fresh interpreter: for bpy (whose bundled pxr must not meet usd-core's)
    and for the openvdb search order, which a process decides once."""
    return _run_python

"""The benchmark volumes: the Colin27 T1 MRI sample and haarvol's CT phantom (512³ in a
full run; a crop and 64³ with ``--quick``), plus a CT-like uint8 ``.vols`` painted slab
by slab for the out-of-core encode (its source must be read through the paged reader)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.report import Volume
from haarvol.errors import FormatError
from haarvol.io.sources.formats import open_volume
from haarvol.io.sources.vol import create_vol
from haarvol.volume.phantom import _ELLIPSOIDS, AIR_HU, shepp_logan

__all__ = ["SAMPLE", "SAMPLE_VOLS", "load_volumes", "save_source", "write_ct_vols", "phantom_hu"]

MiB = 1 << 20
SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "data"
SAMPLE = SAMPLES / "colin27_t1.nii.gz"
SAMPLE_VOLS = SAMPLES / "colin27_t1.vols"   # the same voxels as a VOL file: read through the paged reader
QUICK_CROP = (slice(60, 124), slice(70, 134), slice(60, 124))   # 64³ through the middle of the brain


def load_volumes(work: Path, quick: bool) -> list[Volume]:
    """Both volumes, each written once to a ``.npy`` in ``work`` (memory-mapped by
    :func:`haarvol.io.open_volume`): every encode reads that file, and it is the raw
    volume the streaming section reads and downloads whole."""
    if not SAMPLE.is_file():
        raise FormatError(f"{SAMPLE}: the Colin27 sample is missing (it ships in samples/data of the repository)")
    colin = open_volume(SAMPLE)[...]
    if quick:
        colin = np.ascontiguousarray(colin[QUICK_CROP])
    edge = 64 if quick else 512
    ct = open_volume(f"phantom:{edge}")[...]
    shape = "×".join(map(str, colin.shape))
    volumes = [
        Volume("Colin27 T1 MRI" + (" (crop)" if quick else ""), "colin27", "", colin,
               f"`{SAMPLE.relative_to(SAMPLES.parents[1])}`" + (f", cropped to {shape}" if quick else "")
               + f": {shape} uint8, 1 mm"),
        Volume(f"CT phantom {edge}³", f"phantom{edge}", "", ct,
               f"`phantom:{edge}` (`haarvol.volume.phantom.shepp_logan` through `haarvol.io.open_volume`): "
               f"{edge}³ int16 HU"),
    ]
    return [save_source(work, volume) for volume in volumes]


def save_source(work: Path, volume: Volume) -> Volume:
    """Write the volume's voxels to ``work/<slug>.npy`` and make that its ``source``."""
    path = work / f"{volume.slug}.npy"
    np.save(path, volume.data)
    volume.source = str(path)
    return volume


def phantom_hu(n: int, x0: int, x1: int) -> NDArray[Any]:
    """Columns ``x0:x1`` of ``shepp_logan((n, n, n))``, painted with the same ellipsoids
    and float64 arithmetic, restricted to each ellipsoid's bounding box."""
    axis = np.linspace(-1.0, 1.0, n, dtype=np.float64) if n > 1 else np.zeros(1)
    z, y, x = axis, axis, axis[x0:x1]
    yy, xx = y[:, None], x[None, :]
    out = np.full((n, n, x1 - x0), AIR_HU, dtype=np.int16)
    for (cx, cy, cz), (a, b, c), angle, value in _ELLIPSOIDS:
        cos, sin = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        dx, dy = xx - cx, yy - cy
        u = (dx * cos + dy * sin) / a
        v = (-dx * sin + dy * cos) / b
        uv = u * u + v * v                      # (y, x)
        ww = ((z - cz) / c) ** 2                # (z,)
        zs = np.flatnonzero(ww <= 1.0)
        ys, xs = np.nonzero(uv <= 1.0)
        if not (zs.size and ys.size):
            continue
        zsl = slice(zs[0], zs[-1] + 1)
        ysl, xsl = slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1)
        inside = uv[None, ysl, xsl] + ww[zsl, None, None] <= 1.0
        out[zsl, ysl, xsl][inside] = value
    return out


def check_painter(n: int = 32) -> None:
    """The slab painter must reproduce the phantom exactly, or the volume is not what the report says."""
    slabs = np.concatenate([phantom_hu(n, x0, min(n, x0 + 8)) for x0 in range(0, n, 8)], axis=2)
    if not np.array_equal(slabs, shepp_logan((n, n, n))):
        raise AssertionError("the slab painter differs from haarvol.volume.phantom.shepp_logan")


def write_ct_vols(path: Path, n: int, *, noise_hu: float = 10.0, level: float = 40.0, width: float = 400.0,
                  seed: int = 20240607) -> float:
    """A CT-like uint8 ``.vols`` of ``n``³ written 16 x-columns at a time (never whole in
    memory): the phantom in HU plus Gaussian noise, through a soft-tissue window."""
    check_painter()
    start = time.perf_counter()
    low = level - width / 2.0
    with create_vol(path, (n, n, n), budget=16 * MiB) as writer:
        for x0 in range(0, n, 16):
            x1 = min(n, x0 + 16)
            hu = phantom_hu(n, x0, x1).astype(np.float32)
            hu += np.random.default_rng([seed, x0]).standard_normal(hu.shape, dtype=np.float32) * noise_hu
            writer.write_box((0, 0, x0), np.clip(np.rint((hu - low) * (255.0 / width)), 0, 255).astype(np.uint8))
    return time.perf_counter() - start

"""A real browser reads the OME-Zarr view: Neuroglancer's client (the static build of the
``neuroglancer`` wheel) in headless Chromium with software WebGL, its layer source the view that
``haarvol serve`` answers under ``/ngff/`` (``zarr3://http://127.0.0.1:PORT/ngff/``), draws a
cross section of each level of the Colin27 MRI; the screenshot is compared with haarvol's own
slice of that level (:meth:`HaarStore.read`).

The section is laid so that each screen pixel's centre falls on the centre of one voxel of level
``k`` (``crossSectionScale`` = the level's voxel size, the position on a voxel boundary of the
level's own grid, haarvol's: voxel ``i`` of level ``k`` is the mean of level-0 voxels
``[2^k i, 2^k (i + 1))``, centred at ``2^k i + (2^k - 1) / 2``), and the shader shows the raw
value (``toNormalized`` of uint8: value / 255). So the expected picture needs no interpolation:
pixel ``(row, col)`` is voxel ``(y0 + row, x0 + col)`` of the slice, and outside the level's
extent it is Neuroglancer's cross-section background. Nothing else talks to anything but 127.0.0.1
(:data:`neuroglancer_helpers.CHROMIUM_FLAGS`).
"""

from __future__ import annotations

import json
import os
import re
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import neuroglancer
import numpy as np
import pytest
from PIL import Image

import haarvol
from haarvol.store.serve import serve_in_thread

from .neuroglancer_helpers import Browser, neuroglancer_in_chromium

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"
SIZE = (256, 256)  # canvas (width, height): every level of the 181x217x181 volume fits at one pixel per voxel
BACKGROUND = 128  # Neuroglancer's cross-section background (0.5 grey) where the section leaves the volume
# The bounds. Pixel centres sit on voxel centres and the shader shows the raw value, so a correct
# view gives the slice itself (measured: every pixel equal, at every level, hence a correlation of 1);
# the bounds leave room for the software rasterizer's rounding of a few pixels. The normalized
# cross-correlation alone is a weak test on a smooth MRI (measured, levels 0-3: the next slice
# 0.97-0.99, the slice one voxel off in x 0.76-0.97, the mirrored slice 0.90-0.97, the coarser level
# 0.93-0.99), so the pixels must also agree: within one grey level for 99 % of the data region
# (measured: 100 % for the right slice, at most 52 % for any of those wrong ones).
NCC_BOUND = 0.99
AGREE_BOUND = 0.99
# OME-NGFF unit names the view may carry -> metres, Neuroglancer's unit of length
_METRES = {"meter": 1.0, "millimeter": 1e-3, "micrometer": 1e-6, "nanometer": 1e-9}
# set to a path, the level-0 screenshot is written there (docs/neuroglancer-ngff-view.png is one)
SHOT_ENV = "HAARVOL_NEUROGLANCER_PNG"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Colin27 MRI (181x217x181 uint8, 1 mm) in bricks of 64: levels 0 to 3."""
    path = tmp_path_factory.mktemp("neuroglancer") / "colin27.haar"
    haarvol.encode(SAMPLE, path, chunk=64)
    return path


@pytest.fixture(scope="module")
def view(store: Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """``haarvol serve``'s server on 127.0.0.1: the view's URL and its group document's multiscale."""
    server, base = serve_in_thread(store)
    try:
        with urllib.request.urlopen(f"{base}/ngff/zarr.json", timeout=30) as answer:
            multiscale = json.load(answer)["attributes"]["ome"]["multiscales"][0]
        yield f"{base}/ngff/", multiscale
    finally:
        server.shutdown()
        server.server_close()


def _dimensions(multiscale: dict[str, Any]) -> neuroglancer.CoordinateSpace:
    """Global axes ``x, y, z`` (x across the screen, y down, z through it), one unit each a level-0
    voxel: its OME scale in the axes' unit, in metres (or unitless where the view has no unit)."""
    axes = [axis for axis in multiscale["axes"] if axis["type"] == "space"]
    assert [axis["name"] for axis in axes] == ["z", "y", "x"], multiscale["axes"]
    scale = multiscale["datasets"][0]["coordinateTransformations"][0]["scale"]
    units = [axis.get("unit") for axis in axes]
    assert all(unit is None or unit in _METRES for unit in units), f"axis units {units}: expected one of {_METRES}"
    metres = [scale[i] * _METRES[units[i]] if units[i] else scale[i] for i in (2, 1, 0)]
    return neuroglancer.CoordinateSpace(names=["x", "y", "z"], units=["m" if units[i] else "" for i in (2, 1, 0)],
                                        scales=metres)


@pytest.fixture(scope="module")
def browser(view: tuple[str, dict[str, Any]]) -> Iterator[Browser]:
    """Neuroglancer in headless Chromium, one image layer: the view, shown in one cross section (xy)."""
    url, multiscale = view
    with neuroglancer_in_chromium(SIZE) as opened:
        with opened.viewer.txn() as state:
            state.dimensions = _dimensions(multiscale)
            state.layers["haarvol"] = neuroglancer.ImageLayer(
                source=f"zarr3://{url}", shader="void main() { emitGrayscale(toNormalized(getDataValue())); }")
            state.layout = "xy"
            state.show_axis_lines = False
            state.show_scale_bar = False
            state.show_default_annotations = False
        yield opened


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalized cross-correlation of two equally shaped arrays."""
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def _resolution_metres(metadata: dict[str, Any]) -> float:
    """The resolution Neuroglancer drew the layer at (its screenshot's metadata, e.g. ``"2mm"``), in metres."""
    (layer,) = metadata["layerResolutionData"]
    match = re.fullmatch(r"\s*([0-9.]+)\s*(nm|µm|um|mm|m)\s*", layer["resolution"])
    assert match is not None, f"layer resolution {layer['resolution']!r}: expected a length like '2mm'"
    return float(match[1]) * {"nm": 1e-9, "µm": 1e-6, "um": 1e-6, "mm": 1e-3, "m": 1.0}[match[2]]


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_neuroglancer_draws_each_level_as_haarvol_reads_it(store: Path, view: tuple[str, dict[str, Any]],
                                                           browser: Browser, level: int) -> None:
    opened = haarvol.open(str(store))
    assert opened.levels == 3
    data = opened.read(level)  # (z, y, x), uint8
    _, multiscale = view
    translation = multiscale["datasets"][0]["coordinateTransformations"][1]["translation"]
    spacing = multiscale["datasets"][0]["coordinateTransformations"][0]["scale"]
    origin = np.array([translation[i] / spacing[i] for i in (2, 1, 0)])  # level-0 voxel 0's centre, x y z
    size = 2**level  # the level's voxel, in level-0 voxels
    z_index = int(0.4 * data.shape[0])  # an axial section through the ventricles
    centre = np.array([data.shape[2] // 2, data.shape[1] // 2, z_index])  # the voxel at the canvas' centre
    corner = centre - [SIZE[0] // 2, SIZE[1] // 2, 0]  # the voxel at the canvas' top left pixel
    # the position: the boundary before the centre voxel in x and y (the canvas' middle falls between
    # two pixels), that voxel's centre in z
    voxel_centre = origin + size * centre + (size - 1) / 2
    position = voxel_centre - [size / 2, size / 2, 0]
    with browser.viewer.txn() as state:
        state.position = position.tolist()
        state.cross_section_scale = size
    shot, metadata = browser.screenshot()
    if level == 0 and os.environ.get(SHOT_ENV):
        target = Path(os.environ[SHOT_ENV])
        partial = target.with_name(target.name + ".partial")
        Image.fromarray(shot).save(partial, format="PNG", optimize=True)
        partial.replace(target)

    assert shot.shape == (SIZE[1], SIZE[0], 3)
    assert (shot[..., 0] == shot[..., 1]).all() and (shot[..., 1] == shot[..., 2]).all(), "expected grey"
    grey = shot[..., 0].astype(np.float64)
    # Neuroglancer drew this level: the layer's resolution is the level's voxel
    assert _resolution_metres(metadata) == pytest.approx(size * _dimensions(multiscale).scales[0])

    rows = np.arange(SIZE[1]) + corner[1]
    cols = np.arange(SIZE[0]) + corner[0]
    inside = ((rows >= 0) & (rows < data.shape[1]))[:, None] & ((cols >= 0) & (cols < data.shape[2]))[None, :]
    expected = data[z_index][np.clip(rows, 0, data.shape[1] - 1)[:, None], np.clip(cols, 0, data.shape[2] - 1)]
    region, want = grey[inside], expected[inside].astype(np.float64)
    # the whole slice is on the canvas, and it is not blank: it has the section's contrast
    assert inside.sum() == data.shape[1] * data.shape[2]
    assert region.std() > 10 and len(np.unique(region)) > 32, f"a blank section: std {region.std():.1f}"
    # beyond every level: the background. (Level k ends at the volume's edge rounded up to 2^k voxels, and
    # where a finer level ends Neuroglancer draws the coarser ones: the coarsest level's extent is the layer's.)
    coarsest = opened.level_shape(opened.levels)
    reach = [n * 2 ** (opened.levels - level) for n in coarsest[1:]]  # in this level's voxels, y and x
    beyond = ~(((rows >= 0) & (rows < reach[0]))[:, None] & ((cols >= 0) & (cols < reach[1]))[None, :])
    assert beyond.any() and (grey[beyond] == BACKGROUND).all(), (
        f"beyond the levels' extent: values {np.unique(grey[beyond])[:8]}, expected the background {BACKGROUND}")
    ncc = _ncc(region, want)
    agree = float(np.mean(np.abs(region - want) <= 1))
    assert ncc > NCC_BOUND and agree >= AGREE_BOUND, (
        f"level {level}: the section against haarvol's slice: correlation {ncc:.4f} (bound {NCC_BOUND}), "
        f"{agree:.1%} of the pixels within one grey level (bound {AGREE_BOUND:.0%}), "
        f"max |difference| {np.abs(region - want).max():.0f}")

"""Image-space error per level of the real sample's progressive stream, and the sheet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from haarvol.render.camera import Camera
from haarvol.render.sheet import contact_sheet, image_error, render_levels, save_png, ssim

from .conftest import SAMPLE_VOLS

pytestmark = pytest.mark.gpu  # the gl fixture skips only when no GL context can be made


@pytest.mark.parametrize("method", ["planes3d", "stacks2d"])
def test_image_error_falls_level_by_level_to_zero_on_the_real_sample(gl, colin27_store, method: str) -> None:
    gl.resize((64, 64))
    renders = render_levels(colin27_store, gl, camera=Camera(30, 20), method=method, planes=96)
    assert [r.level for r in renders] == [3, 2, 1, 0]
    assert renders[-1].shape == (181, 217, 181)
    errors = [r.error for r in renders]
    rmse = [e.rmse for e in errors]
    assert all(a > b for a, b in zip(rmse, rmse[1:])), rmse                 # strictly falling
    assert [e.max_abs for e in errors][-1] == 0 and math.isinf(errors[-1].psnr) and errors[-1].ssim == 1.0
    psnr = [e.psnr for e in errors]
    assert all(a < b for a, b in zip(psnr, psnr[1:]))
    assert all(a < b for a, b in zip([e.ssim for e in errors], [e.ssim for e in errors][1:]))
    assert errors[0].psnr > 12 and errors[0].ssim > 0.5          # a blurred head, not noise
    nbytes = [r.nbytes for r in renders]
    assert all(a < b for a, b in zip(nbytes, nbytes[1:]))
    # every level is drawn at the same world size: the silhouettes nearly coincide
    masks = [r.image[..., 3] > 0.05 for r in renders]
    for mask in masks[:-1]:
        assert (mask ^ masks[-1]).mean() < 0.03


def test_the_store_and_the_file_give_the_same_full_resolution_image(gl, colin27_store, colin27) -> None:
    gl.resize((48, 48))
    camera = Camera(-60, 30)
    from_store = render_levels(colin27_store, gl, camera=camera, planes=64, every=False)
    from_file = render_levels(SAMPLE_VOLS, gl, camera=camera, planes=64, every=False)
    direct = gl.render(colin27, transfer="mri", camera=camera, planes=64)
    assert len(from_store) == len(from_file) == 1 and from_store[0].error is None
    np.testing.assert_array_equal(from_store[0].image, from_file[0].image)
    np.testing.assert_array_equal(direct, from_store[0].image)


def test_contact_sheet(gl, colin27_store, tmp_path) -> None:
    gl.resize((40, 32))
    renders = render_levels(colin27_store, gl, planes=32)
    sheet = contact_sheet(renders, title="colin27")
    assert sheet.size[0] == 8 + 4 * (40 + 8)
    assert sheet.size[1] > 32 + 40                            # title and captions
    path = tmp_path / "sheet.png"
    sheet.save(path)
    from PIL import Image

    with Image.open(path) as image:
        assert image.size == sheet.size
    single = save_png(renders[-1].image, tmp_path / "level0.png")
    with Image.open(single) as image:
        assert image.size == (40, 32) and image.mode == "RGB"
        assert np.asarray(image).max() > 100


def test_ssim_and_image_error_basics() -> None:
    rng = np.random.default_rng(0)
    a = rng.random((24, 24, 3))
    assert ssim(a, a) == pytest.approx(1.0)
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    assert 0 < ssim(a, b) < 0.99 and ssim(a, b) == pytest.approx(ssim(b, a))
    rgba = np.concatenate([a * 0.5, np.full((24, 24, 1), 0.5)], axis=-1)
    same = image_error(rgba, rgba)
    assert same.max_abs == 0 and math.isinf(same.psnr) and same.ssim == 1.0
    off = rgba.copy()
    off[..., :3] += 0.01
    assert image_error(rgba, off).psnr == pytest.approx(40.0)

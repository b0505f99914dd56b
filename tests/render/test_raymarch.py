"""The independent ray marcher, and the slice renderers scored against it (no GL for the first tests)."""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.errors import InvalidInputError
from haarvol.render.camera import Camera
from haarvol.render.raymarch import ray_march
from haarvol.render.reference import render_reference
from haarvol.render.sheet import _gaussian_filter, display, image_error
from haarvol.render.transfer import TransferFunction, correct_opacity

FOG = TransferFunction(np.tile(np.array([[1.0, 0.5, 0.25, 0.1]], np.float32), (2, 1)), low=0.0, high=1.0, unit=1.0)
# a thin shell of opacity around value 0.5: the surface of a ball, where fixed planes cut bands
SHELL = TransferFunction.from_points([(0, 0, 0, 0, 0), (0.45, 0, 0, 0, 0), (0.5, 1, 0.9, 0.8, 0.6),
                                      (0.55, 0, 0, 0, 0), (1, 0, 0, 0, 0)], low=0.0, high=1.0, unit=1.0)


def _ball(n: int = 24) -> np.ndarray:
    z, y, x = np.mgrid[0:n, 0:n, 0:n] + 0.5
    r = np.sqrt((x - n / 2) ** 2 + (y - n / 2) ** 2 + (z - n / 2) ** 2)
    return np.clip(1.0 - r / (0.8 * n), 0.0, 1.0).astype(np.float32)


@pytest.mark.parametrize("step", [0.25, 0.3, 1.0])
def test_a_fog_integrates_exactly_whatever_the_step(step: float) -> None:
    image = ray_march(np.ones((10, 12, 14)), (2.0, 1.0, 1.0), FOG, camera=Camera(-90, 90), size=(16, 16), step=step)
    expected = correct_opacity(float(np.float32(0.1)), 20.0)    # 20 units deep along z, a last short segment
    assert image[8, 8, 3] == pytest.approx(expected, abs=1e-9)
    np.testing.assert_allclose(image[8, 8, :3], np.array([1.0, 0.5, 0.25]) * expected, atol=1e-9)


def test_many_planes_converge_to_the_ray_march() -> None:
    ball, camera = _ball(16), Camera(35, 25)
    tf = SHELL.resolved(ball)
    marched = ray_march(ball, (1.0, 1.0, 1.0), tf, camera=camera, size=(32, 32), step=0.1)
    errors = [image_error(marched, render_reference(ball, transfer=tf, camera=camera, size=(32, 32), planes=p,
                                                    jitter=False)).rmse for p in (14, 28, 112)]
    assert errors[0] > errors[1] > errors[2] and errors[2] < 0.01


def test_jitter_turns_the_bands_of_few_planes_into_fine_grain() -> None:
    """Fixed depths cut the shell into rings: smooth error, left after a blur; jittered
    samples err from pixel to pixel, and a blur (the eye at a distance) averages it away."""
    ball, camera = _ball(), Camera(35, 25)
    tf = SHELL.resolved(ball)
    marched = display(ray_march(ball, (1.0, 1.0, 1.0), tf, camera=camera, size=(96, 96), step=0.1))
    blurred = {}
    for jitter in (False, True):
        image = display(render_reference(ball, transfer=tf, camera=camera, size=(96, 96), planes=12, jitter=jitter))
        blurred[jitter] = float(np.sqrt(np.mean(_gaussian_filter(image - marched) ** 2)))
    assert blurred[True] < 0.6 * blurred[False], blurred      # measured 0.47


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(InvalidInputError, match="window"):
        ray_march(np.ones((4, 4, 4)), (1, 1, 1), TransferFunction(np.ones((2, 4), np.float32)))
    with pytest.raises(InvalidInputError, match="step"):
        ray_march(np.ones((4, 4, 4)), (1, 1, 1), FOG, step=0)
    with pytest.raises(InvalidInputError, match="scalar"):
        ray_march(np.ones((4, 4, 4, 4)), (1, 1, 1), FOG)

"""Cameras: the orbit convention, view matrices, and that the volume always fits."""

from __future__ import annotations

import numpy as np
import pytest

from haarvol.errors import InvalidInputError
from haarvol.render.camera import Camera

BOX = np.array([30.0, 40.0, 20.0])  # world xyz


def test_orbit_convention() -> None:
    frame = Camera(0, 0).frame(BOX, (64, 64))
    centre = BOX / 2
    np.testing.assert_allclose(frame.forward, [-1, 0, 0], atol=1e-12)
    assert frame.eye[0] > BOX[0] and np.allclose(frame.eye[1:], centre[1:])
    np.testing.assert_allclose(frame.view[1, :3], [0, 0, 1], atol=1e-12)   # image up = +z (array axis 0)
    np.testing.assert_allclose(frame.view[0, :3], [0, 1, 0], atol=1e-12)   # image right = +y
    side = Camera(90, 0).frame(BOX, (64, 64))
    np.testing.assert_allclose(side.forward, [0, -1, 0], atol=1e-12)
    top = Camera(-90, 90).frame(BOX, (64, 64))
    np.testing.assert_allclose(top.forward, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(top.view[0, :3], [1, 0, 0], atol=1e-12)     # straight above: x right, y up
    np.testing.assert_allclose(top.view[1, :3], [0, 1, 0], atol=1e-12)


def test_target_is_given_in_zyx_order() -> None:
    frame = Camera(0, 0, distance=100, target=(5.0, 6.0, 7.0)).frame(BOX, (32, 32))
    np.testing.assert_allclose(frame.eye, [107.0, 6.0, 5.0])


def test_view_matrix_camera_reproduces_the_orbit() -> None:
    orbit = Camera(37, -22, projection="perspective").frame(BOX, (50, 40))
    fixed = Camera.from_view_matrix(orbit.view, projection="perspective").frame(BOX, (50, 40))
    np.testing.assert_allclose(fixed.eye, orbit.eye, atol=1e-9)
    np.testing.assert_allclose(fixed.forward, orbit.forward, atol=1e-12)
    np.testing.assert_allclose(fixed.view_projection, orbit.view_projection, atol=1e-9)


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
@pytest.mark.parametrize("size", [(64, 64), (80, 40), (40, 80)])
def test_the_box_fits_the_image_from_any_side(projection: str, size: tuple[int, int]) -> None:
    corners = np.array([[i, j, k, 1] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * np.r_[BOX, 1]
    for azimuth, elevation in np.random.default_rng(0).uniform([-180, -90], [180, 90], (20, 2)):
        frame = Camera(azimuth, elevation, projection=projection).frame(BOX, size)
        clip = corners @ frame.view_projection.T
        ndc = clip[:, :3] / clip[:, 3:]
        assert np.all(np.abs(ndc) <= 1.0), (azimuth, elevation, ndc)


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_the_centre_ray_goes_through_the_target(projection: str) -> None:
    frame = Camera(123, 34, projection=projection).frame(BOX, (33, 21))
    origins, directions = frame.rays()
    assert origins.shape == directions.shape == (21, 33, 3)
    o, d = origins[10, 16], directions[10, 16]
    miss = np.cross(BOX / 2 - o, d)
    assert np.linalg.norm(miss) < 1e-9
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0)


def test_bad_cameras_are_refused() -> None:
    with pytest.raises(InvalidInputError):
        Camera(projection="fisheye")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError):
        Camera(fov_y=180)
    with pytest.raises(InvalidInputError):
        Camera(view=np.eye(3))
    with pytest.raises(InvalidInputError):
        Camera(zoom=0)


def test_anatomical_views_look_from_that_side_with_superior_up() -> None:
    from haarvol.render.camera import anatomical_orientation

    # the box frame is the world (RAS+): x right, y anterior, z superior
    expected = {  # view: (forward, image right, image up)
        "left": ([1, 0, 0], [0, -1, 0], [0, 0, 1]),        # anterior on the image's left
        "right": ([-1, 0, 0], [0, 1, 0], [0, 0, 1]),
        "anterior": ([0, -1, 0], [-1, 0, 0], [0, 0, 1]),   # facing the patient: their right on the left
        "posterior": ([0, 1, 0], [1, 0, 0], [0, 0, 1]),
        "superior": ([0, 0, -1], [1, 0, 0], [0, 1, 0]),    # from above, anterior up
        "inferior": ([0, 0, 1], [-1, 0, 0], [0, 1, 0]),
    }
    for view, (forward, right, up) in expected.items():
        frame = Camera(orientation=anatomical_orientation(view, np.eye(3))).frame(BOX, (64, 64))
        np.testing.assert_allclose(frame.forward, forward, atol=1e-12, err_msg=view)
        np.testing.assert_allclose(frame.view[0, :3], right, atol=1e-12, err_msg=view)
        np.testing.assert_allclose(frame.view[1, :3], up, atol=1e-12, err_msg=view)
        np.testing.assert_allclose(frame.eye + frame.forward * np.linalg.norm(frame.eye - BOX / 2), BOX / 2,
                                   atol=1e-9)                       # aimed at the box centre
    # a box turned in the world: the camera turns with it (box axis x runs along world +Y here)
    turned = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    toward, up = anatomical_orientation("left", turned)
    np.testing.assert_allclose(turned @ toward, [-1, 0, 0], atol=1e-12)   # from the world's -X
    np.testing.assert_allclose(turned @ up, [0, 0, 1], atol=1e-12)
    with pytest.raises(InvalidInputError, match="expected one of anterior"):
        anatomical_orientation("sideways", np.eye(3))
    with pytest.raises(InvalidInputError, match="perpendicular unit vectors"):
        Camera(orientation=((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)))

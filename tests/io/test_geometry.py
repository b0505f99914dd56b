"""The world frame's maths (haarvol.volume.geometry) against brute force and nibabel."""

from __future__ import annotations

import itertools
import json

import nibabel
import numpy as np
import pytest
from nibabel.orientations import aff2axcodes

from haarvol.errors import FormatError, InvalidInputError
from haarvol.volume.geometry import Geometry, NiftiFrame, affine_qform, geometry_of, qform_affine, shortest
from haarvol.volume.source import ArraySource

RNG = np.random.default_rng(15)


def random_affine(rng: np.random.Generator = RNG) -> np.ndarray:
    affine = np.eye(4)
    affine[:3, :3] = rng.normal(size=(3, 3))
    affine[:3, 3] = rng.normal(size=3) * 50
    return affine


def signed_permutations() -> list[np.ndarray]:
    """Every axis-aligned 3x3 direction matrix: 6 permutations x 8 sign choices."""
    found = []
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            matrix = np.zeros((3, 3))
            for column, (row, sign) in enumerate(zip(order, signs)):
                matrix[row, column] = sign
            found.append(matrix)
    return found


def test_from_spacing_is_the_implicit_frame_of_old() -> None:
    g = Geometry.from_spacing((3.0, 2.0, 0.5))
    assert g.frame == "unknown" and g.source_frame == "none"
    # (X, Y, Z) = (x dx, y dy, z dz) for index (z, y, x)
    np.testing.assert_array_equal(g.matrix @ [4, 5, 6, 1], [6 * 0.5, 5 * 2.0, 4 * 3.0, 1])
    assert g.spacing == (3.0, 2.0, 0.5)
    assert g.origin == (0.0, 0.0, 0.0)
    assert not g.oblique and g.right_handed
    assert g.axis_codes() == "RAS"
    np.testing.assert_array_equal(g.nifti_affine(), np.diag([0.5, 2.0, 3.0, 1.0]))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_level_centres_are_the_means_of_the_voxels_they_cover(k: int) -> None:
    g = Geometry.from_nifti_affine(random_affine(), "RAS", "test")
    level = g.level(k)
    size = 2**k
    for index in [(0, 0, 0), (1, 2, 3), (5, 0, 7)]:
        covered = [[size * i + d for i, d in zip(index, offset)] + [1]
                   for offset in itertools.product(range(size), repeat=3)]
        brute = np.mean([g.matrix @ v for v in covered], axis=0)
        np.testing.assert_allclose(level.matrix @ [*index, 1], brute, rtol=0, atol=1e-9)
    assert level.spacing == pytest.approx(tuple(s * size for s in g.spacing))
    assert (level.frame, level.source_frame) == (g.frame, g.source_frame)


def test_level_zero_and_an_empty_shift_are_the_geometry_itself() -> None:
    g = Geometry.from_nifti_affine(random_affine(), "RAS", "test")
    assert g.level(0) is g
    assert g.translated((0, 0, 0)) is g
    with pytest.raises(InvalidInputError, match=r"level -1: expected an integer >= 0"):
        g.level(-1)
    with pytest.raises(InvalidInputError, match=r"region start"):
        g.translated((1, 2))


def test_a_region_starts_at_its_first_voxel() -> None:
    g = Geometry.from_nifti_affine(random_affine(), "RAS", "test")
    shifted = g.translated((2, 3, 4))
    np.testing.assert_allclose(shifted.matrix @ [1, 1, 1, 1], g.matrix @ [3, 4, 5, 1], atol=1e-12)


@pytest.mark.parametrize("trial", range(40))
def test_axis_codes_are_nibabels_for_random_affines(trial: int) -> None:
    affine = random_affine(np.random.default_rng(trial))
    g = Geometry.from_nifti_affine(affine, "RAS", "test")
    assert g.axis_codes() == "".join(aff2axcodes(affine))


@pytest.mark.parametrize("directions", signed_permutations(), ids=lambda m: "".join(aff2axcodes(
    np.block([[m, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))))
def test_axis_codes_of_every_axis_aligned_orientation(directions: np.ndarray) -> None:
    affine = np.eye(4)
    affine[:3, :3] = directions * [0.5, 2.0, 3.0]
    g = Geometry.from_nifti_affine(affine, "RAS", "test")
    assert g.axis_codes() == "".join(aff2axcodes(affine))
    assert not g.oblique
    assert g.right_handed == (np.linalg.det(directions) > 0)


def test_oblique_beyond_a_millionth_of_the_cosine() -> None:
    def rotated(angle: float) -> Geometry:
        c, s = np.cos(angle), np.sin(angle)
        return Geometry.from_nifti_affine(np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]),
                                          "RAS", "test")

    assert not rotated(1e-4).oblique  # cos = 1 - 5e-9
    assert rotated(2e-3).oblique  # cos = 1 - 2e-6
    assert rotated(0.3).oblique


def test_the_dictionary_round_trips_exactly_through_json() -> None:
    frame = NiftiFrame(1, 2, ((0.1, 0.2, 0.3, 0.4), (0.5, 0.6, 0.7, 0.8), (0.9, 1.0, 1.1, 1.2)),
                       (0.1, 0.2, 0.3), (1.5, 2.5, 3.5), (-1.0, 0.7, 0.8, 0.9))
    g = Geometry.from_nifti_affine(random_affine(), "RAS", "NIfTI sform (code 1, scanner)", nifti=frame)
    back = Geometry.from_dict(json.loads(json.dumps(g.to_dict())))
    assert back == g
    assert back.nifti == frame
    assert Geometry.from_dict(json.loads(json.dumps(Geometry.from_spacing((1, 2, 3)).to_dict()))).nifti is None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"affine": [[1, 0, 0, 0]] * 3}, r"geometry\.affine: expected 4 x 4 numbers"),
        ({"affine": "eye"}, r"geometry\.affine: expected 4 x 4 numbers"),
        ({"affine": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, float("nan"), 0], [0, 0, 0, 1]]},
         r"geometry\.affine: expected finite numbers"),
        ({"affine": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]}, r"last row must be 0 0 0 1"),
        ({"affine": [[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 0, 1]]}, r"is singular"),
        ({"frame": "LPS"}, r"geometry\.frame: expected one of 'RAS', 'unknown', found 'LPS'"),
        ({"frame": None}, r"geometry\.frame: expected one of"),
        ({"source_frame": 3}, r"geometry\.source_frame: expected a string"),
        ({"nifti": {"sform_code": 1}}, r"geometry\.nifti: sform_code and qform_code must be integers"),
        ({"nifti": {"sform_code": 1, "qform_code": 0, "srow": [[0] * 4] * 3, "quatern": [0, 0],
                    "qoffset": [0] * 3, "pixdim": [1] * 4}}, r"geometry\.nifti\.quatern: expected 3 numbers"),
    ],
)
def test_a_malformed_dictionary_names_the_field(change: dict[str, object], message: str) -> None:
    d = {**Geometry.from_spacing((1.0, 1.0, 1.0)).to_dict(), **change}
    with pytest.raises(FormatError, match=message):
        Geometry.from_dict(d)


def test_a_malformed_geometry_is_refused_when_built() -> None:
    with pytest.raises(InvalidInputError, match=r"geometry\.affine: the 3x3 part .* is singular"):
        Geometry(((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                 "RAS", "test")
    with pytest.raises(InvalidInputError, match=r"geometry\.frame"):
        Geometry(Geometry.from_spacing((1, 1, 1)).affine, "LAS", "test")
    with pytest.raises(FormatError, match=r"test affine: expected a 4x4 affine, found shape \(3, 3\)"):
        Geometry.from_nifti_affine(np.eye(3), "RAS", "test", where="test affine")


@pytest.mark.parametrize("trial", range(40))
def test_qforms_are_nibabels_bit_for_bit(trial: int) -> None:
    rng = np.random.default_rng(100 + trial)
    affine = random_affine(rng)
    if trial % 4 == 0:  # axis-aligned ones, flips included
        affine[:3, :3] = signed_permutations()[trial % 48] * rng.uniform(0.2, 3, size=3)
    header = nibabel.Nifti1Header()
    header.set_qform(affine, code=1)
    quatern = [float(header[f"quatern_{q}"]) for q in "bcd"]
    offset = [float(header[f"qoffset_{q}"]) for q in "xyz"]
    pixdim = [float(p) for p in header["pixdim"][:4]]
    ours = qform_affine(quatern, offset, pixdim[0], pixdim[1:])
    assert np.array_equal(ours, header.get_qform())
    # and back: the fields nibabel's set_qform writes, to float32
    again = nibabel.Nifti1Header()
    again.set_qform(ours, code=1)
    b_c_d, qoffset, qfac, zooms = affine_qform(ours)
    assert np.float32(b_c_d).tolist() == [float(again[f"quatern_{q}"]) for q in "bcd"]
    assert np.float32(qoffset).tolist() == [float(again[f"qoffset_{q}"]) for q in "xyz"]
    assert [np.float32(v) for v in (qfac, *zooms)] == list(again["pixdim"][:4])


def test_a_sheared_affine_has_no_qform() -> None:
    sheared = np.eye(4)
    sheared[0, 1] = 0.3
    with pytest.raises(InvalidInputError, match="not orthogonal"):
        affine_qform(sheared)


def test_a_quaternion_longer_than_one_is_a_format_error() -> None:
    with pytest.raises(FormatError, match=r"quatern_b, c, d \(0\.8, 0\.8, 0\.0\)"):
        qform_affine((0.8, 0.8, 0.0), (0, 0, 0), 1.0, (1, 1, 1))


def test_a_source_without_geometry_has_the_unknown_frame_of_its_spacing() -> None:
    source = ArraySource(np.zeros((2, 3, 4), np.uint8), spacing=(2.0, 1.0, 0.5))
    assert geometry_of(source) == Geometry.from_spacing((2.0, 1.0, 0.5))


def test_nifti_precedence_is_sform_then_qform_then_none() -> None:
    srow = ((-2.0, 0.0, 0.0, 10.0), (0.0, 2.0, 0.0, -20.0), (0.0, 0.0, 2.0, 30.0))
    both = NiftiFrame(4, 1, srow, (0.0, 0.0, 1.0), (1.0, 2.0, 3.0), (1.0, 2.0, 2.0, 2.0))
    assert both.geometry().source_frame == "NIfTI sform (code 4, mni)"
    np.testing.assert_array_equal(both.geometry().nifti_affine()[:3], srow)
    qform = NiftiFrame(0, 2, srow, (0.0, 0.0, 1.0), (1.0, 2.0, 3.0), (1.0, 2.0, 2.0, 2.0))
    assert qform.geometry().source_frame == "NIfTI qform (code 2, aligned)"
    np.testing.assert_array_equal(qform.geometry().nifti_affine()[:3, 3], (1.0, 2.0, 3.0))
    assert qform.geometry().axis_codes() == "LPS"  # a 180-degree turn about z
    neither = NiftiFrame(0, 0, srow, (0.0, 0.0, 1.0), (1.0, 2.0, 3.0), (0.0, 0.5, 0.0, 3.0))
    assert neither.geometry().frame == "unknown"
    assert neither.geometry().affine == Geometry.from_spacing((3.0, 1.0, 0.5)).affine  # pixdim 0 reads as 1
    broken = NiftiFrame(1, 1, ((0.0,) * 4,) * 3, (0.0, 0.0, 1.0), (1.0, 2.0, 3.0), (1.0, 2.0, 2.0, 2.0))
    assert broken.geometry().source_frame == "NIfTI qform (code 1, scanner)"  # a singular sform is passed over


def test_shortest_prints_float32_values_as_float32() -> None:
    assert shortest(float(np.float32(1.914))) == "1.914"
    assert shortest(1.914) == "1.914"
    assert shortest(0.1) == "0.1"
    assert shortest(float(np.float32(0.1))) == "0.1"
    assert shortest(1 / 3) == repr(1 / 3)  # not a float32: all its digits
    assert shortest(2.0) == "2.0"

"""The plane target's Jitter setting (real bpy, a process per case): each render sample
read at a random depth within its plane's slab."""

from __future__ import annotations

import numpy as np

import haarvol


def test_jittered_planes_read_their_own_tile_and_differ_only_where_the_planes_do(bpy_case, aniso, tmp_path) -> None:
    flat = tmp_path / "flat.npy"
    np.save(flat, np.full((20, 28, 36), 120, np.int16))     # soft tissue in the CT window, the same in every plane
    haarvol.encode(flat, tmp_path / "flat.zarr", levels=1)
    out = bpy_case("jitter", store=aniso.url, flat=str(tmp_path / "flat.zarr"))
    # without the setting the materials are the plain ones; with it, every page's constants
    # follow its layout (float32 node values: a relative 1e-6)
    assert out["materials"]["False"]["jittered"] == [False]
    assert out["materials"]["True"]["jittered"] == [True]
    assert out["materials"]["True"]["worst_relative"] < 1e-6, out["materials"]
    renders = {key: np.asarray(image) for key, image in out["renders"].items()}
    # a volume that is the same in every plane looks the same jittered: the shifted reads stay
    # in the face's own tile (an unused slot or another page holds zeros) and the blend of
    # equal neighbours is the plane's value; 8-bit PNGs, so one level of rounding at most
    flat_off, flat_on = renders["flat-False"], renders["flat-True"]
    assert flat_off.max() > 0.1
    assert np.abs(flat_on - flat_off).max() <= 1.0 / 255 + 1e-9
    # the phantom's planes differ: jitter moves what the planes show, not where the head is
    off, on = renders["phantom-False"], renders["phantom-True"]
    assert np.abs(on - off).mean() > 1e-3
    lit_off, lit_on = off.max(axis=2) > 0.02, on.max(axis=2) > 0.02
    assert (lit_off != lit_on).mean() < 0.05

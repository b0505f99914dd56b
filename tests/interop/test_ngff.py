"""The OME-Zarr view of a store (haarvol.ngff), read by the real clients: zarr-python (in-process
through ``store.ngff()`` and over loopback HTTP through fsspec), ngff-zarr and ome-zarr-py, each
level compared voxel for voxel with haarvol's own read and with ``haarvol.inverse``; the group's
metadata validated against the OME-NGFF 0.5 JSON schema (bundled by ngff-zarr) and by
ome-zarr-models; the world frame checked against nibabel's affine; the HTTP side (CORS, ranges,
refusals) against a real ``haarvol serve`` on 127.0.0.1."""

from __future__ import annotations

import asyncio
import http.client
import json
import select
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import ngff_zarr
import nibabel as nib
import numpy as np
import pytest
import zarr
from ome_zarr.io import parse_url
from ome_zarr.reader import Reader
from ome_zarr_models.v05.image import Image

import haarvol
from haarvol.ngff.view import NgffView
from haarvol.store.serve import serve_in_thread


def _smooth(shape: tuple[int, ...], low: float, high: float, dtype: str, seed: int) -> np.ndarray:
    """A volume of ``dtype`` between ``low`` and ``high``: a gradient, a bright ball and noise."""
    rng = np.random.default_rng(seed)
    axes = np.meshgrid(*(np.linspace(0.0, 1.0, n) for n in shape[:3]), indexing="ij")
    ball = sum((a - 0.4) ** 2 for a in axes) < 0.1
    field = 0.5 * axes[0] + 0.3 * axes[2] + 0.4 * ball
    if len(shape) == 4:
        field = field[..., None] * np.linspace(0.6, 1.0, shape[3])
    field = field + 0.05 * rng.random(shape)
    return (low + (high - low) * field / field.max()).astype(dtype)


def _nifti(folder: Path, name: str, data_xyz: np.ndarray, affine: np.ndarray) -> Path:
    image = nib.Nifti1Image(data_xyz, affine)
    image.set_sform(affine, code=1)
    image.set_qform(affine, code=1)
    path = folder / f"{name}.nii"
    nib.save(image, str(path))
    return path


def _oriented_affine() -> np.ndarray:
    """Anisotropic (0.7 x 1.1 x 2.5 mm), i running right to left, k inferior, origin off zero."""
    return np.array([[-0.7, 0.0, 0.0, 40.0], [0.0, 1.1, 0.0, -12.5], [0.0, 0.0, -2.5, 30.0], [0, 0, 0, 1.0]])


def _oblique_affine() -> np.ndarray:
    a = np.radians(20.0)
    out = _oriented_affine()
    about_x = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    out[:3, :3] = about_x @ np.diag([0.9, 1.1, 1.3])
    return out


@pytest.fixture(scope="module")
def stores(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, np.ndarray, np.ndarray | None]]:
    """name -> (store, the source's (z, y, x[, c]) voxels, the NIfTI affine or None)."""
    folder = tmp_path_factory.mktemp("ngff")
    out: dict[str, tuple[Path, np.ndarray, np.ndarray | None]] = {}
    odd = _smooth((67, 45, 70), 0, 4000, "uint16", 1)  # no axis a multiple of 64: edge chunks everywhere
    channels = _smooth((21, 34, 19, 3), -900, 1500, "int16", 2)
    oriented = _smooth((22, 26, 30), -200, 1800, "int16", 3)  # (z, y, x) = NIfTI (k, j, i) reversed
    average = _smooth((19, 20, 33), 0, 255, "uint8", 4)
    for name, data in (("odd", odd), ("channels", channels), ("average", average)):
        np.save(folder / f"{name}.npy", data)
    haarvol.encode(folder / "odd.npy", folder / "odd.zarr", levels=3, chunk=32)
    haarvol.encode(folder / "channels.npy", folder / "channels.zarr", levels=2, chunk=16)
    haarvol.encode(folder / "average.npy", folder / "average.zarr", levels=2, mode="average")
    out.update(odd=(folder / "odd.zarr", odd, None), channels=(folder / "channels.zarr", channels, None),
               average=(folder / "average.zarr", average, None))
    for name, affine in (("oriented", _oriented_affine()), ("oblique", _oblique_affine())):
        path = _nifti(folder, name, np.ascontiguousarray(oriented.transpose(2, 1, 0)), affine)
        haarvol.encode(path, folder / f"{name}.zarr", levels=2, chunk=16)
        out[name] = (folder / f"{name}.zarr", oriented, nib.load(str(path)).affine)
    return out


def _view_order(data: np.ndarray) -> np.ndarray:
    """haarvol's (z, y, x, c) as the view's (c, z, y, x)."""
    return np.moveaxis(data, -1, 0) if data.ndim == 4 else data


def _expected_levels(url: Path, data: np.ndarray) -> list[np.ndarray]:
    """Every level as haarvol reads it, checked against haarvol.inverse of the source's forward."""
    store = haarvol.open(str(url))
    mode = store.meta.mode
    decomposition = haarvol.forward(data, store.levels, mode=mode, channel_axis=-1 if data.ndim == 4 else None)
    levels = []
    for k in range(store.levels + 1):
        read = store.read(k)
        inverse = haarvol.inverse(decomposition, level=k)
        if mode == "lossless":
            assert np.array_equal(read, inverse), (url.name, k)
        else:  # average mode: float64 means, the same sums in another order
            np.testing.assert_allclose(read, inverse, rtol=1e-12, atol=1e-9)
        levels.append(_view_order(read))
    return levels


def _assert_levels(name: str, got: list[Any], expected: list[np.ndarray]) -> None:
    assert len(got) == len(expected), (name, len(got), len(expected))
    for k, (array, want) in enumerate(zip(got, expected)):
        values = np.asarray(array)
        assert values.shape == want.shape and values.dtype == want.dtype, (name, k, values.shape, values.dtype)
        assert np.array_equal(values, want), (name, k)


# --- in-process ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["odd", "channels", "oriented", "oblique", "average"])
def test_zarr_python_reads_every_level_in_process(stores, name) -> None:
    url, data, _ = stores[name]
    expected = _expected_levels(url, data)
    store = haarvol.open(str(url))
    group = zarr.open_group(store.ngff(chunk=16), mode="r")
    assert sorted(group.array_keys(), key=int) == [str(k) for k in range(store.levels + 1)]  # list_dir
    _assert_levels(name, [group[str(k)][...] for k in range(store.levels + 1)], expected)
    # a region across chunk edges, read alone
    want = expected[0][..., 5:40, 3:19, 10:30]
    assert np.array_equal(group["0"][..., 5:40, 3:19, 10:30], want)
    ms = ngff_zarr.from_ngff_zarr(store.ngff())
    _assert_levels(f"{name} ngff-zarr", [image.data for image in ms.images], expected)


def test_the_view_is_read_only(stores) -> None:
    view = haarvol.open(str(stores["odd"][0])).ngff()
    assert view.read_only and not view.supports_writes
    buffer = zarr.core.buffer.default_buffer_prototype().buffer.from_bytes(b"{}")
    with pytest.raises(ValueError):
        asyncio.run(view.set("zarr.json", buffer))
    with pytest.raises(ValueError):
        view.with_read_only(False)


# --- metadata -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["odd", "channels", "oriented", "oblique", "average"])
def test_the_metadata_validates_against_the_ome_ngff_schema(stores, name) -> None:
    url = stores[name][0]
    store = haarvol.open(str(url))
    group = zarr.open_group(store.ngff(), mode="r")
    attributes = dict(group.attrs)
    ngff_zarr.validate(attributes, version="0.5", model="image", strict=True)
    Image.from_zarr(group)  # the pydantic models: arrays' dimension names and axes agree too
    ome = attributes["ome"]
    assert ome["version"] == "0.5"
    (multiscale,) = ome["multiscales"]
    names = [axis["name"] for axis in multiscale["axes"]]
    assert names == (["c", "z", "y", "x"] if store.channels > 1 else ["z", "y", "x"])
    assert [d["path"] for d in multiscale["datasets"]] == [str(k) for k in range(store.levels + 1)]
    for k in range(store.levels + 1):
        assert group[str(k)].metadata.dimension_names == tuple(names)
        codecs = [c.to_dict()["name"] for c in group[str(k)].metadata.codecs]
        assert codecs == ["bytes", "blosc"], codecs  # what Neuroglancer's zarr3 driver decodes


def test_the_scale_and_translation_are_the_world_frame(stores) -> None:
    """Each level's coordinate of an index, scale * i + translation, is the world position of that
    level voxel's centre (the mean of the full-resolution centres it covers, from nibabel's affine)
    along the world axis the index axis runs along, signed in the index's direction."""
    url, data, affine = stores["oriented"]
    store = haarvol.open(str(url))
    ome = dict(zarr.open_group(store.ngff(), mode="r").attrs)["ome"]
    (multiscale,) = ome["multiscales"]
    assert all(axis["unit"] == "millimeter" for axis in multiscale["axes"])
    for k, dataset in enumerate(multiscale["datasets"]):
        transforms = {t["type"]: t[t["type"]] for t in dataset["coordinateTransformations"]}
        shape = store.level_shape(k)
        for axis, column in zip(range(3), (2, 1, 0)):  # index axes z, y, x are NIfTI's k, j, i
            direction = affine[:3, column]
            world = int(np.argmax(np.abs(direction)))
            sign = np.sign(direction[world])
            for i in (0, shape[axis] - 1):
                index = np.zeros(3)
                index[column] = 2**k * i + (2**k - 1) / 2
                centre = affine @ np.array([*index, 1.0])
                assert transforms["scale"][axis] * i + transforms["translation"][axis] == pytest.approx(
                    sign * centre[world], abs=1e-4), (k, axis, i)


def test_an_oblique_frame_gives_its_spacing_and_its_full_affine(stores) -> None:
    url, _, affine = stores["oblique"]
    ome = dict(zarr.open_group(haarvol.open(str(url)).ngff(), mode="r").attrs)["ome"]
    (multiscale,) = ome["multiscales"]
    for k, dataset in enumerate(multiscale["datasets"]):
        kinds = [t["type"] for t in dataset["coordinateTransformations"]]
        assert kinds == ["scale"]  # NGFF 0.5 has no rotation: the translation alone would mislead
        spacing = np.linalg.norm(affine[:3, :3], axis=0)[::-1] * 2**k  # (dz, dy, dx)
        assert np.allclose(dataset["coordinateTransformations"][0]["scale"], spacing, atol=1e-5)
    assert multiscale["metadata"]["oblique"] is True
    assert np.allclose(np.array(multiscale["metadata"]["affine"])[:3, ::-1][:, 1:], affine[:3, :3], atol=1e-5)


def test_the_unknown_frame_has_the_spacing_and_no_unit(stores) -> None:
    url = stores["odd"][0]
    ome = dict(zarr.open_group(haarvol.open(str(url)).ngff(), mode="r").attrs)["ome"]
    (multiscale,) = ome["multiscales"]
    assert all("unit" not in axis for axis in multiscale["axes"])
    for k, dataset in enumerate(multiscale["datasets"]):
        scale, translation = (t[t["type"]] for t in dataset["coordinateTransformations"])
        assert scale == [2.0**k] * 3 and translation == [(2**k - 1) / 2] * 3


def test_the_omero_window_is_the_auto_window_of_the_values(stores) -> None:
    """The auto preset's window: unknown modality, [p1, p99.5] (numpy's "lower" percentiles of every
    value); values that look like Hounsfield units (guessed CT), the CT window -1000..2000 HU; the
    slider's range covers the values and the window."""
    for name, modality in (("odd", "unknown"), ("channels", "CT")):
        url, data, _ = stores[name]
        store = haarvol.open(str(url))
        assert store.meta.modality is not None and store.meta.modality.name == modality
        ome = dict(zarr.open_group(store.ngff(), mode="r").attrs)["ome"]
        channels = ome["omero"]["channels"]
        assert len(channels) == (data.shape[3] if data.ndim == 4 else 1)
        if modality == "CT":
            start, end = -1000.0, 2000.0
        else:
            start, end = (float(np.percentile(data, q, method="lower")) for q in (1.0, 99.5))
        for channel in channels:
            window = channel["window"]
            assert (window["start"], window["end"]) == (start, end), name
            assert (window["min"], window["max"]) == (min(start, float(data.min())), max(end, float(data.max())))


# --- chunks and the cache -----------------------------------------------------------------------

def test_a_chunk_reads_only_the_store_chunks_it_needs(stores) -> None:
    url = stores["odd"][0]
    whole = haarvol.open(str(url))
    whole.read(0)
    store = haarvol.open(str(url))
    view = NgffView(store, chunk=16)
    view.get("0/c/0/0/0")
    # the corner's 16^3 voxels lie in the first store chunk (32^3 at level 1) of every array
    keys = store.reader.stats.keys
    assert keys and all(key.endswith("/c/0/0/0") for key in keys), keys
    assert len(keys) == 1 + 3 * 7 and store.reader.stats.chunks_read < whole.reader.stats.chunks_read


def test_the_cache_is_bounded_and_computes_a_chunk_once(stores) -> None:
    store = haarvol.open(str(stores["odd"][0]))
    one = len(NgffView(store, chunk=16).get("0/c/1/1/1") or b"")
    view = NgffView(store, chunk=16, cache_bytes=3 * one)
    with ThreadPoolExecutor(8) as pool:  # eight requests of one chunk at once
        bodies = list(pool.map(lambda _: view.get("0/c/1/1/1"), range(8)))
    assert len(set(bodies)) == 1 and view.cache.misses == 1 and view.cache.hits == 7
    read = store.reader.stats.chunks_read
    assert view.get("0/c/1/1/1") == bodies[0] and store.reader.stats.chunks_read == read  # from the cache
    keys = [key for key in view.keys() if key.startswith("0/c/")]
    for key in keys:
        assert view.get(key)
    assert len(keys) == 5 * 3 * 5 and 0 < view.cache.size <= view.cache.capacity


def test_keys_outside_the_view_are_absent(stores) -> None:
    view = NgffView(haarvol.open(str(stores["odd"][0])), chunk=16)
    for key in ("0/c/5/0/0", "0/c/0/0", "0/c/0/0/0/0", "0/c/01/0/0", "0/c/-1/0/0", "4/zarr.json", "4/c/0/0/0",
                "0/c/0/0/x", "approx/zarr.json", "", "0", "0/c", "zarr.json/x"):
        assert view.get(key) is None and not view.exists(key), key
    assert view.exists("0/c/4/2/4") and view.exists("3/zarr.json")


# --- over HTTP ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def served(stores):
    """name -> the base URL of a ``haarvol serve`` of that store (127.0.0.1, stopped after the module)."""
    servers, urls = [], {}
    try:
        for name in ("odd", "channels", "oriented"):
            server, url = serve_in_thread(stores[name][0])
            servers.append(server)
            urls[name] = url
        yield urls
    finally:
        for server in servers:
            server.shutdown()
            server.server_close()


@pytest.mark.parametrize("name", ["odd", "channels", "oriented"])
def test_real_clients_read_every_level_over_http(stores, served, name) -> None:
    url, data, _ = stores[name]
    expected = _expected_levels(url, data)
    levels = len(expected)
    group = zarr.open_group(f"{served[name]}/ngff/", mode="r")  # fsspec's HTTP filesystem
    _assert_levels(f"{name} zarr-python", [group[str(k)][...] for k in range(levels)], expected)
    ngff_zarr.validate(dict(group.attrs), version="0.5", model="image", strict=True)
    ms = ngff_zarr.from_ngff_zarr(f"{served[name]}/ngff/")
    _assert_levels(f"{name} ngff-zarr", [image.data for image in ms.images], expected)
    assert [tuple(image.dims) for image in ms.images] == [(("c",) if data.ndim == 4 else ()) + ("z", "y", "x")] * levels
    nodes = list(Reader(parse_url(f"{served[name]}/ngff/"))())
    _assert_levels(f"{name} ome-zarr-py", list(nodes[0].data), expected)


def _get(base: str, target: str, headers: dict[str, str] | None = None, method: str = "GET"
         ) -> tuple[int, dict[str, str], bytes]:
    host, port = base.removeprefix("http://").rsplit(":", 1)
    connection = http.client.HTTPConnection(host, int(port), timeout=30)
    try:
        connection.request(method, target, headers=headers or {})
        response = connection.getresponse()
        return response.status, {k.lower(): v for k, v in response.getheaders()}, response.read()
    finally:
        connection.close()


def test_every_answer_allows_other_origins(served) -> None:
    base = served["odd"]
    for target in ("/zarr.json", "/ngff/zarr.json", "/ngff/0/c/0/0/0", "/ngff/9/zarr.json", "/missing"):
        status, headers, _ = _get(base, target, {"Origin": "http://127.0.0.1:9"})
        assert status in (200, 404) and headers.get("access-control-allow-origin") == "*", (target, status)
    preflight = {"Origin": "http://127.0.0.1:9", "Access-Control-Request-Method": "GET",
                 "Access-Control-Request-Headers": "range"}
    status, headers, body = _get(base, "/ngff/0/c/0/0/0", preflight, "OPTIONS")
    assert status == 204 and body == b"" and headers["access-control-allow-origin"] == "*"
    assert "GET" in headers["access-control-allow-methods"] and "Range" in headers["access-control-allow-headers"]
    for headers_sent in ({**preflight, "Access-Control-Request-Method": "PUT"}, {}):  # a write, a plain OPTIONS
        assert _get(base, "/ngff/zarr.json", headers_sent, "OPTIONS")[0] == 405


def test_the_view_answers_ranges_head_and_refusals(stores, served) -> None:
    base = served["odd"]
    status, headers, whole = _get(base, "/ngff/0/c/1/0/1")
    assert status == 200 and headers["content-type"] == "application/octet-stream"
    assert whole == NgffView(haarvol.open(str(stores["odd"][0]))).get("0/c/1/0/1")
    status, headers, part = _get(base, "/ngff/0/c/1/0/1", {"Range": "bytes=3-20"})
    assert status == 206 and part == whole[3:21] and headers["content-range"] == f"bytes 3-20/{len(whole)}"
    status, headers, body = _get(base, "/ngff/0/zarr.json", method="HEAD")
    assert status == 200 and body == b"" and headers["content-type"] == "application/json"
    assert int(headers["content-length"]) == len(_get(base, "/ngff/0/zarr.json")[2])
    for target in ("/ngff/", "/ngff", "/ngff/0/c/2/0/0", "/ngff/0/c/0/0", "/ngff/approx/zarr.json",
                   "/ngff/../zarr.json"):
        assert _get(base, target)[0] == 404, target
    assert _get(base, "/ngff/zarr.json", method="PUT")[0] == 405
    # the store's own files are served as before, and keep their ranges
    status, _, raw = _get(base, "/zarr.json")
    assert status == 200 and raw == (stores["odd"][0] / "zarr.json").read_bytes()


def test_a_damaged_store_answers_500_until_it_is_repaired(stores, tmp_path) -> None:
    broken = tmp_path / "broken.zarr"
    shutil.copytree(stores["odd"][0], broken)
    original = (broken / "zarr.json").read_bytes()
    root = json.loads(original)
    root["attributes"]["haarvol"]["levels"] = 2  # fails the root checksum (and the chunk shapes)
    (broken / "zarr.json").write_text(json.dumps(root))
    server, base = serve_in_thread(broken)
    try:
        status, _, body = _get(base, "/ngff/zarr.json")
        assert status == 500 and str(tmp_path).encode() not in body  # the server's paths stay its own
        assert _get(base, "/zarr.json")[0] == 200
        (broken / "zarr.json").write_bytes(original)  # repaired in place: the next request opens it afresh
        status, _, body = _get(base, "/ngff/zarr.json")
        assert status == 200 and json.loads(body)["attributes"]["ome"]["version"] == "0.5"
    finally:
        server.shutdown()
        server.server_close()


def test_haarvol_serve_serves_the_view(stores) -> None:
    store = stores["channels"][0]
    process = subprocess.Popen([sys.executable, "-m", "haarvol.cli", "serve", str(store), "--port", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert select.select([process.stdout], [], [], 30)[0], "haarvol serve printed nothing in 30 s"
        line = process.stdout.readline()
        base = line.split(" at ", 1)[1].split()[0].rstrip("/")
        status, _, body = _get(base, "/ngff/zarr.json")
        assert status == 200
        assert json.loads(body)["attributes"]["ome"]["multiscales"][0]["axes"][0] == {"name": "c", "type": "channel"}
    finally:
        process.kill()
        process.communicate(timeout=10)

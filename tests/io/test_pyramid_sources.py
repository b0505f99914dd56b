"""The world's pyramids as sources: OME-Zarr (0.4 on Zarr v2, 0.5 on Zarr v3) and Neuroglancer
precomputed, each written by its own reference writer (ngff-zarr, ome-zarr-py, CloudVolume),
read back voxel for voxel (level 0, the finest), with their scale and translation as the
world frame, from a folder and over HTTP (a plain static server on 127.0.0.1), and encoded
into stores whose level 0 is the source, bit for bit."""

from __future__ import annotations

import functools
import gzip
import http.server
import json
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cloudvolume
import numpy as np
import ome_zarr.format
import ome_zarr.writer
import pytest
import zarr

import haarvol
from haarvol.cli import main
from haarvol.errors import FormatError, NetworkError
from haarvol.io import open_source, open_volume
from haarvol.io.sources import ome_zarr as ome_reader
from haarvol.io.sources import precomputed as precomputed_reader
from haarvol.io.sources.formats import find_format
from haarvol.store.bytes import is_store
from haarvol.volume.geometry import geometry_of

from .pyramids import cloud_volume, ngff

ODD = (5, 9, 17)  # (z, y, x): three odd lengths, none a multiple of a chunk edge


def random_volume(shape: tuple[int, ...], dtype: str, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kind = np.dtype(dtype)
    if kind.kind == "f":
        return rng.standard_normal(shape).astype(kind)
    info = np.iinfo(kind)
    return rng.integers(info.min, info.max, shape, endpoint=True, dtype=kind)


def ome_zarr_py(path: Path, data: np.ndarray, axes: str, version: str, **options: Any) -> Path:
    """``data`` in ``axes`` order written by ome-zarr-py's ``write_image`` (0.4: Zarr v2)."""
    fmt = ome_zarr.format.FormatV04() if version == "0.4" else ome_zarr.format.FormatV05()
    group = zarr.open_group(path, mode="w", zarr_format=2 if version == "0.4" else 3)
    ome_zarr.writer.write_image(data, group, axes=axes, fmt=fmt, scale_factors=[2], **options)
    return path


def read_all(source: str | Path) -> np.ndarray:
    proxy = open_volume(source)
    try:
        return np.asarray(proxy)
    finally:
        proxy.source.close()


def rewrite_json(path: Path, change: Any) -> None:
    document = json.loads(path.read_text())
    change(document)
    path.write_text(json.dumps(document))


# --- OME-Zarr ----------------------------------------------------------------------------

@pytest.mark.parametrize("version", ["0.4", "0.5"])
@pytest.mark.parametrize("dtype", ["u1", "u2", "f4"])
def test_ngff_zarr_level_0_reads_bit_for_bit(tmp_path: Path, version: str, dtype: str) -> None:
    data = random_volume(ODD, dtype)
    path = ngff(tmp_path / "image.ome.zarr", data, version, chunks=(2, 4, 5), levels=3)
    assert find_format(path).name == "ome-zarr"
    got = read_all(path)
    assert got.dtype == data.dtype
    np.testing.assert_array_equal(got, data, strict=True)
    proxy = open_volume(path)
    np.testing.assert_array_equal(proxy[1:4, ::2, 16], data[1:4, ::2, 16], strict=True)  # a lazy box
    proxy.source.close()


@pytest.mark.parametrize("version", ["0.4", "0.5"])
def test_ome_zarr_py_tczyx_of_one_time_point_and_channels(tmp_path: Path, version: str) -> None:
    data = random_volume((1, 2) + ODD, "u2", seed=3)
    path = ome_zarr_py(tmp_path / "tczyx.zarr", data, "tczyx", version, storage_options={"chunks": (1, 1, 3, 4, 5)})
    source = open_source(path)
    assert (source.shape, source.channels, source.format) == (ODD + (2,), 2, "ome-zarr")
    np.testing.assert_array_equal(source.read_box((0, 0, 0), ODD), np.moveaxis(data[0], 0, -1), strict=True)
    source.close()


def test_a_single_channel_axis_is_squeezed(tmp_path: Path) -> None:
    data = random_volume((1,) + ODD, "i2", seed=4)
    path = ome_zarr_py(tmp_path / "czyx.zarr", data, "czyx", "0.5")
    source = open_source(path)
    assert (source.shape, source.channels) == (ODD, 1)
    np.testing.assert_array_equal(source.read_box((1, 2, 3), (4, 8, 16)), data[0, 1:4, 2:8, 3:16], strict=True)
    source.close()


@pytest.mark.parametrize("version", ["0.4", "0.5"])
def test_scale_and_translation_are_the_world_frame_in_mm(tmp_path: Path, version: str) -> None:
    data = random_volume(ODD, "u1")
    path = ngff(tmp_path / "image.ome.zarr", data, version, scale={"z": 2.5, "y": 0.75, "x": 0.5},
                translation={"z": 10.0, "y": -4.0, "x": 7.0},
                units={"z": "micrometer", "y": "nanometer", "x": "millimeter"})
    source = open_source(path)
    geometry = geometry_of(source)
    assert source.spacing == (2.5e-3, 0.75e-6, 0.5)
    assert geometry.origin == (7.0, -4.0e-6, 10.0e-3)  # (X, Y, Z) of voxel 0's centre: x, y, z
    assert geometry.frame == "unknown" and f"OME-Zarr {version}" in geometry.source_frame
    assert geometry.affine[0][2] == 0.5 and geometry.affine[2][0] == 2.5e-3  # x -> X, z -> Z
    source.close()


def test_the_multiscale_transform_follows_the_dataset_transform(tmp_path: Path) -> None:
    path = ngff(tmp_path / "image.ome.zarr", random_volume(ODD, "u1"), "0.4", scale={"z": 2.0, "y": 3.0, "x": 4.0},
                translation={"z": 1.0, "y": 1.0, "x": 1.0}, units={a: "micrometer" for a in "zyx"})
    group = zarr.open_group(path, mode="r+")
    multiscales = group.attrs["multiscales"]
    multiscales[0]["coordinateTransformations"] = [{"type": "scale", "scale": [10.0, 100.0, 1000.0]},
                                                   {"type": "translation", "translation": [5.0, 6.0, 7.0]}]
    group.attrs["multiscales"] = multiscales
    (path / ".zmetadata").unlink()  # consolidated metadata would hide the change
    source = open_source(path)
    assert source.spacing == pytest.approx((20e-3, 300e-3, 4000e-3), rel=1e-15)
    # world = outer scale * (scale * i + translation) + outer translation, in micrometres
    assert geometry_of(source).origin == pytest.approx(((1000 + 7) * 1e-3, (100 + 6) * 1e-3, (10 + 5) * 1e-3),
                                                       rel=1e-15)
    source.close()


def test_an_axis_without_a_unit_is_taken_as_mm(tmp_path: Path) -> None:
    path = ngff(tmp_path / "image.ome.zarr", random_volume(ODD, "u1"), "0.5", scale={"z": 2.0, "y": 3.0, "x": 4.0})
    source = open_source(path)
    assert source.spacing == (2.0, 3.0, 4.0)
    assert "no unit (taken as mm)" in geometry_of(source).source_frame
    source.close()


def test_more_than_one_time_point_is_refused_naming_the_axis(tmp_path: Path) -> None:
    path = ome_zarr_py(tmp_path / "tzyx.zarr", random_volume((2,) + ODD, "u1"), "tzyx", "0.5")
    with pytest.raises(FormatError, match=r"axis 't' \(time\) holds 2 time points"):
        open_source(path)


def test_a_2d_image_is_refused(tmp_path: Path) -> None:
    path = ome_zarr_py(tmp_path / "yx.zarr", random_volume((16, 16), "u1"), "yx", "0.4")
    with pytest.raises(FormatError, match=r"a 2-D image \(no space axis z\); haarvol reads 3-D volumes"):
        open_source(path)


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_a_group_that_is_no_multiscale_image_is_refused(tmp_path: Path, zarr_format: int) -> None:
    group = zarr.open_group(tmp_path / "plain.zarr", mode="w", zarr_format=zarr_format)
    group.attrs["ome"] = {"version": "0.5"}  # an OME group of no image (a plate, labels...)
    group.create_array("0", shape=ODD, dtype="u1")
    with pytest.raises(FormatError, match=r"plain.zarr: not an OME-Zarr multiscale image: .*multiscales missing"):
        open_source(tmp_path / "plain.zarr")


@pytest.mark.parametrize("version", ["0.4", "0.5"])
def test_a_missing_dataset_is_refused_naming_its_path(tmp_path: Path, version: str) -> None:
    path = ngff(tmp_path / "image.ome.zarr", random_volume(ODD, "u1"), version)
    meta = path / (".zattrs" if version == "0.4" else "zarr.json")

    def rename(document: dict[str, Any]) -> None:
        multiscale = (document if version == "0.4" else document["attributes"]["ome"])["multiscales"][0]
        multiscale["datasets"][0]["path"] = "gone/image"

    rewrite_json(meta, rename)
    with pytest.raises(FormatError, match=r"datasets\[0\].path 'gone/image': no such array"):
        open_source(path)
    rewrite_json(meta, lambda d: (d if version == "0.4" else d["attributes"]["ome"])["multiscales"][0].update(
        datasets=[]))
    with pytest.raises(FormatError, match=r"datasets: expected a non-empty list"):
        open_source(path)


def test_malformed_transforms_and_units_are_refused_naming_the_field(tmp_path: Path) -> None:
    path = ngff(tmp_path / "image.ome.zarr", random_volume(ODD, "u1"), "0.4", units={a: "micrometer" for a in "zyx"})
    (path / ".zmetadata").unlink()
    original = (path / ".zattrs").read_text()

    def edit(change: Any) -> None:
        (path / ".zattrs").write_text(original)
        rewrite_json(path / ".zattrs", lambda d: change(d["multiscales"][0]))

    edit(lambda m: m["axes"][2].update(unit="pixel"))
    with pytest.raises(FormatError, match=r"axis 'x': unit 'pixel' is not a length"):
        open_source(path)
    edit(lambda m: m["datasets"][0]["coordinateTransformations"][0].update(scale=[1.0, 1.0]))
    with pytest.raises(FormatError, match=r"datasets\[0\].coordinateTransformations\[0\].scale: expected 3 finite"):
        open_source(path)
    edit(lambda m: m["datasets"][0]["coordinateTransformations"].reverse())
    with pytest.raises(FormatError, match=r"expected the types \['scale'\] or \['scale', 'translation'\]"):
        open_source(path)
    edit(lambda m: m["datasets"][0]["coordinateTransformations"][0].update(scale=[1.0, -1.0, 1.0]))
    with pytest.raises(FormatError, match=r"voxel size in mm .*expected three finite numbers > 0"):
        open_source(path)


def test_a_damaged_chunk_is_named(tmp_path: Path) -> None:
    path = ngff(tmp_path / "image.ome.zarr", random_volume(ODD, "f4"), "0.5")
    victim = path / "scale0" / "image" / "c" / "1" / "1" / "2"
    victim.write_bytes(victim.read_bytes()[:5])
    source = open_source(path)
    source.read_box((0, 0, 0), (4, 4, 8))  # the chunks before it read
    with pytest.raises(FormatError, match=r"image.ome.zarr/scale0/image/c/1/1/2: cannot read box"):
        source.read_box((0, 0, 0), ODD)
    source.close()


# --- Neuroglancer precomputed ----------------------------------------------------------------

@pytest.mark.parametrize("compress", [False, "gzip"])
@pytest.mark.parametrize(("dtype", "channels"), [("u1", 1), ("u2", 2), ("f4", 1), ("u8", 3)])
def test_cloud_volume_reads_bit_for_bit(tmp_path: Path, compress: str | bool, dtype: str, channels: int) -> None:
    data = random_volume(ODD + ((channels,) if channels > 1 else ()), dtype)
    path = cloud_volume(tmp_path / "volume", data, compress=compress, voxel_offset=(3, -2, 5), chunk=(5, 3, 2))
    assert find_format(path).name == "precomputed" and find_format(path / "info").name == "precomputed"
    got = read_all(path)
    assert got.dtype == data.dtype
    np.testing.assert_array_equal(got, data, strict=True)
    np.testing.assert_array_equal(read_all(path / "info"), data, strict=True)


def test_the_chunk_byte_layout_is_x_fastest_then_y_z_and_the_channel(tmp_path: Path) -> None:
    """Two chunks written by hand as the precomputed format describes them (Fortran order of
    x, y, z, c), checked against CloudVolume's reading of the same files."""
    xyzc = np.arange(4 * 3 * 2 * 2, dtype="<u2").reshape(4, 3, 2, 2) * 7  # x, y, z, c: all distinct
    (tmp_path / "v" / "s").mkdir(parents=True)
    info = {"type": "image", "data_type": "uint16", "num_channels": 2, "scales": [
        {"key": "s", "size": [4, 3, 2], "resolution": [1, 1, 1], "voxel_offset": [0, 0, 10],
         "chunk_sizes": [[2, 3, 2]], "encoding": "raw"}]}
    (tmp_path / "v" / "info").write_text(json.dumps(info))
    (tmp_path / "v" / "s" / "0-2_0-3_10-12").write_bytes(xyzc[:2].tobytes(order="F"))
    (tmp_path / "v" / "s" / "2-4_0-3_10-12.gz").write_bytes(gzip.compress(xyzc[2:].tobytes(order="F")))
    got = read_all(tmp_path / "v")
    assert got.shape == (2, 3, 4, 2)
    np.testing.assert_array_equal(got, xyzc.transpose(2, 1, 0, 3), strict=True)
    assert got[1, 2, 3, 1] == xyzc[3, 2, 1, 1]
    reference = np.asarray(cloudvolume.CloudVolume((tmp_path / "v").as_uri(), progress=False)[:, :, :])
    np.testing.assert_array_equal(got, reference.transpose(2, 1, 0, 3), strict=True)
    # gzipped under the chunk's own name (as a server may send it): told apart from raw bytes by its size
    (tmp_path / "v" / "s" / "2-4_0-3_10-12.gz").rename(tmp_path / "v" / "s" / "2-4_0-3_10-12")
    np.testing.assert_array_equal(read_all(tmp_path / "v"), got, strict=True)


def test_resolution_and_voxel_offset_are_the_world_frame_in_mm(tmp_path: Path) -> None:
    path = cloud_volume(tmp_path / "volume", random_volume(ODD, "u1"), compress=False,
                        resolution=(4.0, 8.0, 40.0), voxel_offset=(100, 200, -3))
    source = open_source(path)
    geometry = geometry_of(source)
    assert source.spacing == (40e-6, 8e-6, 4e-6)
    # voxel i spans voxel_offset + i .. + 1 in neuroglancer: its centre is half a voxel further
    assert geometry.origin == pytest.approx((100.5 * 4e-6, 200.5 * 8e-6, -2.5 * 40e-6), rel=1e-15)
    assert geometry.frame == "unknown" and "precomputed" in geometry.source_frame
    source.close()


def test_the_finest_scale_is_read_whatever_the_order(tmp_path: Path) -> None:
    data = random_volume(ODD, "u2")
    path = cloud_volume(tmp_path / "volume", data, compress="gzip")
    written = cloudvolume.CloudVolume(path.as_uri(), progress=False)
    written.add_scale((2, 2, 2))
    written.commit_info()
    rewrite_json(path / "info", lambda d: d["scales"].reverse())
    assert json.loads((path / "info").read_text())["scales"][0]["resolution"] == [2, 2, 2]
    np.testing.assert_array_equal(read_all(path), data, strict=True)


def test_sharded_other_encodings_and_missing_chunks_are_refused(tmp_path: Path) -> None:
    path = cloud_volume(tmp_path / "volume", random_volume(ODD, "u1"), compress=False)
    original = (path / "info").read_text()
    rewrite_json(path / "info", lambda d: d["scales"][0].update(sharding={"@type": "neuroglancer_uint64_sharded_v1"}))
    with pytest.raises(FormatError, match=r"info: scales\[0\].sharding: sharded scales are not read"):
        open_source(path)
    (path / "info").write_text(original)
    rewrite_json(path / "info", lambda d: d["scales"][0].update(encoding="jpeg"))
    with pytest.raises(FormatError, match=r"scales\[0\].encoding: expected 'raw' .* found 'jpeg'"):
        open_source(path)
    (path / "info").write_text(original)
    rewrite_json(path / "info", lambda d: d.update(data_type="complex64"))
    with pytest.raises(FormatError, match=r"info: data_type: expected one of uint8"):
        open_source(path)
    (path / "info").write_text(original)
    key = json.loads(original)["scales"][0]["key"]
    (path / key / "4-8_4-8_0-4").unlink()
    source = open_source(path)
    with pytest.raises(FormatError, match=r"volume/1_1_1/4-8_4-8_0-4: missing chunk"):
        source.read_box((0, 0, 0), ODD)
    source.close()


def test_a_gzipped_chunk_that_inflates_past_its_voxels_is_refused(tmp_path: Path) -> None:
    path = cloud_volume(tmp_path / "volume", random_volume(ODD, "u1"), compress="gzip")
    victim = path / "1_1_1" / "0-4_0-4_0-4.gz"
    victim.write_bytes(gzip.compress(bytes(1 << 20)))  # a megabyte of zeros for a 64-byte chunk
    source = open_source(path)
    with pytest.raises(FormatError, match=r"0-4_0-4_0-4.gz: the gzipped chunk inflates past the 64 bytes"):
        source.read_box((0, 0, 0), (1, 1, 1))
    source.close()


def test_the_chunk_cache_stays_within_the_budget(tmp_path: Path) -> None:
    data = random_volume((16, 16, 16), "u2")
    path = cloud_volume(tmp_path / "volume", data, compress=False)
    source = open_source(path, budget=1024)  # eight 4^3 uint16 chunks (128 bytes each)
    assert isinstance(source, precomputed_reader.PrecomputedSource)
    for z in range(16):  # slab by slab: each chunk is read once per slab, from the cache after the first
        np.testing.assert_array_equal(source.read_box((z, 0, 0), (z + 1, 16, 16)), data[z : z + 1], strict=True)
        assert source._cached_bytes <= 1024
    source.close()


# --- the pyramids in haarvol: the table, the commands, HTTP -----------------------------------

@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    """``tmp_path/www`` served by a plain static HTTP server on 127.0.0.1: (folder, base URL)."""

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:
            pass

    folder = tmp_path / "www"
    folder.mkdir()
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield folder, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


@pytest.mark.parametrize("version", ["0.4", "0.5"])
def test_ome_zarr_over_http(served: tuple[Path, str], version: str) -> None:
    folder, base = served
    data = random_volume(ODD, "u2", seed=5)
    ngff(folder / "image.ome.zarr", data, version, scale={"z": 2.0, "y": 1.0, "x": 0.5},
         units={a: "micrometer" for a in "zyx"})
    url = f"{ome_reader.PREFIX}{base}/image.ome.zarr"
    assert not is_store(url)
    source = open_source(url)
    assert (source.name, source.spacing) == (f"{base}/image.ome.zarr", (2e-3, 1e-3, 0.5e-3))
    np.testing.assert_array_equal(source.read_box((0, 0, 0), ODD), data, strict=True)
    source.close()


@pytest.mark.parametrize("compress", [False, "gzip"])
def test_precomputed_over_http(served: tuple[Path, str], compress: str | bool) -> None:
    folder, base = served
    data = random_volume(ODD + (2,), "f4", seed=6)
    cloud_volume(folder / "volume", data, compress=compress, voxel_offset=(1, 2, 3))
    url = f"{precomputed_reader.PREFIX}{base}/volume"
    assert not is_store(url)
    np.testing.assert_array_equal(read_all(url), data, strict=True)


def test_encode_of_each_pyramid_holds_it_at_level_0(served: tuple[Path, str], tmp_path: Path) -> None:
    folder, base = served
    data = random_volume(ODD, "i2", seed=7)
    sources = {
        "v04": ngff(folder / "v04.ome.zarr", data, "0.4", scale={"z": 3.0, "y": 2.0, "x": 1.0},
                    translation={"z": 1.0, "y": 2.0, "x": 3.0}, units={a: "micrometer" for a in "zyx"}),
        "v05": ngff(folder / "v05.ome.zarr", data, "0.5"),
        "omepy": ome_zarr_py(folder / "omepy.zarr", data, "zyx", "0.5"),
        "raw": cloud_volume(folder / "raw", data, compress=False, voxel_offset=(7, 0, 1)),
        "gz": cloud_volume(folder / "gz", data, compress="gzip", chunk=(8, 8, 2)),
    }
    remote = {"http-zarr": f"{ome_reader.PREFIX}{base}/v05.ome.zarr",
              "http-precomputed": f"{precomputed_reader.PREFIX}{base}/gz"}
    for name, source in {**{k: str(v) for k, v in sources.items()}, **remote}.items():
        store = tmp_path / f"{name}.store"
        haarvol.encode(source, store)
        opened = haarvol.open(str(store))
        np.testing.assert_array_equal(opened.read(0), data, strict=True, err_msg=name)
        expected = open_source(source)
        assert opened.geometry == geometry_of(expected), name
        expected.close()


def test_info_encode_and_convert_take_the_pyramids(served: tuple[Path, str], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    folder, base = served
    data = random_volume(ODD, "u2", seed=8)
    image = ngff(folder / "image.ome.zarr", data, "0.5", scale={"z": 2.0, "y": 1.0, "x": 0.5},
                 units={a: "millimeter" for a in "zyx"})
    cloud_volume(folder / "volume", data, compress="gzip")
    assert not is_store(str(image)) and (image / "zarr.json").is_file()  # a zarr.json, yet no store
    for source in (str(image), f"{precomputed_reader.PREFIX}{base}/volume"):
        assert main(["info", source, "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert (info["shape"], info["dtype"], info["max"]) == (list(ODD), "uint16", [int(data.max())])
    assert main(["encode", str(image), str(tmp_path / "store")]) == 0
    assert is_store(str(tmp_path / "store"))
    np.testing.assert_array_equal(haarvol.open(str(tmp_path / "store")).read(0), data, strict=True)
    assert main(["convert", f"{ome_reader.PREFIX}{base}/image.ome.zarr", str(tmp_path / "out.npy")]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), data, strict=True)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["info", "--help"])
    assert "zarr://" in capsys.readouterr().out


def test_a_haarvol_store_is_no_ome_zarr_and_a_bare_url_stays_a_store(tmp_path: Path) -> None:
    store = tmp_path / "store.zarr"
    haarvol.encode("phantom:8", store)
    assert is_store(str(store)) and find_format(store).name != "ome-zarr"
    assert is_store("http://127.0.0.1:9/image.ome.zarr")
    assert not is_store(f"{ome_reader.PREFIX}http://127.0.0.1:9/image.ome.zarr")
    assert not is_store(f"{precomputed_reader.PREFIX}http://127.0.0.1:9/volume")
    with pytest.raises(NetworkError, match=r"http://127.0.0.1:9/image.ome.zarr: cannot open the Zarr group"):
        open_source(f"{ome_reader.PREFIX}http://127.0.0.1:9/image.ome.zarr")  # port 9: nothing listens
    damaged = tmp_path / "damaged"
    shutil.copytree(store, damaged)
    (damaged / "zarr.json").write_bytes(b"{not json")
    assert is_store(str(damaged))  # verify reports its damage

"""The distributed encoder: a real dask.distributed cluster writes the same store, byte for byte.

One LocalCluster of two worker processes on 127.0.0.1 serves the whole module; every
source is encoded serially, through ``scheduler=ADDRESS`` and through ``workers=2``
(which starts and stops a cluster of its own), and the stores are compared file by
file, zarr.json files included.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.encoder.layout import brick_boxes
from haarvol.io.sources.formats import open_volume

distributed = pytest.importorskip("distributed", reason="distributed encoding needs haarvol[dask]")

SAMPLE = Path(__file__).resolve().parents[2] / "samples" / "data" / "colin27_t1.vols"


def store_files(root: Path) -> dict[str, bytes]:
    """Every file of a store (relative path -> bytes); symlinks and odd files are refused."""
    files = {}
    for path in sorted(root.rglob("*")):
        assert not path.is_symlink(), path
        if path.is_file():
            files[path.relative_to(root).as_posix()] = path.read_bytes()
        else:
            assert path.is_dir(), path
    return files


def assert_identical(a: Path, b: Path) -> int:
    fa, fb = store_files(a), store_files(b)
    assert sorted(fa) == sorted(fb), (sorted(set(fa) ^ set(fb)))[:20]
    differing = [name for name in fa if fa[name] != fb[name]]
    assert not differing, f"{len(differing)} files differ, e.g. {differing[:10]}"
    assert "zarr.json" in fa and any(name.endswith("/zarr.json") for name in fa)
    return len(fa)


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    # dashboard_address=None turns the dashboard off, yet the scheduler still binds its
    # HTTP (metrics) server to port 8787 unless told otherwise: a free loopback port here,
    # so that the clusters encode(workers=2) starts do not collide with this one
    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                     dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def rgba_volb(tmp_path_factory) -> Path:
    from haarvol.volume.ops import convert
    from haarvol.volume.source import ArraySource

    rng = np.random.default_rng(7)
    z, y, x = np.meshgrid(np.arange(40), np.arange(50), np.arange(60), indexing="ij")
    data = np.stack([(x * 4) % 256, (y * 5) % 256, (z * 6) % 256, rng.integers(0, 256, x.shape)], axis=-1)
    path = tmp_path_factory.mktemp("rgba") / "rgba.volb"
    convert(ArraySource(data.astype(np.uint8)), path)
    return path


@pytest.fixture(scope="module")
def float_npy(tmp_path_factory) -> Path:
    """Random float32: the squared errors are not small dyadic numbers, so their sum
    depends on the order bricks are summed in (integer data would hide a misordering).
    In bricks of 64, tasks of 4 bricks alternate between a row of full bricks and a row
    of bricks 2 voxels thick, so the Dask tasks finish out of order."""
    path = tmp_path_factory.mktemp("float") / "noise.npy"
    np.save(path, np.random.default_rng(5).standard_normal((128, 66, 256)).astype(np.float32))
    return path


CASES = {
    # name: (source, encode options); every one gives several bricks, hence several Dask tasks
    "colin27-uint8": (str(SAMPLE), {"chunk": 64}),  # 2x2x2 bricks of 128
    "phantom-int16": ("phantom:70x90x110", {"levels": 2, "chunk": 16}),
    "rgba-volb": ("rgba_volb", {"levels": 2, "chunk": 16}),
    "float32-npy": ("float_npy", {"levels": 2, "chunk": 32}),  # 16 bricks, 4 tasks: heavy, light, ...
}


@pytest.mark.parametrize("name", list(CASES))
def test_distributed_encode_is_byte_identical_to_serial(name, cluster, request, tmp_path) -> None:
    source, options = CASES[name]
    if source in ("rgba_volb", "float_npy"):
        source = str(request.getfixturevalue(source))
    serial = haarvol.encode(source, tmp_path / "serial", **options)

    spatial = serial.shape[:3]
    bricks = len(brick_boxes(spatial, serial.brick))
    assert bricks >= 8, "the case must cut the volume into several bricks"

    from distributed import Client

    with Client(cluster) as client:
        before = set(client.run(os.getpid).values())
    assert len(before) == 2 and os.getpid() not in before

    remote = haarvol.encode(source, tmp_path / "scheduler", scheduler=cluster.scheduler_address, **options)
    assert remote == serial
    count = assert_identical(tmp_path / "serial", tmp_path / "scheduler")
    assert count > bricks

    # the bricks really ran on the cluster's workers (not silently in this process)
    prefix = cluster.scheduler.task_prefixes.get("encode_bricks")
    assert prefix is not None, sorted(cluster.scheduler.task_prefixes)

    if name == "float32-npy":  # workers=2 starts a cluster of its own: once is enough
        local = haarvol.encode(source, tmp_path / "workers", workers=2, **options)
        assert local == serial
        assert_identical(tmp_path / "serial", tmp_path / "workers")

    # and the store is right, not merely reproducible
    expected = open_volume(source)[...]
    restored = haarvol.open(tmp_path / "scheduler").read(0)
    assert restored.dtype == expected.dtype
    assert np.array_equal(restored, expected)


def test_scheduler_run_overwrites_a_store_into_the_same_bytes(cluster, tmp_path) -> None:
    """A second distributed encode over an existing store (overwrite=True) leaves no stale
    chunks behind: same files as a fresh serial encode of the same source."""
    source, options = "phantom:70x90x110", {"levels": 2, "chunk": 16}
    haarvol.encode("phantom:64x64x64", tmp_path / "store", levels=2, chunk=32)  # a different store first
    with pytest.raises(haarvol.HaarvolError, match="already exists"):
        haarvol.encode(source, tmp_path / "store", scheduler=cluster.scheduler_address, **options)
    haarvol.encode(source, tmp_path / "store", scheduler=cluster.scheduler_address, overwrite=True, **options)
    haarvol.encode(source, tmp_path / "fresh", **options)
    assert_identical(tmp_path / "fresh", tmp_path / "store")


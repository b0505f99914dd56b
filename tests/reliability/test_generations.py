"""Generations: a reader that opened a store which ``encode --overwrite`` then replaced
with another source either finishes with the old voxels exactly or gets one clear error,
"the store was replaced while reading"; never a mix. From a folder and over HTTP."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError
from haarvol.store.serve import serve_in_thread
from haarvol.volume.phantom import shepp_logan


@pytest.fixture
def sources(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    old = shepp_logan((40, 36, 34), noise_hu=10.0)
    np.save(tmp_path / "old.npy", old)
    np.save(tmp_path / "new.npy", old[::-1].copy())
    return tmp_path / "old.npy", tmp_path / "new.npy", old


def read_across_a_replacement(url: str, store: Path, sources) -> None:
    old_source, new_source, old = sources
    reader = haarvol.open(url, cache_bytes=0)
    np.testing.assert_array_equal(reader.read(1), haarvol.open(url).read(1))  # some levels, before
    coarse = reader.read(2)
    haarvol.encode(new_source, store, levels=2, chunk=16, overwrite=True)
    with pytest.raises(FormatError, match=r"the store was replaced while reading \(generation [0-9a-f]{32} "
                                          r"opened, generation [0-9a-f]{32} now\)"):
        reader.read(0)
    np.testing.assert_array_equal(haarvol.open(url).read(0), np.load(new_source))  # opened again: the new one
    assert coarse.shape == reader.level_shape(2)


def test_a_local_reader_of_a_replaced_store_gets_the_replaced_error(tmp_path: Path, sources) -> None:
    store = tmp_path / "s.zarr"
    haarvol.encode(sources[0], store, levels=2, chunk=16)
    read_across_a_replacement(str(store), store, sources)


def test_an_http_reader_of_a_replaced_store_gets_the_replaced_error(tmp_path: Path, sources) -> None:
    store = tmp_path / "s.zarr"
    haarvol.encode(sources[0], store, levels=2, chunk=16)
    server, url = serve_in_thread(store, host="127.0.0.1")
    try:
        read_across_a_replacement(url, store, sources)
    finally:
        server.shutdown()
        server.server_close()


def test_a_reader_during_the_new_encode_never_mixes(tmp_path: Path, sources) -> None:
    """Replaced by a skeleton (the new encode still running): the error, naming the unsealed store."""
    old_source, _, old = sources
    store = tmp_path / "s.zarr"
    haarvol.encode(old_source, store, levels=2, chunk=16)
    reader = haarvol.open(str(store), cache_bytes=0)
    reader.read(2)
    running = tmp_path / "running.zarr"
    haarvol.encode(sources[1], running, levels=2, chunk=16)
    # as a killed or running encode leaves the path: its skeleton and some chunks, complete=false
    text = (running / "zarr.json").read_text().replace('"complete": true', '"complete": false')
    shutil.rmtree(store)
    shutil.copytree(running, store)
    (store / "zarr.json").write_text(text)
    with pytest.raises(FormatError, match="the store was replaced while reading"):
        reader.read(0)


def test_the_old_voxels_when_the_replacement_is_the_same_content(tmp_path: Path, sources) -> None:
    old_source, _, old = sources
    store = tmp_path / "s.zarr"
    haarvol.encode(old_source, store, levels=2, chunk=16)
    reader = haarvol.open(str(store), cache_bytes=0)
    reader.read(2)
    haarvol.encode(old_source, store, levels=2, chunk=16, overwrite=True)
    np.testing.assert_array_equal(reader.read(0), old)

"""The bench section of the integrity checks' cost (haarvol.bench.integrity) compares what
it claims: its baseline is a real unsealed store (the same chunks, read without
manifests: `verify` says its identity cannot be checked), and its "checks alone" is the
work a sealed read adds. No timing is asserted: the figures go into the bench report."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

import haarvol
from haarvol.bench.integrity import measure
from haarvol.errors import HaarvolWarning
from haarvol.store.bytes import ByteStore
from haarvol.store.chunks import read_group_meta
from haarvol.store.verify import NOT_CHECKABLE, verify
from haarvol.volume.phantom import shepp_logan


def test_the_bench_compares_a_sealed_store_with_its_unsealed_copy(tmp_path: Path) -> None:
    cost = measure(tmp_path, 32, 1)
    sealed, unsealed = tmp_path / "integrity-32.zarr", tmp_path / "integrity-32-unsealed.zarr"
    assert read_group_meta(ByteStore(str(sealed))).generation is not None
    assert read_group_meta(ByteStore(str(unsealed))).generation is None
    assert verify(str(sealed)).identity == "checked" and verify(str(unsealed)).identity == NOT_CHECKABLE
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", HaarvolWarning)
        assert np.array_equal(haarvol.open(str(unsealed)).read(0), shepp_logan((32,) * 3, noise_hu=10.0))
    chunk_files = [p for p in sealed.rglob("*") if p.is_file() and "/c/" in p.as_posix()]
    assert cost.chunks == len(chunk_files) > 0
    assert cost.shape == (32, 32, 32) and cost.sealed > 0 and cost.unsealed > 0 and cost.checks > 0

"""Bricks transformed concurrently on threads write the serial store byte for byte, within
the memory budget; the compiled value histogram counts what np.bincount counts."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import haarvol
import haarvol.encoder.bricks
import haarvol.encoder.runner
from haarvol.encoder.layout import bricks_in_flight, choose_brick
from haarvol.volume.stats import ValueStatsAccumulator, _histogram_kernel, _numpy_bincount

MiB = 1 << 20


def _files(store: Path) -> dict[str, bytes]:
    return {p.relative_to(store).as_posix(): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("shape,dtype,kwargs", [
    ((70, 65, 33), "int16", {"levels": 3, "chunk": 8}),           # edge bricks, coarse levels
    ((40, 36, 30, 2), "uint8", {"levels": 2, "chunk": 8}),        # channels
    ((48, 40, 34), "uint16", {"levels": 2, "chunk": 8, "max_error": 2.0}),  # lossy: exceptions merged in order
])
def test_one_and_several_bricks_in_flight_write_identical_stores(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 shape: tuple[int, ...], dtype: str,
                                                                 kwargs: dict[str, Any]) -> None:
    data = np.random.default_rng(5).normal(300, 200, shape).clip(0, 255 if dtype == "uint8" else 4000).astype(dtype)
    source = tmp_path / "v.npy"
    np.save(source, data)
    real = haarvol.encoder.bricks._encode_brick
    lock, together, first = threading.Lock(), threading.Event(), [0, 0]  # [bricks started, bricks to meet]

    def meeting(*args: Any) -> Any:  # the real brick task, once the first bricks all run at once
        with lock:
            first[0] += 1
            meets = first[0] <= first[1]
            if first[0] == first[1]:
                together.set()
        if meets and not together.wait(30):
            raise AssertionError(f"{first[1]} bricks were never in flight together")
        return real(*args)

    monkeypatch.setattr(haarvol.encoder.bricks, "_encode_brick", meeting)
    stores = {}
    for threads in (1, 3):
        monkeypatch.setattr(haarvol.encoder.runner, "default_threads", lambda threads=threads: threads)
        first[:] = [0, threads]
        together.clear()
        stores[threads] = tmp_path / f"t{threads}.zarr"
        haarvol.encode(source, stores[threads], **kwargs)
    one, several = _files(stores[1]), _files(stores[3])
    assert sorted(one) == sorted(several) and len(one) > 30
    assert [name for name in one if one[name] != several[name]] == []
    restored = haarvol.open(str(stores[3])).read(0)
    assert np.abs(restored.astype(np.int64) - data).max() <= kwargs.get("max_error", 0)


def test_bricks_in_flight_stay_within_the_budget() -> None:
    brick = choose_brick(4, 2, 64 * MiB)
    assert brick == 128  # 128^3 int16 x 8 = 32 MiB of the 48 the bricks get
    assert bricks_in_flight(brick, 2, 64 * MiB, threads=2) == 1
    assert bricks_in_flight(brick, 2, 128 * MiB, threads=2) == 2
    assert bricks_in_flight(brick, 2, 4096 * MiB, threads=2) == 2   # one per thread
    assert bricks_in_flight(brick, 2, 1 * MiB, threads=4) == 1      # never none


@pytest.mark.parametrize("dtype", ["uint8", "int8", "uint16", "int16", ">i2", ">u2"])
def test_compiled_histogram_counts_what_bincount_counts(dtype: str) -> None:
    info = np.iinfo(np.dtype(dtype))
    rng = np.random.default_rng(6)
    data = rng.integers(info.min, info.max, (31, 17, 23), endpoint=True).astype(dtype)
    data[0, 0, :3] = [info.min, info.max, 0]
    data[5:9] = data[5, 0, 0]  # a long run of one value
    acc = ValueStatsAccumulator(data.dtype)
    assert _histogram_kernel() is not None  # built in this installation: the compiled path is what is tested
    for view in (data, data[:, ::3, 1:], data[:1, :1, :1]):  # strided and single-voxel blocks too
        counts = acc._bincount(view)
        expected = _numpy_bincount(view, acc.dtype, np.zeros(len(counts), np.int64))
        assert np.array_equal(counts, expected) and counts.sum() == view.size
        assert expected[int(view.reshape(-1)[0]) - info.min] > 0


def test_compiled_histogram_refuses_what_it_does_not_count() -> None:
    kernel = _histogram_kernel()
    assert kernel is not None
    with pytest.raises(ValueError, match="8/16-bit integers"):
        kernel.add_counts(np.zeros(4, np.int32), np.zeros(1 << 32 >> 16, np.int64))
    with pytest.raises(ValueError, match="65536 int64 bins"):
        kernel.add_counts(np.zeros(4, np.uint16), np.zeros(256, np.int64))

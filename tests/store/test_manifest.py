"""The verified tree (``docs/FORMAT.md``, "Integrity: manifests and generations"): every
same-size pair of chunks swapped, chunks transplanted from another array, level, store or
an older generation, and every numeric field of the root changed are refused by ``verify``
and by a reader, naming the key; stores written before manifests read with a warning."""

from __future__ import annotations

import itertools
import json
import shutil
import time
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

import haarvol
from haarvol.errors import FormatError, HaarvolWarning
from haarvol.store.bytes import open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.store.meta import INTEGRITY_FIELDS
from haarvol.store.verify import NOT_CHECKABLE
from haarvol.volume.phantom import shepp_logan

IDENTITY = "swapped, replaced or from another store"


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> tuple[Path, Path, np.ndarray]:
    """Two small stores of different phantoms, same layout: 2 levels, chunks of 8."""
    tmp = tmp_path_factory.mktemp("manifest")
    data = shepp_logan((24, 20, 18), noise_hu=10.0)
    np.save(tmp / "a.npy", data)
    np.save(tmp / "b.npy", data[::-1].copy())
    haarvol.encode(tmp / "a.npy", tmp / "a.zarr", levels=2, chunk=8)
    haarvol.encode(tmp / "b.npy", tmp / "b.zarr", levels=2, chunk=8)
    return tmp / "a.zarr", tmp / "b.zarr", data


def chunk_files(store: Path) -> list[str]:
    return sorted(p.relative_to(store).as_posix() for p in store.rglob("*") if p.is_file() and "/c/" in
                  p.relative_to(store).as_posix())


def refused_everywhere(store: Path, key: str) -> None:
    """``verify`` names ``key`` as misplaced, and a full read refuses it, naming it."""
    problems = haarvol.verify(str(store)).problems
    assert [p.key for p in problems] == [key] and IDENTITY in problems[0].what, problems
    with pytest.raises(FormatError, match=f"{key}: .* bytes, crc32c .* the manifest of generation"):
        haarvol.open(str(store), cache_bytes=0).read(0)


def test_a_sealed_store_verifies_and_reads_exactly(stores) -> None:
    a, _, data = stores
    report = haarvol.verify(str(a))
    assert report.ok and report.identity == "checked"
    meta = read_group_meta(open_byte_store(str(a)))
    assert meta.generation and len(meta.manifests) == 15
    with warnings.catch_warnings():
        warnings.simplefilter("error", HaarvolWarning)  # no warning for a sealed store
        np.testing.assert_array_equal(haarvol.open(str(a)).read(0), data)
    import zarr  # zarr-python still opens it: the manifest is an array attribute

    np.testing.assert_array_equal(np.asarray(zarr.open_group(str(a), mode="r")["approx"][...]).shape,
                                  haarvol.open(str(a)).level_shape(2))


def test_every_same_size_pair_of_chunks_swapped_is_refused(tmp_path: Path) -> None:
    """A sparse volume, whose chunks compress to few sizes: every pair of differing chunks
    of one size, swapped (same-size chunks are the swaps a decoder cannot notice)."""
    rng = np.random.default_rng(1)
    data = (rng.random((64, 64, 64)) < 0.01).astype(np.uint8)
    np.save(tmp_path / "sparse.npy", data)
    a = tmp_path / "a.zarr"
    haarvol.encode(tmp_path / "sparse.npy", a, levels=2, chunk=16)
    by_size: dict[int, list[str]] = defaultdict(list)
    for key in chunk_files(a):
        by_size[(a / key).stat().st_size].append(key)
    pairs = [(x, y) for keys in by_size.values() for x, y in itertools.combinations(keys, 2)
             if (a / x).read_bytes() != (a / y).read_bytes()]
    assert len(pairs) >= 10, "the store should have same-size chunks to swap"
    store = tmp_path / "s.zarr"
    shutil.copytree(a, store)
    for x, y in pairs:
        bx, by = (store / x).read_bytes(), (store / y).read_bytes()
        (store / x).write_bytes(by)
        (store / y).write_bytes(bx)
        problems = haarvol.verify(str(store)).problems
        assert sorted(p.key for p in problems) == sorted([x, y]), (x, y, problems)
        assert all(IDENTITY in p.what for p in problems)
        with pytest.raises(FormatError, match=IDENTITY):
            haarvol.open(str(store), cache_bytes=0).read(0)
        (store / x).write_bytes(bx)
        (store / y).write_bytes(by)
    assert haarvol.verify(str(store)).ok


@pytest.mark.parametrize("target, donor", [
    ("levels/1/aad/c/0/0/0", "levels/1/dda/c/0/0/0"),   # another array of the same level
    ("levels/2/aad/c/0/0/0", "levels/1/aad/c/0/0/0"),   # another level
    ("approx/c/0/0/0", "levels/2/ddd/c/0/0/0"),         # the approximation from a subband
])
def test_a_chunk_from_another_array_or_level_is_refused(stores, tmp_path: Path, target: str, donor: str) -> None:
    store = tmp_path / "s.zarr"
    shutil.copytree(stores[0], store)
    (store / target).write_bytes((store / donor).read_bytes())
    refused_everywhere(store, target)


def test_a_chunk_from_another_store_is_refused(stores, tmp_path: Path) -> None:
    a, b, _ = stores
    store = tmp_path / "s.zarr"
    shutil.copytree(a, store)
    key = "levels/1/ddd/c/0/0/0"
    assert (a / key).read_bytes() != (b / key).read_bytes()
    (store / key).write_bytes((b / key).read_bytes())
    refused_everywhere(store, key)
    shutil.rmtree(store / "levels/1/ddd")  # a whole array, metadata and manifest too
    shutil.copytree(b / "levels/1/ddd", store / "levels/1/ddd")
    problems = haarvol.verify(str(store)).problems
    assert [p.key for p in problems] == ["levels/1/ddd/zarr.json"] and "records sha256:" in problems[0].what
    with pytest.raises(FormatError, match="levels/1/ddd/zarr.json: hash sha256:.* changed, replaced or from"):
        haarvol.open(str(store)).read(0)


def test_a_chunk_left_from_an_older_generation_is_refused(stores, tmp_path: Path) -> None:
    a, _, _ = stores
    store, older = tmp_path / "s.zarr", tmp_path / "older.zarr"
    shutil.copytree(a, older)
    data = np.load(a.parent / "b.npy")
    haarvol.encode(a.parent / "b.npy", store, levels=2, chunk=8)  # the same path, encoded again from b
    generations = {read_group_meta(open_byte_store(str(p))).generation for p in (store, older)}
    assert len(generations) == 2
    key = "levels/2/daa/c/0/0/0"
    (store / key).write_bytes((older / key).read_bytes())
    refused_everywhere(store, key)
    (store / key).write_bytes((a.parent / "b.zarr" / key).read_bytes())
    np.testing.assert_array_equal(haarvol.open(str(store)).read(0), data)


def test_the_same_encode_gives_the_same_generation(stores, tmp_path: Path) -> None:
    """The generation names the content: an encode of the same source and options is the
    same store byte for byte (resumes stay byte-identical), any other content another one."""
    a, b, _ = stores
    haarvol.encode(a.parent / "a.npy", tmp_path / "again.zarr", levels=2, chunk=8)
    meta = [read_group_meta(open_byte_store(str(p))) for p in (a, tmp_path / "again.zarr", b)]
    assert meta[0].generation == meta[1].generation != meta[2].generation
    assert (a / "zarr.json").read_bytes() == (tmp_path / "again.zarr/zarr.json").read_bytes()


def numeric_paths(value, path=()):
    """Every number in a JSON value: its path."""
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield path
    elif isinstance(value, dict):
        for k, v in value.items():
            yield from numeric_paths(v, path + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from numeric_paths(v, path + (i,))


def flipped(value):
    """``value`` with one bit of its binary form flipped: the lowest of an integer's, a
    mantissa bit of a float's (1.5 -> 1.5000000000000002)."""
    if isinstance(value, int):
        return value ^ 1
    bits = np.float64(value).view(np.uint64) ^ np.uint64(1 << 40)
    return float(bits.view(np.float64))


def test_a_bit_flip_in_every_numeric_field_of_the_root_is_refused(stores, tmp_path: Path) -> None:
    a, _, _ = stores
    store = tmp_path / "s.zarr"
    shutil.copytree(a, store)
    original = json.loads((a / "zarr.json").read_text())
    paths = list(numeric_paths(original["attributes"]["haarvol"]))
    assert len(paths) > 60 and ("spacing", 0) in paths and ("levels",) in paths
    for path in paths:
        document = json.loads((a / "zarr.json").read_text())
        node = document["attributes"]["haarvol"]
        for step in path[:-1]:
            node = node[step]
        node[path[-1]] = flipped(node[path[-1]])
        (store / "zarr.json").write_text(json.dumps(document, indent=2))
        problems = haarvol.verify(str(store)).problems
        assert [p.key for p in problems] == ["zarr.json"], (path, problems)
        with pytest.raises(FormatError, match=r"zarr.json: ") as refused:
            haarvol.open(str(store))
        # a well-formed change fails the checksum; one that breaks a field's own rule is named by it
        assert "fails its checksum: expected sha256:" in str(refused.value) or "field" in str(refused.value), path
    (store / "zarr.json").write_bytes((a / "zarr.json").read_bytes())
    assert haarvol.verify(str(store)).ok


def test_the_spacing_flip_of_the_issue_is_refused_by_the_checksum(stores, tmp_path: Path) -> None:
    store = tmp_path / "s.zarr"
    shutil.copytree(stores[0], store)
    text = (store / "zarr.json").read_text()
    document = json.loads(text)
    document["attributes"]["haarvol"]["spacing"][0] = 1.7
    (store / "zarr.json").write_text(json.dumps(document, indent=2))
    with pytest.raises(FormatError, match=r"s.zarr/zarr.json: the root zarr.json fails its checksum: expected "
                                          r"sha256:[0-9a-f]{64}, computed sha256:[0-9a-f]{64}"):
        haarvol.open(str(store))


def test_a_store_written_before_manifests_reads_with_one_warning(stores, tmp_path: Path) -> None:
    a, _, data = stores
    store = tmp_path / "old.zarr"
    shutil.copytree(a, store)
    document = json.loads((store / "zarr.json").read_text())
    for name in INTEGRITY_FIELDS:
        del document["attributes"]["haarvol"][name]
    (store / "zarr.json").write_text(json.dumps(document, indent=2))
    with pytest.warns(HaarvolWarning, match="cannot be checked for identity") as caught:
        np.testing.assert_array_equal(haarvol.open(str(store)).read(0), data)
    assert len([w for w in caught if issubclass(w.category, HaarvolWarning)]) == 1
    report = haarvol.verify(str(store))
    assert report.ok and report.identity == NOT_CHECKABLE
    # a root that keeps some integrity fields and drops others is refused
    document["attributes"]["haarvol"]["generation"] = "0" * 32
    (store / "zarr.json").write_text(json.dumps(document, indent=2))
    with pytest.raises(FormatError, match="field manifests: missing from a sealed root"):
        haarvol.open(str(store))


def test_the_manifest_checks_cost_little(stores) -> None:
    """The identity check per chunk (a lookup and two comparisons) against a whole read."""
    a, _, _ = stores
    store = haarvol.open(str(a), cache_bytes=0, threads=1)
    manifest = store.reader.manifest("levels/1/ddd")
    assert manifest is not None
    raw = (a / "levels/1/ddd/c/0/0/0").read_bytes()
    start = time.perf_counter()
    for _ in range(10000):
        manifest.check((0, 0, 0), raw, "x")
    per_check = (time.perf_counter() - start) / 10000
    assert per_check < 50e-6, per_check

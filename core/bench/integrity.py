"""Section 13: what the integrity checks cost in read time: the full-resolution read of a
sealed store (the root's checksum, each array ``zarr.json`` against the root's hash, each
chunk against its manifest: :mod:`haarvol.store.manifest`) against the same read of an
unsealed copy of it (the root without its integrity fields: the reader then checks each
chunk's crc32c only, as for a store written before manifests)."""

from __future__ import annotations

import functools
import json
import math
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from haarvol.atomic import atomic_write_text
from haarvol.bench.report import Context, Section, Table, best_of
from haarvol.errors import HaarvolWarning
from haarvol.store.meta import INTEGRITY_FIELDS
from haarvol.volume.phantom import shepp_logan

__all__ = ["IntegrityCost", "measure", "run", "unsealed_copy"]


@dataclass(frozen=True)
class IntegrityCost:
    """Best full-resolution read times (s) of a sealed store and of its unsealed copy."""

    shape: tuple[int, ...]
    chunks: int
    stored_bytes: int
    sealed: float
    unsealed: float
    checks: float  # the checks' own work alone (:func:`checks_alone`)
    repeat: int

    @property
    def ratio(self) -> float:
        return self.sealed / self.unsealed


def unsealed_copy(store: Path, target: Path) -> Path:
    """A copy of ``store`` whose root has no integrity fields: read without manifests."""
    shutil.copytree(store, target)
    document = json.loads((target / "zarr.json").read_text())
    for name in INTEGRITY_FIELDS:
        document["attributes"]["haarvol"].pop(name, None)
    atomic_write_text(target / "zarr.json", json.dumps(document, indent=2, allow_nan=True))
    return target


def checks_alone(store: Path, repeat: int) -> float:
    """Best time (s) of the work the checks add to a read, alone, on bytes already in
    memory: the root's checksum, each array ``zarr.json``'s sha256 and its manifest
    decoded (the document parsed as every read parses it, untimed), each chunk's size and
    trailer compared with its entry."""
    import itertools

    from haarvol.store.bytes import ByteStore
    from haarvol.store.chunks import parse_json, read_group_meta
    from haarvol.store.manifest import Manifest, chunk_key, document_hash, grid_of, store_arrays
    from haarvol.store.meta import ArrayMeta, canonical_hash

    files = ByteStore(str(store))
    meta = read_group_meta(files)
    root = json.loads((store / "zarr.json").read_bytes())["attributes"]["haarvol"]
    arrays = []
    for path in store_arrays(meta):
        raw = (store / path / "zarr.json").read_bytes()
        document = parse_json(raw, path)  # parsed by every read, sealed or not: not timed
        info = ArrayMeta.from_document(document, path)
        chunks = [(index, files.get(chunk_key(path, index)) or b"")
                  for index in itertools.product(*(range(n) for n in grid_of(info)))]
        arrays.append((path, raw, document, info, chunks))

    def checks() -> None:
        canonical_hash({name: value for name, value in root.items() if name != "root_checksum"})
        for path, raw, document, info, chunks in arrays:
            document_hash(raw)
            manifest = Manifest.from_document(document, info, path, "bench", path)
            for index, body in chunks:
                manifest.check(index, body, path)

    return best_of(checks, repeat)


def measure(work: Path, edge: int, repeat: int) -> IntegrityCost:
    """Encode a ``edge``³ int16 CT phantom in ``work``; time the open and the full read of
    the sealed store and of its unsealed copy, alternating, best of ``repeat`` each."""
    import haarvol

    data = shepp_logan((edge,) * 3, noise_hu=10.0)
    np.save(work / f"integrity-{edge}.npy", data)
    sealed = work / f"integrity-{edge}.zarr"
    haarvol.encode(work / f"integrity-{edge}.npy", sealed)
    unsealed = unsealed_copy(sealed, work / f"integrity-{edge}-unsealed.zarr")

    def read(path: Path) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", HaarvolWarning)  # the unsealed copy's: identity not checkable
            out = haarvol.open(str(path)).read(0)
        assert out.shape == data.shape

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", HaarvolWarning)
        for path in (sealed, unsealed):  # both exact, and the files in the OS cache before timing
            if not np.array_equal(haarvol.open(str(path)).read(0), data):
                raise AssertionError(f"{path}: the read differs from the source")
    times: dict[Path, float] = {sealed: math.inf, unsealed: math.inf}
    for _ in range(repeat):  # alternating: drift in the machine's load falls on both alike
        for path in (sealed, unsealed):
            times[path] = min(times[path], best_of(functools.partial(read, path), 1))
    chunks = sum(1 for p in sealed.rglob("*") if p.is_file() and "/c/" in p.as_posix())
    stored = sum(p.stat().st_size for p in sealed.rglob("*") if p.is_file() and p.name != "zarr.json")
    return IntegrityCost(data.shape, chunks, stored, times[sealed], times[unsealed],
                         checks_alone(sealed, 4 * repeat), repeat)


def run(ctx: Context) -> Section:
    section = Section("13. Integrity checks in read time")
    edge, repeat = (64, 2) if ctx.quick else (256, 5)
    t0 = time.perf_counter()
    cost = measure(ctx.work, edge, repeat)
    voxels = math.prod(cost.shape)
    section.text(
        f"A {edge}³ int16 CT phantom (noise 10 HU) encoded with the default options, opened and read whole at "
        "full resolution (`haarvol.open(path).read(0)`) from its sealed store, which checks the root's checksum, "
        "each array's `zarr.json` against the root's sha256 and each chunk's size and crc32c trailer against "
        "its manifest before decoding it, and from an unsealed copy (the same files, the root without "
        f"`{'`, `'.join(INTEGRITY_FIELDS)}`: each chunk's crc32c checked only): the **baseline**. Best of "
        f"{cost.repeat} alternating passes each, OS cache warm, garbage collector off; both reads are compared "
        f"with the source first. Measured in {time.perf_counter() - t0:.0f} s.", "")
    table = Table(["read", "chunks", "stored bytes", "seconds", "MB/s"])
    for label, seconds in (("sealed (checked)", cost.sealed), ("unsealed (baseline)", cost.unsealed)):
        table.add(label, cost.chunks, cost.stored_bytes, seconds, voxels * 2 / seconds / 1e6)
    table.add("the checks alone", cost.chunks, cost.stored_bytes, cost.checks, None)
    table.ratio("seconds", "unsealed (baseline)")
    section.table("Full-resolution read, manifest checks on and off", table,
                  f"Sealed against unsealed: {100 * (cost.ratio - 1):+.2f}% of the read time (target: at most +2%); "
                  "on a loaded machine the difference of two reads is noisy, so the last row times the checks' "
                  f"own work alone (root checksum, {cost.chunks} manifest entries and the arrays' sha256, on bytes "
                  f"in memory, best of {4 * cost.repeat}): {100 * cost.checks / cost.unsealed:.2f}% of the "
                  "unsealed read.")
    return section

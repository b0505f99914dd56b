"""The verified tree over a store (``docs/FORMAT.md``, "Integrity: manifests and
generations"): each array's ``zarr.json`` carries a manifest, the stored size and crc32c
trailer of every chunk in the C order of its chunk grid; the root records the sha256 of
each array's ``zarr.json``, a generation id derived from all of it, and its own checksum.

:func:`seal` writes the manifests and returns the root's metadata at the encoder's commit;
:class:`Manifest` is what a reader checks each chunk against before decoding it."""

from __future__ import annotations

import base64
import binascii
import hashlib
import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError
from haarvol.store.bytes import ByteStore
from haarvol.store.meta import INTEGRITY_FIELDS, ArrayMeta, StoreMeta, array_path, canonical_hash
from haarvol.transform.plan import subband_keys

__all__ = ["ENTRY", "EXCEPTIONS_PATH", "MANIFEST_ATTRIBUTE", "Manifest", "chunk_key", "document_hash", "seal",
           "store_arrays"]

MANIFEST_ATTRIBUTE = "manifest"  # in the attributes of an array's zarr.json
# one entry per chunk: its stored size and its crc32c trailer (the last 4 bytes), little-endian
ENTRY = np.dtype([("size", "<u8"), ("crc32c", "<u4")])
EXCEPTIONS_PATH = "exceptions"  # a lossy store's exactly stored voxels (haarvol.store.exceptions)


def store_arrays(meta: StoreMeta) -> list[str]:
    """The paths of a store's arrays: ``approx``, the subbands coarse to fine, the exceptions if any."""
    paths = [array_path(meta.levels, None)]
    paths += [array_path(level, key) for level in range(meta.levels, 0, -1) for key in subband_keys(3)]
    if meta.quantizer is not None and meta.quantizer.exceptions:
        paths.append(EXCEPTIONS_PATH)
    return paths


def document_hash(raw: bytes) -> str:
    """What the root records for an array's ``zarr.json`` bytes."""
    return "sha256:" + hashlib.sha256(raw).hexdigest()


def grid_of(info: ArrayMeta) -> tuple[int, ...]:
    """Chunks per axis of an array's regular grid."""
    return tuple(-(-n // c) for n, c in zip(info.shape, info.chunks))


def chunk_key(path: str, index: Sequence[int]) -> str:
    return f"{path}/c/" + "/".join(str(i) for i in index)


@dataclass(frozen=True)
class Manifest:
    """The chunks of the array ``path`` as sealed in ``generation``: ``entries`` (:data:`ENTRY`)
    in the C order of ``grid``."""

    path: str
    generation: str
    grid: tuple[int, ...]
    entries: NDArray[Any]

    @classmethod
    def from_document(cls, document: Any, info: ArrayMeta, path: str, generation: str, where: str) -> Manifest:
        """The manifest in a parsed array ``zarr.json`` (already checked against the root's hash)."""
        grid = grid_of(info)
        value = (document.get("attributes") or {}).get(MANIFEST_ATTRIBUTE)
        if not isinstance(value, str):
            raise FormatError(f"{where}: field attributes.{MANIFEST_ATTRIBUTE}: expected a base64 string, found "
                              f"{type(value).__name__}")
        try:
            raw = base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise FormatError(f"{where}: field attributes.{MANIFEST_ATTRIBUTE}: not base64: {exc}") from None
        if len(raw) != math.prod(grid) * ENTRY.itemsize:
            raise FormatError(f"{where}: field attributes.{MANIFEST_ATTRIBUTE}: {len(raw)} bytes, expected "
                              f"{math.prod(grid)} entries of {ENTRY.itemsize} for the grid {list(grid)}")
        return cls(path, generation, grid, np.frombuffer(raw, ENTRY))

    def check(self, index: Sequence[int], raw: bytes, where: str) -> None:
        """Refuse the stored bytes ``raw`` of chunk ``index`` unless its size and crc32c
        trailer are this manifest's: a chunk swapped, replaced or from another store."""
        entry = self.entries[int(np.ravel_multi_index(tuple(index), self.grid))]
        size, crc = int(entry["size"]), int(entry["crc32c"])
        found = int.from_bytes(raw[-4:], "little") if len(raw) >= 4 else None
        if len(raw) != size or found != crc:
            shown = "no crc32c" if found is None else f"crc32c {found:#010x}"
            raise FormatError(f"{where}: {len(raw)} bytes, {shown}; the manifest of generation {self.generation} "
                              f"says {size} bytes, crc32c {crc:#010x}: swapped, replaced or from another store")


def seal(files: ByteStore, meta: StoreMeta) -> StoreMeta:
    """Write every array's manifest into its ``zarr.json`` (synced) and return ``meta`` with
    their hashes and the generation: the content hash of the root without its integrity
    fields, so that encodes of the same source and options give the same store, byte for
    byte, and any other content another generation. A missing chunk is a FormatError."""
    hashes = {}
    for path in store_arrays(meta):
        key = f"{path}/zarr.json"
        where = f"{files.url}/{key}"
        raw = files.get(key)
        if raw is None:
            raise FormatError(f"{where}: missing; cannot seal the store")
        document = json.loads(raw)
        info = ArrayMeta.from_document(document, where)
        entries = np.zeros(math.prod(grid_of(info)), ENTRY)
        for i, index in enumerate(itertools.product(*(range(n) for n in grid_of(info)))):
            found = files.tail(chunk_key(path, index), 4)
            if found is None:
                raise FormatError(f"{files.url}/{chunk_key(path, index)}: chunk missing; cannot seal the store")
            entries[i] = (found[0], int.from_bytes(found[1], "little"))
        document.setdefault("attributes", {})[MANIFEST_ATTRIBUTE] = base64.b64encode(entries.tobytes()).decode()
        sealed = json.dumps(document, indent=2, allow_nan=True).encode()  # as zarr-python writes its documents
        files.put(key, sealed, durable=False)
        hashes[path] = document_hash(sealed)
    files.sync([f"{path}/zarr.json" for path in hashes])
    unsealed = {name: value for name, value in meta.to_attrs().items() if name not in INTEGRITY_FIELDS}
    generation = canonical_hash({**unsealed, "manifests": hashes}).removeprefix("sha256:")[:32]
    return replace(meta, generation=generation, manifests=tuple(sorted(hashes.items())))

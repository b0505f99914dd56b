"""A store's skeleton (root and array ``zarr.json``, an empty journal), created atomically
before any brick runs; its documents, byte for byte as zarr-python writes them (without
importing zarr for the default codec); an existing target is replaced only if it is a
haarvol store."""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from haarvol.codecs.base import Codec
from haarvol.codecs.blosc import StoreCodec
from haarvol.encoder.layout import JOURNAL
from haarvol.errors import FormatError, InvalidInputError
from haarvol.store.bytes import ByteStore, open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.store.meta import ATTRIBUTE, StoreMeta, array_path
from haarvol.transform.plan import Plan, subband_keys


def group_document(meta: StoreMeta) -> bytes:
    """The root ``zarr.json`` of a store with ``meta``, byte for byte as zarr-python writes it."""
    return _json({"attributes": {ATTRIBUTE: meta.to_attrs()}, "zarr_format": 3, "node_type": "group"})


def array_document(shape: Sequence[int], dtype: np.dtype[Any], chunks: Sequence[int], codec: Codec,
                   attributes: dict[str, Any]) -> bytes:
    """An array's ``zarr.json`` (regular grid, "/" keys, fill 0, ``codec``'s chain), byte
    for byte as zarr-python's ``create_array`` writes it."""
    return _json({
        "shape": list(shape),
        "data_type": dtype.name,
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": 0.0 if dtype.kind == "f" else 0,
        "codecs": _chain_documents(codec, dtype.itemsize),
        "attributes": attributes,
        "zarr_format": 3,
        "node_type": "array",
        "storage_transformers": [],
    })


def _json(document: dict[str, Any]) -> bytes:
    return json.dumps(document, indent=2, allow_nan=True).encode()  # zarr-python's json_indent and flags


@functools.cache
def _chain_documents(codec: Codec, itemsize: int) -> tuple[dict[str, Any], ...]:
    """The ``codecs`` of an array of ``itemsize``-byte values; the default codec's written
    here (its chain is fixed: bytes, blosc, crc32c), any other's asked of zarr-python."""
    if type(codec) is StoreCodec:
        serializer: dict[str, Any] = {"name": "bytes"}
        if itemsize > 1:  # zarr-python names no byte order for single bytes
            serializer["configuration"] = {"endian": "little"}
        blosc = {"typesize": itemsize, "cname": codec.cname, "clevel": codec.clevel, "shuffle": codec.shuffle,
                 "blocksize": 0}
        return serializer, {"name": "blosc", "configuration": blosc}, {"name": "crc32c"}
    from zarr.codecs import BytesCodec

    chosen = codec.zarr_serializer()
    serializer = (BytesCodec(endian=None if itemsize == 1 else "little") if chosen == "auto" else chosen).to_dict()
    return serializer, *(c.to_dict() for c in codec.zarr_compressors(itemsize))


def refuse_replacing(files: ByteStore, overwrite: bool) -> None:
    """Refuse an existing target unless the user asked to replace it and it is a haarvol
    store (or an empty folder): nothing else a user owns is ever deleted."""
    if files.is_empty():
        if overwrite:
            return
        raise InvalidInputError(f"{files.url}: already exists (an empty folder); pass overwrite=True "
                                "(--overwrite) to encode into it")
    try:
        complete = read_group_meta(open_byte_store(files.url)).complete
    except (FormatError, OSError) as error:
        raise InvalidInputError(f"{files.url}: already exists and is not a haarvol store: {_what_is_there(files.url)} "
                                f"({error}); haarvol replaces only stores it made, so choose another path") from None
    if not overwrite:
        hint = "" if complete else " or resume=True (--resume) to finish it"
        raise InvalidInputError(f"{files.url}: already exists; pass overwrite=True (--overwrite) to replace it{hint}")


def create_skeleton(files: ByteStore, meta: StoreMeta, full: Plan) -> None:
    """Create the store's skeleton (root and array ``zarr.json``, an empty journal) so
    that it appears at once, replacing an old store (:meth:`ByteStore.replace_tree`)."""
    with files.replace_tree() as folder:
        _skeleton(folder, meta, full)


def _skeleton(folder: str, meta: StoreMeta, full: Plan) -> None:
    files = open_byte_store(folder)
    files.put("zarr.json", group_document(meta), durable=False)
    for group in ["levels"] * (meta.levels > 0) + [f"levels/{k}" for k in range(1, meta.levels + 1)]:  # as zarr does
        files.put(f"{group}/zarr.json", _json({"attributes": {}, "zarr_format": 3, "node_type": "group"}),
                  durable=False)
    for level, key in [(meta.levels, None)] + [(k, key) for k in range(1, meta.levels + 1) for key in subband_keys(3)]:
        stored = meta.stored_dtype(key)
        shape_k = full.approx_shape(level) if key is None else full.subband_shapes(level)[key]
        document = array_document(shape_k, stored, meta.chunk_shape(level, key), meta.codec,
                                  {"zigzag": key is not None and stored.kind == "u"})
        files.put(f"{array_path(level, key)}/zarr.json", document, durable=False)
    files.make_dirs(f"{JOURNAL}/bricks")


def _what_is_there(url: str) -> str:
    """A local target in words (a file of N bytes, a folder of N entries); a URL as a URL."""
    path = Path(url.removeprefix("file://"))
    if "://" in url and not url.startswith("file://"):
        return "an object at that URL"
    if path.is_symlink():
        return f"a link to {os.readlink(path)}"
    if path.is_dir():
        entries = sum(1 for _ in path.iterdir())
        return f"a folder of {entries} entr{'y' if entries == 1 else 'ies'}"
    return f"a file of {path.stat().st_size:,} bytes"

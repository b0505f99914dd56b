"""A store's skeleton (root and array ``zarr.json``, an empty journal), created atomically
before any brick runs, and its root document; an existing target is replaced only if it
is a haarvol store."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from haarvol.encoder.layout import JOURNAL
from haarvol.errors import FormatError, InvalidInputError
from haarvol.store.bytes import ByteStore, open_byte_store
from haarvol.store.chunks import read_group_meta
from haarvol.store.meta import ATTRIBUTE, StoreMeta, array_path
from haarvol.transform.plan import Plan, subband_keys

if TYPE_CHECKING:
    from zarr.core.buffer import Buffer


def group_document(meta: StoreMeta) -> bytes:
    """The root ``zarr.json`` of a store with ``meta``, as zarr-python writes it."""
    import zarr
    from zarr.storage import MemoryStore

    written: dict[str, Buffer] = {}
    zarr.open_group(MemoryStore(written), mode="w", attributes={ATTRIBUTE: meta.to_attrs()})
    return written["zarr.json"].to_bytes()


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
    import zarr

    group = zarr.open_group(folder, mode="w")
    group.attrs[ATTRIBUTE] = meta.to_attrs()
    for level, key in [(meta.levels, None)] + [(k, key) for k in range(1, meta.levels + 1) for key in subband_keys(3)]:
        stored = meta.stored_dtype(key)
        shape_k = full.approx_shape(level) if key is None else full.subband_shapes(level)[key]
        group.create_array(
            array_path(level, key), shape=shape_k, dtype=stored, chunks=meta.chunk_shape(level, key),
            serializer=meta.codec.zarr_serializer(), compressors=meta.codec.zarr_compressors(stored.itemsize),
            fill_value=0,
            attributes={"zigzag": key is not None and stored.kind == "u"},
        )
    open_byte_store(folder).make_dirs(f"{JOURNAL}/bricks")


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

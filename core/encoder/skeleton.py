"""A store's skeleton (root and array ``zarr.json``, an empty journal), created atomically
before any brick runs, and its root document; an existing target is replaced only if it
is a haarvol store."""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import TYPE_CHECKING

from haarvol.atomic import directory_mode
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
    if _is_empty_folder(files):
        if overwrite:
            return
        raise InvalidInputError(f"{files.url}: already exists (an empty folder); pass overwrite=True "
                                "(--overwrite) to encode into it")
    try:
        complete = read_group_meta(open_byte_store(files.url)).complete
    except (FormatError, OSError) as error:
        raise InvalidInputError(f"{files.url}: already exists and is not a haarvol store ({error}); haarvol "
                                "replaces only stores it made, so choose another path") from None
    if not overwrite:
        hint = "" if complete else " or resume=True (--resume) to finish it"
        raise InvalidInputError(f"{files.url}: already exists; pass overwrite=True (--overwrite) to replace it{hint}")


def _is_empty_folder(files: ByteStore) -> bool:
    if files.fs is not None:
        return files.fs.isdir(files.path()) and not files.fs.ls(files.path())
    path = Path(files.root)
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def create_skeleton(files: ByteStore, meta: StoreMeta, full: Plan) -> None:
    """Create the store's skeleton (root and array ``zarr.json``, an empty journal) so
    that it appears at once: built in a temporary folder beside the store and renamed
    into place (replacing an old store, which is moved aside first, then deleted). An
    object store has no rename: the array metadata is uploaded first, the root last."""
    if files.fs is not None:
        if files.exists():
            files.remove_tree("")
        with tempfile.TemporaryDirectory(prefix="haarvol-skeleton-") as folder:
            _skeleton(folder, meta, full)
            local = sorted(str(p.relative_to(folder)) for p in Path(folder).rglob("*") if p.is_file())
            for key in sorted(local, key=lambda k: k == "zarr.json"):  # the root last
                files.fs.put_file(os.path.join(folder, key), files.path(key))
        return
    target = Path(files.root)
    target.parent.mkdir(parents=True, exist_ok=True)
    for stale in target.parent.glob(f".{target.name}.*.partial"):  # left by a killed creation
        shutil.rmtree(stale, ignore_errors=True)
    temp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    os.chmod(temp, directory_mode())  # mkdtemp's 0700 is for the temporary only
    _skeleton(str(temp), meta, full)
    old = None
    if os.path.lexists(target):
        old = target.parent / f".{target.name}.{uuid.uuid4().hex}.partial"
        os.rename(target, old)
    os.rename(temp, target)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()


def _skeleton(url: str, meta: StoreMeta, full: Plan) -> None:
    import zarr

    group = zarr.open_group(url, mode="w")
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
    os.makedirs(os.path.join(url, JOURNAL, "bricks"))


def chunk_files(files: ByteStore, level: int, key: str | None) -> list[str]:
    if files.fs is not None:
        return []
    root = Path(files.path(f"{array_path(level, key)}/c"))
    return [str(p.relative_to(files.root)) for p in root.rglob("*") if p.is_file()] if root.is_dir() else []

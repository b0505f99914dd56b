"""The OME-Zarr view (:class:`~haarvol.ngff.view.NgffView`) as a read-only zarr-python v3
``Store``, so that ``zarr.open_group(store.ngff(), mode="r")`` (and ngff-zarr, ome-zarr-py)
read a store's levels in-process. Chunks are computed in a worker thread each, so that
zarr's concurrent reads of several chunks run side by side."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Iterable

from zarr.abc.store import ByteRequest, OffsetByteRequest, RangeByteRequest, Store, SuffixByteRequest
from zarr.core.buffer import Buffer, BufferPrototype, default_buffer_prototype

from haarvol.errors import InvalidInputError
from haarvol.ngff.view import NgffView

__all__ = ["NgffStore"]


def _span(size: int, byte_range: ByteRequest | None) -> tuple[int, int]:
    """``[start, stop)`` of a value of ``size`` bytes that ``byte_range`` asks for (zarr's rules:
    a range past the end is cut to it)."""
    if byte_range is None:
        return 0, size
    if isinstance(byte_range, RangeByteRequest):
        return min(byte_range.start, size), min(byte_range.end, size)
    if isinstance(byte_range, OffsetByteRequest):
        return min(byte_range.offset, size), size
    if isinstance(byte_range, SuffixByteRequest):
        return max(0, size - byte_range.suffix), size
    raise InvalidInputError(f"byte range {byte_range!r}: expected a zarr RangeByteRequest, OffsetByteRequest or "
                            "SuffixByteRequest")


class NgffStore(Store):
    """A read-only zarr ``Store`` of an OME-Zarr view: keys are the view's, nothing is written."""

    supports_writes: bool = False
    supports_deletes: bool = False
    supports_listing: bool = True

    def __init__(self, view: NgffView) -> None:
        super().__init__(read_only=True)
        self.view = view

    def __eq__(self, other: object) -> bool:
        return isinstance(other, NgffStore) and other.view is self.view

    def __hash__(self) -> int:
        return id(self.view)

    def __repr__(self) -> str:
        return f"NgffStore({self.view.name!r})"

    def with_read_only(self, read_only: bool = False) -> NgffStore:
        if not read_only:
            raise InvalidInputError(f"{self!r}: the OME-Zarr view of a store is read-only")
        return NgffStore(self.view)

    async def get(self, key: str, prototype: BufferPrototype | None = None,
                  byte_range: ByteRequest | None = None) -> Buffer | None:
        if prototype is None:
            prototype = default_buffer_prototype()
        value = await asyncio.to_thread(self.view.get, key)
        if value is None:
            return None
        start, stop = _span(len(value), byte_range)
        return prototype.buffer.from_bytes(value[start:stop])

    async def get_partial_values(self, prototype: BufferPrototype,
                                 key_ranges: Iterable[tuple[str, ByteRequest | None]]) -> list[Buffer | None]:
        return list(await asyncio.gather(*(self.get(key, prototype, span) for key, span in key_ranges)))

    async def exists(self, key: str) -> bool:
        return self.view.exists(key)

    async def set(self, key: str, value: Buffer) -> None:
        self._check_writable()

    async def delete(self, key: str) -> None:
        self._check_writable()

    async def list(self) -> AsyncIterator[str]:
        for key in self.view.keys():
            yield key

    async def list_prefix(self, prefix: str) -> AsyncIterator[str]:
        for key in self.view.keys():
            if key.startswith(prefix):
                yield key

    async def list_dir(self, prefix: str) -> AsyncIterator[str]:
        base = prefix if not prefix or prefix.endswith("/") else prefix + "/"
        seen: set[str] = set()
        for key in self.view.keys():
            if key.startswith(base):
                child = key[len(base):].split("/", 1)[0]
                if child not in seen:
                    seen.add(child)
                    yield child

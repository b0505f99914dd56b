"""A paged byte store over a file: fixed pages, an LRU cache bounded by a byte budget,
statistics, thread-safe reads, and writes with dirty-page write-back.

This is haarvol's counterpart of the Vistools paged 1-D array: every byte of a volume
file is reached through it, so memory stays within the budget however large the file.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

from haarvol.errors import FormatError, InvalidInputError

__all__ = ["PositionalFile", "LocalFile", "MemoryFile", "PagedFile", "PageStats", "default_budget"]

DEFAULT_PAGE_SIZE = 1 << 20


def default_budget() -> int:
    """An eighth of physical memory, at least 64 MiB and at most 4 GiB."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    return int(min(max(total // 8, 64 << 20), 4 << 30))


@runtime_checkable
class PositionalFile(Protocol):
    """Anything with positional reads (and, if writable, writes) and a size."""

    name: str

    def size(self) -> int: ...

    def read_at(self, offset: int, length: int) -> bytes: ...

    def write_at(self, offset: int, data: bytes | bytearray | memoryview) -> None: ...

    def close(self) -> None: ...


class LocalFile:
    """A local file with ``os.pread``/``os.pwrite`` (no shared file position: thread-safe)."""

    def __init__(self, path: str | Path, mode: str = "r") -> None:
        if mode not in ("r", "r+", "w"):
            raise InvalidInputError(f"mode must be 'r', 'r+' or 'w', got {mode!r}")
        self.name = str(path)
        flags = {"r": os.O_RDONLY, "r+": os.O_RDWR, "w": os.O_RDWR | os.O_CREAT | os.O_TRUNC}[mode]
        try:
            self._fd = os.open(self.name, flags | getattr(os, "O_BINARY", 0), 0o644)
        except OSError as exc:
            raise FormatError(f"{self.name}: cannot open ({exc.strerror})") from exc
        self.writable = mode != "r"

    def size(self) -> int:
        return os.fstat(self._fd).st_size

    def read_at(self, offset: int, length: int) -> bytes:
        return os.pread(self._fd, length, offset)

    def write_at(self, offset: int, data: bytes | bytearray | memoryview) -> None:
        view = memoryview(data)
        while view:
            written = os.pwrite(self._fd, view, offset)
            view, offset = view[written:], offset + written

    def truncate(self, size: int) -> None:
        os.ftruncate(self._fd, size)

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass
class PageStats:
    """Cache counters: page hits and misses, bytes read from and written to the file."""

    hits: int = 0
    misses: int = 0
    evictions: int = 0
    bytes_read: int = 0
    bytes_written: int = 0


class PagedFile:
    """Byte ranges of a :class:`PositionalFile` through an LRU page cache.

    ``budget`` bounds the bytes held in cached pages (at least one page is kept); the
    page size defaults to 1 MiB, smaller when the budget is under four pages. Reads
    and writes touch only the pages covering the range; dirty pages are written back
    when evicted and on :meth:`flush`.
    """

    def __init__(self, file: PositionalFile, *, page_size: int | None = None, budget: int | None = None) -> None:
        budget = default_budget() if budget is None else int(budget)
        if page_size is None:  # 1 MiB, or smaller so that a small budget still holds four pages
            page_size = max(512, min(DEFAULT_PAGE_SIZE, 1 << max(0, (budget // 4).bit_length() - 1)))
        if page_size < 512 or page_size & (page_size - 1):
            raise InvalidInputError(f"page_size must be a power of two >= 512, got {page_size}")
        if budget < page_size:
            raise InvalidInputError(f"budget {budget} is smaller than one page ({page_size} bytes)")
        self.file = file
        self.page_size = page_size
        self.budget = budget
        self.stats = PageStats()
        self._max_pages = budget // page_size
        self._pages: OrderedDict[int, bytearray] = OrderedDict()
        self._dirty: set[int] = set()
        self._lock = threading.RLock()
        self._size = file.size()
        self._disk_size = self._size  # bytes the file holds on disk (grows on write-back)

    @property
    def size(self) -> int:
        """Logical size in bytes, including writes not yet flushed."""
        return self._size

    @property
    def cached_bytes(self) -> int:
        return len(self._pages) * self.page_size

    def read(self, offset: int, length: int) -> bytes:
        """Exactly ``length`` bytes at ``offset``; a range past the end raises FormatError."""
        if offset < 0 or length < 0:
            raise InvalidInputError(f"negative offset or length: {offset}, {length}")
        if offset + length > self._size:
            raise FormatError(
                f"{self.file.name}: read of {length} bytes at offset {offset} passes the end "
                f"of the file ({self._size} bytes)"
            )
        if length == 0:
            return b""
        out = bytearray(length)
        first, last = offset // self.page_size, (offset + length - 1) // self.page_size
        for index in range(first, last + 1):
            page = self._page(index)
            start = index * self.page_size
            lo, hi = max(offset, start), min(offset + length, start + len(page))
            out[lo - offset : hi - offset] = page[lo - start : hi - start]
        return bytes(out)

    def write(self, offset: int, data: bytes | bytearray | memoryview) -> None:
        """Write ``data`` at ``offset`` into cached pages (extending the file if needed)."""
        view = memoryview(data).cast("B")
        if offset < 0:
            raise InvalidInputError(f"negative offset {offset}")
        end = offset + len(view)
        with self._lock:
            position = offset
            while position < end:
                index = position // self.page_size
                start = index * self.page_size
                page = self._page(index, for_write=True, need=min(end, start + self.page_size) - start)
                hi = min(end, start + self.page_size)
                page[position - start : hi - start] = view[position - offset : hi - offset]
                self._dirty.add(index)
                position = hi
            self._size = max(self._size, end)

    def flush(self) -> None:
        """Write every dirty page back to the file."""
        with self._lock:
            for index in sorted(self._dirty):
                self._write_back(index)
            self._dirty.clear()

    def close(self) -> None:
        self.flush()
        self.file.close()

    def __enter__(self) -> PagedFile:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _page(self, index: int, *, for_write: bool = False, need: int = 0) -> bytearray:
        with self._lock:
            page = self._pages.get(index)
            if page is not None:
                self._pages.move_to_end(index)
                self.stats.hits += 1
                if for_write and len(page) < need:
                    page.extend(bytes(need - len(page)))
                return page
            self.stats.misses += 1
            # make room first, so the budget holds even while a dirty page is written back
            while len(self._pages) >= self._max_pages:
                old = next(iter(self._pages))
                if old in self._dirty:
                    self._write_back(old)
                    self._dirty.discard(old)
                del self._pages[old]
                self.stats.evictions += 1
            start = index * self.page_size
            on_disk = max(0, min(self.page_size, self._disk_size - start))
            page = bytearray(self.file.read_at(start, on_disk)) if on_disk else bytearray()
            self.stats.bytes_read += len(page)
            if len(page) < on_disk:
                raise FormatError(
                    f"{self.file.name}: page at offset {start}: read {len(page)} bytes, expected {on_disk} "
                    "(the file was truncated)"
                )
            # bytes past what is on disk but inside the logical size were never written: zeros
            logical = max(0, min(self.page_size, self._size - start))
            if len(page) < max(logical, need if for_write else 0):
                page.extend(bytes(max(logical, need if for_write else 0) - len(page)))
            self._pages[index] = page
            return page

    def _write_back(self, index: int) -> None:
        page = self._pages[index]
        self.file.write_at(index * self.page_size, page)
        self.stats.bytes_written += len(page)
        self._disk_size = max(self._disk_size, index * self.page_size + len(page))


class MemoryFile:
    """Bytes in memory behind the :class:`PositionalFile` interface (read-only)."""

    writable = False

    def __init__(self, data: bytes, name: str) -> None:
        self._data = memoryview(data)
        self.name = name

    def size(self) -> int:
        return len(self._data)

    def read_at(self, offset: int, length: int) -> bytes:
        return bytes(self._data[offset : offset + length])

    def write_at(self, offset: int, data: bytes | bytearray | memoryview) -> None:
        raise InvalidInputError(f"{self.name}: an in-memory file is read-only")

    def close(self) -> None:
        pass

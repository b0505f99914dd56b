"""A paged byte store over a file: fixed pages, an LRU cache bounded by a byte budget,
statistics, thread-safe reads, and writes with dirty-page write-back.

This is haarvol's counterpart of the Vistools paged 1-D array: every byte of a volume
file is reached through it, so memory stays within the budget however large the file.
A box of voxels is read with :meth:`PagedFile.gather`, which copies only the runs of bytes
the box needs and, when the cache cannot hold the file, reads them from the file straight into
the box (from a local file in C, one ``pread`` per range of runs);
:func:`c_order` is the cache-blocked copy of such a box into C order. Both are done in C
(``haarvol.volume._paged``) where it is built, else by the numpy versions here.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, InvalidInputError

try:
    import haarvol.volume._paged as _native
except ImportError:  # not built (no C compiler): the numpy versions below
    _native = None

__all__ = ["PositionalFile", "LocalFile", "MemoryFile", "PagedFile", "PageStats", "default_budget", "c_order",
           "native_copies_available"]

DEFAULT_PAGE_SIZE = 1 << 20
# at most this many pages are read straight into a box under the lock at once, so that a
# long read does not hold other threads' reads back for long
DIRECT_PAGES = 32


def default_budget() -> int:
    """An eighth of physical memory, at least 64 MiB and at most 4 GiB."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        total = 8 << 30
    return int(min(max(total // 8, 64 << 20), 4 << 30))


@runtime_checkable
class PositionalFile(Protocol):
    """Anything with positional reads (and, if writable, writes) and a size. A file may also
    have ``read_into(offset, buffer) -> count`` (:class:`LocalFile`, :class:`MemoryFile` do):
    :class:`PagedFile` then reads pages, and whole pages a box needs, without a copy; and
    ``fileno()`` (:class:`LocalFile`): a box's runs are then read from it in C."""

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

    def fileno(self) -> int:
        return self._fd

    def read_at(self, offset: int, length: int) -> bytes:
        return os.pread(self._fd, length, offset)

    def read_into(self, offset: int, buffer: memoryview) -> int:
        done = 0
        while done < len(buffer):  # pread may return less than asked (signals, very large reads)
            count = os.preadv(self._fd, [buffer[done:]], offset + done)
            if count == 0:
                break
            done += count
        return done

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
        self._read_range(offset, memoryview(out), direct=False)
        return bytes(out)

    def gather(self, offset: int, shape: tuple[int, int, int], strides: tuple[int, int], out: NDArray[Any]) -> None:
        """Fill ``out`` (C-contiguous, ``planes * rows * run`` bytes for ``shape`` ``(planes, rows,
        run)``) with a box of runs: run ``(i, j)`` is the ``run`` bytes at ``offset + i * strides[0]
        + j * strides[1]``. Only those bytes are copied out of the pages. When the budget is
        smaller than the file, what the cache does not hold is read from the file straight into
        ``out`` and not cached (a slab streams past the cache instead of evicting it): whole pages
        of a long run; the runs of a local file in C (:meth:`_gather_file`); else the bytes of each
        page that the box spans. A box past the end raises FormatError."""
        planes, rows, run = shape
        plane_stride, row_stride = strides
        if not out.flags.c_contiguous:
            raise InvalidInputError("gather: out must be C-contiguous")
        target = out.data.cast("B")
        if len(target) != planes * rows * run:
            raise InvalidInputError(f"gather: out holds {len(target)} bytes, the box {planes * rows * run}")
        if len(target) == 0:
            return
        # adjacent runs are one run: whole rows of a plane, then whole planes
        if rows == 1 or row_stride == run:
            run, rows = run * rows, 1
            row_stride = run
        if planes == 1 or (rows == 1 and plane_stride == run):
            run, planes = run * planes, 1
            plane_stride = (rows - 1) * row_stride + run
        if plane_stride <= 0 or row_stride <= 0:
            raise InvalidInputError(f"gather: strides must be positive, got {strides}")
        end = offset + (planes - 1) * plane_stride + (rows - 1) * row_stride + run
        if offset < 0 or end > self._size:
            raise FormatError(
                f"{self.file.name}: read of a box of {len(target)} bytes at offsets {offset}..{end} passes the end "
                f"of the file ({self._size} bytes)"
            )
        if run >= self.page_size:  # long runs: each is a range, read into place
            for i in range(planes):
                for j in range(rows):
                    at = (i * rows + j) * run
                    self._read_range(offset + i * plane_stride + j * row_stride, target[at : at + run],
                                     direct=self._streams())
            return
        if self._gather_file(offset, (planes, rows, run), (plane_stride, row_stride), end, target):
            return
        gather_page = _native.gather_page if _native is not None else gather_page_numpy
        # a cache that cannot hold the file would mostly miss: then a page it lacks is not read
        # whole, only the bytes of it that the box spans, into a scratch buffer
        read_into = getattr(self.file, "read_into", None) if self._streams() else None
        scratch = memoryview(bytearray(self.page_size)) if read_into is not None else None
        for index, lo, hi in self._pages_of(offset, planes, rows, run, plane_stride, row_stride):
            if scratch is not None and self._read_uncached(index, lo, scratch[: hi - lo]):
                gather_page(scratch[: hi - lo], lo, offset, planes, rows, run, plane_stride, row_stride, target)
            else:
                gather_page(self._page(index), index * self.page_size, offset, planes, rows, run, plane_stride,
                            row_stride, target)

    def _gather_file(self, offset: int, shape: tuple[int, int, int], strides: tuple[int, int], end: int,
                     target: memoryview) -> bool:
        """:meth:`gather` by ``haarvol.volume._paged.gather_file``: the runs read from the file
        descriptor into ``target``, one ``pread`` per range of runs (gaps of up to 16 KiB read
        with them), with no Python per page. Taken where it is built, the file has
        ``fileno()``, the cache cannot hold the file (pages read whole would mostly be dropped
        unused), the runs are in file order and the box holds no byte the file lacks or the cache
        holds newer (a dirty page): False where it is not."""
        planes, rows, run = shape
        plane_stride, row_stride = strides
        fileno = getattr(self.file, "fileno", None)
        if (fileno is None or getattr(_native, "gather_file", None) is None or not self._streams()
                or row_stride < run or plane_stride < (rows - 1) * row_stride + run):
            return False
        first, last = offset // self.page_size, (end - 1) // self.page_size
        writable = getattr(self.file, "writable", True)
        with self._lock:
            clean = end <= self._disk_size and not any(first <= index <= last for index in self._dirty)
            if clean and writable:  # a dirty page could be written back meanwhile: read under the lock
                self._read_runs(fileno(), offset, shape, strides, target)
                return True
        if clean:  # nothing writes the file: other threads' reads go on meanwhile
            self._read_runs(fileno(), offset, shape, strides, target)
        return clean

    def _read_runs(self, fd: int, offset: int, shape: tuple[int, int, int], strides: tuple[int, int],
                   target: memoryview) -> None:
        """The C read of :meth:`_gather_file`, counted in :attr:`stats`; FormatError where the file
        ends before the box (truncated since it was opened)."""
        count, pages, short = _native.gather_file(fd, offset, *shape, *strides, target, self.page_size)
        with self._lock:
            self.stats.misses += pages
            self.stats.bytes_read += count
        if short is not None:
            at, expected, found = short
            raise FormatError(f"{self.file.name}: read at offset {at}: {found} bytes, expected {expected} "
                              "(the file was truncated)")

    def _streams(self) -> bool:
        """Whether the cache is smaller than the file (reads of what it lacks then bypass it)."""
        return self._max_pages * self.page_size < self._size

    def _pages_of(self, offset: int, planes: int, rows: int, run: int, plane_stride: int, row_stride: int
                  ) -> list[tuple[int, int, int]]:
        """The pages holding a byte of a box's runs, in order, each with the file offsets
        ``[lo, hi)`` of the bytes of it that the box spans."""
        size = self.page_size
        span = (rows - 1) * row_stride + run
        if row_stride - run < size:  # no page fits between two runs: a plane touches every page it spans
            firsts = [offset + i * plane_stride for i in range(planes)]
            length = span
        else:
            firsts = [offset + i * plane_stride + j * row_stride for i in range(planes) for j in range(rows)]
            length = run
        pages: list[tuple[int, int, int]] = []
        for first in firsts:
            last = first + length
            for index in range(first // size, (last - 1) // size + 1):
                lo, hi = max(first, index * size), min(last, (index + 1) * size)
                if pages and pages[-1][0] == index:
                    lo = pages[-1][1]
                    pages.pop()
                pages.append((index, lo, hi))
        return pages

    def _read_uncached(self, index: int, offset: int, target: memoryview) -> bool:
        """Read the bytes at ``offset`` of page ``index`` into ``target`` from the file, unless the
        cache holds the page (its copy may be newer) or they pass what is on disk: False then."""
        with self._lock:
            if index in self._pages or offset + len(target) > self._disk_size:
                return False
            count = self.file.read_into(offset, target)  # type: ignore[attr-defined]
            if count != len(target):
                raise FormatError(f"{self.file.name}: read at offset {offset}: {count} bytes, expected "
                                  f"{len(target)} (the file was truncated)")
            self.stats.misses += 1
            self.stats.bytes_read += count
            return True

    def _read_range(self, offset: int, target: memoryview, *, direct: bool) -> None:
        """Copy the ``len(target)`` bytes at ``offset`` into ``target``; ``direct``: whole pages
        not cached are read from the file into ``target`` (where the file has ``read_into``)."""
        size = self.page_size
        end = offset + len(target)
        read_into = getattr(self.file, "read_into", None) if direct else None
        index = offset // size
        while index * size < end:
            start = index * size
            if read_into is not None and offset <= start and start + size <= min(end, self._disk_size):
                with self._lock:
                    stop = index
                    while (stop - index < DIRECT_PAGES and (stop + 1) * size <= min(end, self._disk_size)
                           and stop not in self._pages):
                        stop += 1
                    if stop > index:
                        length = (stop - index) * size
                        count = read_into(start, target[start - offset : start - offset + length])
                        if count != length:
                            raise FormatError(f"{self.file.name}: read at offset {start}: {count} bytes, expected "
                                              f"{length} (the file was truncated)")
                        self.stats.misses += stop - index
                        self.stats.bytes_read += length
                        index = stop
                        continue
            page = self._page(index)
            lo, hi = max(offset, start), min(end, start + len(page))
            target[lo - offset : hi - offset] = memoryview(page)[lo - start : hi - start]
            index += 1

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
            page = self._read_page(start, on_disk)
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

    def _read_page(self, start: int, length: int) -> bytearray:
        read_into = getattr(self.file, "read_into", None)
        if read_into is None:
            return bytearray(self.file.read_at(start, length))
        page = bytearray(length)
        del page[read_into(start, memoryview(page)) :]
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

    def read_into(self, offset: int, buffer: memoryview) -> int:
        part = self._data[offset : offset + len(buffer)]
        buffer[: len(part)] = part
        return len(part)

    def write_at(self, offset: int, data: bytes | bytearray | memoryview) -> None:
        raise InvalidInputError(f"{self.name}: an in-memory file is read-only")

    def close(self) -> None:
        pass


def gather_page_numpy(page: bytes | bytearray | memoryview, page_start: int, base: int, planes: int, rows: int,
                      run: int, plane_stride: int, row_stride: int, out: memoryview) -> None:
    """What ``haarvol.volume._paged.gather_page`` does: copy the parts of a box's runs
    (:meth:`PagedFile.gather`) that lie in the page at ``page_start`` into ``out``."""
    lo, hi = page_start, page_start + len(page)
    span = (rows - 1) * row_stride + run
    src = np.frombuffer(page, np.uint8)
    dst = np.frombuffer(out, np.uint8).reshape(planes, rows, run)
    for i in range(max(0, (lo - base - span) // plane_stride + 1), min(planes, -((base - hi) // plane_stride))):
        plane = base + i * plane_stride
        j0, j1 = max(0, (lo - plane - run) // row_stride + 1), min(rows, -((plane - hi) // row_stride))
        # the rows wholly in the page in one strided copy; the one or two it cuts, by slices
        full0, full1 = max(j0, -((plane - lo) // row_stride)), min(j1, (hi - run - plane) // row_stride + 1)
        if full1 > full0:
            first = plane + full0 * row_stride - lo
            dst[i, full0:full1] = np.lib.stride_tricks.as_strided(
                src[first:], (full1 - full0, run), (row_stride, 1), writeable=False)
        for j in [*range(j0, min(full0, j1)), *range(max(full0, full1, j0), j1)]:
            start = plane + j * row_stride
            a, b = max(start, lo), min(start + run, hi)
            dst[i, j, a - start : b - start] = src[a - lo : b - lo]


def native_copies_available() -> bool:
    """Whether the C versions of the gather and of :func:`c_order` are built here."""
    return _native is not None


def c_order(array: NDArray[Any]) -> NDArray[Any]:
    """A C-ordered copy of ``array``, as ``array.copy()``; a view whose axes are not in C order
    (a file-order box seen in ``(z, y, x)``) is copied by a cache-blocked transpose."""
    out = np.empty(array.shape, array.dtype)
    if _native is not None and array.ndim <= 4 and array.dtype.kind in "biufc" and not array.flags.c_contiguous:
        _native.copy(array, out)
    else:
        np.copyto(out, array)
    return out

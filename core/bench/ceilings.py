"""Section 0: the ceilings: how fast the plain steps every operation is made of run on
their own, on the same bytes, in the same run: a memory copy, ``numpy.load`` and a
file-order read of the raw source, the store codec's compress and decompress of the
store's own coefficient chunks (one thread and all usable cores), the compiled Haar
kernel alone and crc32c. Later sections divide their figures by the ceiling that bounds
each row (:meth:`~haarvol.bench.report.Context.bound`), so the gap stays in view."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.machine import Load, usable_cpus
from haarvol.bench.report import Context, Section, Table, Volume, best_of
from haarvol.codecs.blosc import StoreCodec
from haarvol.store.checksum import crc32c
from haarvol.store.chunks import decode_stored_chunk
from haarvol.store.meta import ArrayMeta
from haarvol.transform.plan import plan

__all__ = ["run", "store_chunks", "CEILINGS", "MEMCPY", "NP_LOAD", "FILE_READ", "COMPRESS_1", "COMPRESS_ALL",
           "DECOMPRESS_1", "DECOMPRESS_ALL", "KERNEL_FORWARD", "KERNEL_INVERSE", "KERNEL_FORWARD_32",
           "KERNEL_INVERSE_32", "CRC32C"]

MEMCPY = "memcpy"
NP_LOAD = "numpy.load (warm)"
FILE_READ = "file-order read"
COMPRESS_1 = "codec compress, 1 thread"
COMPRESS_ALL = "codec compress, all cores"
DECOMPRESS_1 = "codec decompress, 1 thread"
DECOMPRESS_ALL = "codec decompress, all cores"
KERNEL_FORWARD = "C kernel forward"
KERNEL_INVERSE = "C kernel inverse"
KERNEL_FORWARD_32 = "C kernel forward, int32"
KERNEL_INVERSE_32 = "C kernel inverse, int32"
CRC32C = "crc32c"
CEILINGS = (MEMCPY, NP_LOAD, FILE_READ, COMPRESS_1, COMPRESS_ALL, DECOMPRESS_1, DECOMPRESS_ALL, KERNEL_FORWARD,
            KERNEL_INVERSE, KERNEL_FORWARD_32, KERNEL_INVERSE_32, CRC32C)
REPEAT = 3

Chunk = tuple[str, ArrayMeta, bytes]   # a stored chunk: its key in the store, its array's metadata, its bytes


def store_chunks(store: Path) -> list[Chunk]:
    """Every stored chunk of every array of the store folder, in key order."""
    chunks: list[Chunk] = []
    for meta in sorted(store.rglob("zarr.json")):
        document = json.loads(meta.read_text())
        if document.get("node_type") != "array":
            continue
        info = ArrayMeta.from_document(document, str(meta))
        for file in sorted((meta.parent / "c").rglob("*")):
            if file.is_file():
                chunks.append((file.relative_to(store).as_posix(), info, file.read_bytes()))
    return chunks


def _memcpy(x: NDArray[Any]) -> Callable[[], Any]:
    out = np.empty_like(x)
    np.copyto(out, x)   # fault the pages in, untimed
    return partial(np.copyto, out, x)


def _file_read(path: Path) -> Callable[[], Any]:
    """The whole file read in file order into a preallocated, pre-faulted buffer: the
    least any reader of it costs (the page cache warm)."""
    view = np.ones(path.stat().st_size, np.uint8).data

    def read() -> None:
        with open(path, "rb", buffering=0) as handle:
            done = 0
            while done < len(view):
                got = handle.readinto(view[done:])
                if not got:
                    raise AssertionError(f"{path}: ended after {done} of {len(view)} bytes")
                done += got
    read()   # warm the page cache
    return read


def _compressing(arrays: list[NDArray[Any]], threads: int) -> Callable[[], list[bytes]]:
    codec = StoreCodec()
    return _with_threads(threads, lambda: [codec.encode_chunk(a) for a in arrays])


def _decompressing(frames: list[bytes], arrays: list[NDArray[Any]], threads: int) -> Callable[[], Any]:
    codec = StoreCodec()
    return _with_threads(threads, lambda: [codec.decode_chunk(f, a.shape, a.dtype, "ceilings")
                                           for f, a in zip(frames, arrays)])


def _with_threads(threads: int, fn: Callable[[], Any]) -> Callable[[], Any]:
    """``fn`` with Blosc's own thread count set to ``threads`` (numcodecs splits each
    chunk into blocks across them when called from the main thread), restored after."""
    from numcodecs import blosc

    def call() -> Any:
        before = blosc.set_nthreads(threads)
        try:
            return fn()
        finally:
            blosc.set_nthreads(before)
    return call


def _kernel_cycles(x: NDArray[Any]) -> tuple[Callable[[], Any], Callable[[], Any]] | None:
    """One lossless forward and one inverse Haar cycle of the compiled kernel on the
    C-contiguous 3-D ``x``, into preallocated, pre-faulted outputs (the round trip
    checked); None where the kernel is not built or does not take ``x``'s dtype."""
    # the kernel itself, not haarvol.forward: the public call allocates its outputs,
    # whose first-touch page faults would be timed with it
    from haarvol.transform.haar import _kernel_code, compiled_kernel_available

    p = plan(x.shape, 1, x.dtype)
    code = _kernel_code(p)
    if not compiled_kernel_available() or code is None:
        return None
    from haarvol.transform import _kernel
    approx = np.ones(p.approx_shape(1), p.approx_dtype)
    bands = tuple(np.ones(shape, p.detail_dtype) for shape in p.subband_shapes(1).values())
    back = np.ones_like(x)
    shape = (*x.shape, 1)
    forward = partial(_kernel.forward_cycle, code, shape, x, approx, bands)
    inverse = partial(_kernel.inverse_cycle, code, shape, approx, bands, back)
    forward()
    inverse()
    if not np.array_equal(back, x):
        raise AssertionError(f"the compiled kernel's round trip of a {x.dtype} {x.shape} volume is not exact")
    return forward, inverse


def measure(ctx: Context, volume: Volume) -> tuple[Table, dict[str, float]]:
    """Every ceiling of one volume: the table and MB/s of source bytes by name."""
    source = Path(volume.source)
    cores = usable_cpus()
    x = np.ascontiguousarray(volume.data)
    chunks = store_chunks(ctx.store(volume))
    arrays = [decode_stored_chunk(raw, info, key) for key, info, raw in chunks]
    coefficients = sum(a.nbytes for a in arrays)
    frames = _compressing(arrays, 1)()
    data = x.tobytes()
    file_bytes = source.stat().st_size
    np.load(source)   # warm the page cache
    # (ceiling, threads, what it does, the bytes it handles, the call; None: cannot run here)
    timed: list[tuple[str, int, str, int, Callable[[], Any] | None]] = [
        (MEMCPY, 1, "`numpy.copyto` of the voxels into a preallocated, pre-faulted array", x.nbytes, _memcpy(x)),
        (NP_LOAD, 1, f"`numpy.load` of `{source.name}`, page cache warm", file_bytes, partial(np.load, source)),
        (FILE_READ, 1, f"`{source.name}` read whole in file order (`readinto` a pre-faulted buffer)", file_bytes,
         _file_read(source)),
    ]
    for label, threads in ((COMPRESS_1, 1), (COMPRESS_ALL, cores)):
        timed.append((label, threads, f"`StoreCodec().encode_chunk` of the store's {len(arrays)} coefficient "
                                      "chunks, one after another", coefficients, _compressing(arrays, threads)))
    for label, threads in ((DECOMPRESS_1, 1), (DECOMPRESS_ALL, cores)):
        timed.append((label, threads, "`StoreCodec().decode_chunk` of the same chunks' Blosc frames", coefficients,
                      _decompressing(frames, arrays, threads)))
    for (fwd, inv), y in (((KERNEL_FORWARD, KERNEL_INVERSE), x),
                          ((KERNEL_FORWARD_32, KERNEL_INVERSE_32), x.astype(np.int32))):
        cycles = _kernel_cycles(y)
        what = f"one lossless cycle of the {y.dtype} voxels, outputs preallocated"
        timed += [(fwd, 1, f"`forward_cycle`: {what}", y.nbytes, cycles and cycles[0]),
                  (inv, 1, f"`inverse_cycle`: {what}", y.nbytes, cycles and cycles[1])]
    timed.append((CRC32C, 1, "`haarvol.store.checksum.crc32c` of the voxels' bytes", len(data),
                  partial(crc32c, data)))
    table = Table(["ceiling", "threads", "what", "bytes handled", "ms", "MB/s"])
    found: dict[str, float] = {}
    for label, threads, what, handled, fn in timed:
        if fn is None:
            table.add(label, threads, "compiled kernel: not built in this installation", handled, None, None)
            continue
        seconds = best_of(fn, REPEAT)
        found[label] = x.nbytes / seconds / 1e6
        table.add(label, threads, what, handled, seconds * 1e3, found[label])
    table.ratio("MB/s", MEMCPY)
    return table, found


def run(ctx: Context) -> Section:
    section = Section("0. Ceilings")
    load = Load()
    t0 = time.perf_counter()
    section.text(
        "What bounds every operation below, measured on each volume's own bytes in this run: a memory copy, "
        "`numpy.load` and a file-order read of the raw source (`.npy`, page cache warm), the store codec "
        f"(`{StoreCodec()!r}`, the default) compressing and decompressing the coefficient chunks of the volume's "
        "default store (every chunk decoded from the store first, padding included) with Blosc's own threads set "
        f"to 1 and to every usable core ({usable_cpus()} here; `numcodecs.blosc.set_nthreads`, chunk after "
        "chunk from the main thread), the compiled Haar kernel alone (one lossless cycle forward and back, "
        "round trip checked, on the voxels and on an int32 copy of them) and crc32c of the voxels' bytes. "
        "MB/s = the volume's source bytes ÷ 10⁶ ÷ seconds, whatever bytes the step handles (the store's chunks "
        "hold the coefficients in wider types, and the edge chunks' padding); best of "
        f"{REPEAT} (a ceiling: other load only slows it), wall time, the garbage collector off, inputs built and "
        "pages faulted in beforehand. Later tables give each row's throughput in a "
        "*÷ ceiling* column as a multiple of the ceiling named there (voxels per second against voxels per "
        "second, the row's volume's ceilings unless it names another).",
        "")
    for volume in ctx.volumes:
        ctx.log(f"[0] {volume.name}")
        table, found = measure(ctx, volume)
        ctx.ceilings[volume.name] = found
        section.table(f"{volume.name}: {volume.data.nbytes:,} bytes of {volume.data.dtype}", table)
    section.text(load.line(time.perf_counter() - t0), "")
    return section

"""The child process of the time-bounded random fuzz (test_fuzz_random.py): reads inputs
``(target, bytes)`` on stdin, feeds each to its parser, answers on stdout.

Run as a script (``python fuzz_worker.py FOLDER``), in its own interpreter, so that the
parent can bound each input's time (it kills a worker that does not answer) and its
memory: once the parsers are imported and warmed up, the address space is capped with
``RLIMIT_AS`` at its size then plus :data:`HEADROOM`, so that an input that makes a parser
allocate past it fails with a ``MemoryError`` instead of taking the machine's memory.

Frames, both ways: a 4-byte little-endian length, then a pickle. An answer is
``(outcome, detail)``: ``"ok"`` (parsed, and read where the target reads), ``"error"``
(a :class:`HaarvolError`: the message) or ``"crash"`` (anything else: the traceback).
"""

from __future__ import annotations

import itertools
import pickle
import resource
import struct
import sys
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

HEADROOM = 1 << 30  # bytes of address space an input may make the worker map beyond its warm size
READ_LIMIT = 16 << 20  # a volume this small (as its header declares) is read whole; larger: a corner
BUDGET = 4 << 20  # the memory budget the readers get


def _read_volume(source: Any) -> None:
    """Read all of a small source, or a corner of a large one (a reader's job: bounded by the file)."""
    from haarvol.volume.source import VolumeProxy

    volume = VolumeProxy(source)
    try:
        nbytes = int(np.prod(volume.shape, dtype=np.float64) * volume.dtype.itemsize)
        data = volume[...] if nbytes <= READ_LIMIT else volume[:2, :2, :2]
        assert data.dtype == volume.dtype, (data.dtype, volume.dtype)
    finally:
        source.close()


def nifti(path: Path) -> None:
    from haarvol.io.sources.nifti import open_nifti

    _read_volume(open_nifti(path, budget=BUDGET))


def tiff(path: Path) -> None:
    from haarvol.io.sources.tiff import open_tiff_stack

    _read_volume(open_tiff_stack(path, budget=BUDGET))


def dicom(path: Path) -> None:
    from haarvol.io.sources.dicom import open_dicom_series

    _read_volume(open_dicom_series(path, budget=BUDGET))


def vol(path: Path) -> None:
    from haarvol.io.sources.vol import open_vol

    _read_volume(open_vol(path, budget=1 << 16))


def root(path: Path) -> None:
    """The root zarr.json, parsed as a reader does (its checksum, then every field)."""
    from haarvol.store.bytes import ByteStore
    from haarvol.store.chunks import read_group_meta

    meta = read_group_meta(ByteStore(str(path.parent)))
    meta.to_attrs()
    for level in range(meta.levels + 1):
        meta.plan.approx_shape(level)


def array(path: Path) -> None:
    """An array zarr.json: its metadata, then its manifest; each of its first 64 chunks'
    entries passes bytes of its size and trailer, and refuses a 2-byte body."""
    from haarvol.errors import FormatError
    from haarvol.store.chunks import parse_json
    from haarvol.store.manifest import Manifest
    from haarvol.store.meta import ArrayMeta

    where = str(path)
    document = parse_json(path.read_bytes(), where)
    info = ArrayMeta.from_document(document, where)
    manifest = Manifest.from_document(document, info, "approx", "fuzz", where)
    for index in itertools.islice(itertools.product(*(range(n) for n in manifest.grid)), 64):
        entry = manifest.entries[int(np.ravel_multi_index(index, manifest.grid))]
        size = int(entry["size"])
        if 4 <= size <= 1 << 16:
            manifest.check(index, bytes(size - 4) + int(entry["crc32c"]).to_bytes(4, "little"), where)
        try:
            manifest.check(index, b"xy", where)
        except FormatError:
            continue
        raise AssertionError(f"{where}: chunk {index}: a 2-byte body passed an entry of {size} bytes")


TARGETS: dict[str, tuple[str, Callable[[Path], None]]] = {
    "nifti": ("fuzz.nii", nifti), "nifti-gz": ("fuzz.nii.gz", nifti), "tiff": ("fuzz.tif", tiff),
    "dicom": ("fuzz.dcm", dicom), "vol-file": ("fuzz.vols", vol), "root": ("zarr.json", root),
    "array": ("zarr.json", array), "manifest": ("zarr.json", array),
}


def run(target: str, raw: bytes, folder: Path) -> tuple[str, str]:
    """One input: ``("ok" | "error" | "crash", detail)``."""
    from haarvol.errors import HaarvolError

    name, parse = TARGETS[target]
    where = folder / target
    where.mkdir(exist_ok=True)
    path = where / name
    path.write_bytes(raw)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            parse(path)
    except HaarvolError as exc:
        return "error", str(exc)[:500]
    except BaseException:  # what the fuzz looks for: the parent saves the input
        return "crash", traceback.format_exc()[-4000:]
    return "ok", ""


def _frame(stream: BinaryIO) -> Any:
    head = stream.read(4)
    if len(head) < 4:
        return None
    return pickle.loads(stream.read(struct.unpack("<I", head)[0]))


def _send(stream: BinaryIO, value: Any) -> None:
    body = pickle.dumps(value)
    stream.write(struct.pack("<I", len(body)) + body)
    stream.flush()


def _vm_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmSize in /proc/self/status")


def main() -> None:
    folder = Path(sys.argv[1])
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # a parser that prints must not break the frames
    warm = _frame(stdin)  # one valid seed per target: imports and first-time caches before the cap
    for target, raw in warm:
        run(target, raw, folder)
    limit = _vm_bytes() + HEADROOM
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    _send(stdout, ("ready", str(limit)))
    while (item := _frame(stdin)) is not None:
        outcome = run(*item, folder)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        _send(stdout, (*outcome, peak))


if __name__ == "__main__":
    main()

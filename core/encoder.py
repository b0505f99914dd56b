"""The brick encoder: source -> Haar store, out-of-core, serially or on Dask.

With ``L`` levels the transform is local to ``2**L``-aligned blocks, so the volume is cut
into bricks of ``S = 2**L * m`` voxels per axis; each brick is transformed on its own
(bit-identical to the whole-volume transform) and its share of every fine level is
exactly one chunk, written by whoever encoded the brick. Levels whose share per brick
would be smaller than :data:`MIN_FINE_CHUNK` are "coarse": bricks return those
(small) coefficients and the coordinator writes them, so no two writers ever touch
one chunk. The error of every level against the full-resolution data is summed per
brick, in brick order, so serial and distributed runs write identical stores.

Crash safety (``docs/FORMAT.md``, "Interrupted encodes"): the store appears atomically
with ``complete=false``; every finished brick is recorded in a journal inside the store
(:data:`JOURNAL`) after its chunks are synced; ``resume=True`` encodes only the bricks the
journal lacks. The root ``zarr.json`` saying ``complete=true``, written last through a
temporary name, is the commit point: no reader sees a level before all chunks are written.
"""

from __future__ import annotations

import io
import math
import os
import shutil
import tempfile
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .atomic import atomic_path, directory_mode
from .coefcodec import prediction, predicts
from .errors import FormatError, InvalidInputError, MissingDependencyError
from .haar import decompose, inverse, to_work_domain
from .metrics import ErrorSums, level_error_sums
from .paged import default_budget
from .plan import MODES, max_levels, plan, subband_keys
from .quantize import EXCEPTION_CHUNK, EXCEPTIONS_PATH, Quantizer, volume_positions
from .store import ATTRIBUTE, LevelInfo, StoreCodec, StoreMeta, array_path, open_byte_store, read_group_meta, zigzag

__all__ = ["encode", "default_levels", "choose_brick", "EncodeJob", "brick_boxes", "brick_chunk_keys",
           "MIN_FINE_CHUNK", "JOURNAL"]

MIN_FINE_CHUNK = 16
COARSE_CHUNK = 64
PREVIEW_EDGE = 32
JOURNAL = ".haarvol-encode"  # inside the store while it is incomplete; not a zarr node


def default_levels(shape: Sequence[int]) -> int:
    """Cycles until the coarsest level is at most :data:`PREVIEW_EDGE` voxels per axis."""
    longest = max(shape[:3])
    return min(max_levels(shape[:3]), max(0, math.ceil(math.log2(longest / PREVIEW_EDGE)))) if longest > 1 else 0


def choose_brick(levels: int, voxel_bytes: int, budget: int, chunk: int | None = None) -> int:
    """Brick edge ``S`` (a multiple of ``2**levels``) whose working set fits ``budget``.

    A brick's working set is about 8 times its bytes (data, coefficients at up to 8
    bytes per voxel for 32-bit data, the expanded approximations for the error figures);
    the source's page cache takes another quarter of the budget. ``chunk``, the level-1
    chunk edge, fixes ``S = 2 * chunk``.
    """
    bricks_budget = budget - budget // 4
    unit = 1 << levels
    if chunk is not None:
        brick = 2 * chunk
        if chunk < 1 or brick % unit:
            raise InvalidInputError(f"--chunk {chunk}: the level-1 chunk must be a multiple of 2**(levels-1) = "
                                    f"{unit // 2 or 1} for {levels} levels")
    else:
        brick = max(unit, 64)
        while brick * 2 <= 256 and (brick * 2) ** 3 * voxel_bytes * 8 <= bricks_budget:
            brick *= 2
    needed = brick**3 * voxel_bytes * 8
    if needed > bricks_budget:
        raise InvalidInputError(
            f"{levels} levels need bricks of {brick}^3 voxels, about {needed / 2**20:.0f} MiB of working memory; "
            f"the memory budget is {budget / 2**20:.0f} MiB: raise --memory-budget or lower --levels"
        )
    return brick


def brick_boxes(spatial: Sequence[int], brick: int) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """The bricks' ``(lo, hi)`` spatial boxes in C order."""
    ranges = [range(0, n, brick) for n in spatial]
    boxes = []
    for z in ranges[0]:
        for y in ranges[1]:
            for x in ranges[2]:
                lo = (z, y, x)
                boxes.append((lo, tuple(min(a + brick, n) for a, n in zip(lo, spatial))))
    return boxes


def brick_chunk_keys(meta: StoreMeta, fine: Sequence[bool], lo: Sequence[int], hi: Sequence[int]) -> list[str]:
    """Keys of the fine-level chunks the brick ``[lo, hi)`` writes (one per array and channel)."""
    box = tuple(b - a for a, b in zip(lo, hi)) + ((meta.channels,) if meta.channels > 1 else ())
    p = plan(box, meta.levels, meta.dtype, mode=meta.mode, channel_axis=-1 if meta.channels > 1 else None,
             allow_excess=True)
    pieces = [(meta.levels, None, p.approx_shape(meta.levels))]
    pieces += [(k, key, shape) for k in range(1, meta.levels + 1) for key, shape in p.subband_shapes(k).items()]
    channels = [(c,) for c in range(meta.channels)] if meta.channels > 1 else [()]
    keys = []
    for level, key, shape in pieces:
        if not (fine[-1] if key is None else fine[level - 1]) or not math.prod(shape):
            continue
        edge = meta.chunk_shape(level, key)
        index = tuple((a >> level) // c for a, c in zip(lo, edge[:3]))
        keys += [f"{array_path(level, key)}/c/" + "/".join(map(str, index + c)) for c in channels]
    return keys


class _Files:
    """Plain files of a store (a folder or an fsspec URL) beside what zarr writes: the
    journal, the root metadata, clean-up. ``put`` is atomic: a temporary name renamed
    over the key on a filesystem, one whole-object PUT on an object store."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.fs = None
        if "://" in url and not url.startswith("file://"):
            import fsspec

            self.fs, self.root = fsspec.core.url_to_fs(url)
        else:
            self.root = url.removeprefix("file://")

    def path(self, key: str = "") -> str:
        return f"{self.root.rstrip('/')}/{key}" if key else self.root

    def exists(self, key: str = "") -> bool:
        return self.fs.exists(self.path(key)) if self.fs is not None else os.path.exists(self.path(key))

    def get(self, key: str) -> bytes | None:
        try:
            if self.fs is not None:
                return self.fs.cat_file(self.path(key))
            return Path(self.path(key)).read_bytes()
        except FileNotFoundError:
            return None

    def put(self, key: str, data: bytes) -> None:
        if self.fs is not None:
            self.fs.pipe_file(self.path(key), data)
            return
        target = Path(self.path(key))
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as temp:  # fsynced before the rename
            temp.write_bytes(data)

    def sync(self, keys: Sequence[str]) -> None:
        """Flush written files to the disk (a filesystem's page cache would lose them
        in a power cut after the journal said they were there); object stores need not."""
        if self.fs is None and keys:
            # in parallel: the filesystem's journal commits concurrent fsyncs together
            # (7 files: 4 ms instead of 30 ms on ext4 here)
            with ThreadPoolExecutor(min(16, len(keys))) as pool:
                list(pool.map(_fsync, [self.path(key) for key in keys]))

    def remove(self, keys: Sequence[str]) -> None:
        for key in keys:
            try:
                if self.fs is not None:
                    self.fs.rm_file(self.path(key))
                else:
                    os.unlink(self.path(key))
            except FileNotFoundError:
                pass

    def remove_tree(self, key: str) -> None:
        if self.fs is not None:
            if self.fs.exists(self.path(key)):
                self.fs.rm(self.path(key), recursive=True)
        else:
            shutil.rmtree(self.path(key), ignore_errors=True)

    def remove_partials(self) -> int:
        """Delete the temporaries a killed write left (zarr's and ours: ``*.partial``)."""
        if self.fs is not None:
            return 0
        stale = [p for p in Path(self.root).rglob("*.partial") if p.is_file()]
        for p in stale:
            p.unlink()
        return len(stale)

    def stored_bytes(self, prefix: str) -> int:
        """Bytes of the chunk files under ``prefix`` (array metadata left out)."""
        if self.fs is not None:
            if not self.fs.exists(self.path(prefix)):
                return 0
            sizes = self.fs.du(self.path(prefix), total=False)
            return sum(int(n) for name, n in sizes.items() if not name.endswith("/zarr.json"))
        root = Path(self.path(prefix))
        return sum(f.stat().st_size for f in root.rglob("*") if f.is_file() and f.name != "zarr.json")


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _journal_key(lo: Sequence[int]) -> str:
    return f"{JOURNAL}/bricks/" + "-".join(map(str, lo)) + ".npz"


def _pack(result: "BrickResult") -> bytes:
    """A brick's journal entry: its coarse coefficients and its error sums, exactly
    (float64 holds every field bit for bit, the integer sums of 8/16-bit data included)."""
    sums = np.array([[s.max_abs, s.squares, s.count, s.low, s.high, s.scale_exp] for s in result.partials],
                    np.float64)
    arrays = {f"coarse/{level}/{key or 'approx'}": band for (level, key), band in result.coarse.items()}
    buffer = io.BytesIO()
    np.savez(buffer, partials=sums, exceptions=result.exceptions, **arrays)
    return buffer.getvalue()


def _unpack(data: bytes, lo: tuple[int, ...], meta: StoreMeta, coarse_keys: set) -> "BrickResult | None":
    """The entry back; None for one that is not readable or not of this store (encode it again)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as entry:
            sums = entry["partials"]
            exceptions = entry["exceptions"]
            coarse = {}
            for name in entry.files:
                if name.startswith("coarse/"):
                    _, level, key = name.split("/")
                    coarse[(int(level), None if key == "approx" else key)] = entry[name]
    except (OSError, ValueError, KeyError, EOFError):
        return None
    if sums.shape != (meta.levels + 1, 6) or set(coarse) != coarse_keys or exceptions.dtype != np.uint64 \
            or exceptions.ndim != 2 or exceptions.shape[0] != 2:
        return None
    partials = [ErrorSums(float(m), float(q), int(c), float(low), float(high), int(e))
                for m, q, c, low, high, e in sums]
    return BrickResult(lo, coarse, partials, exceptions)


@dataclass(frozen=True)
class EncodeJob:
    """What every brick task needs: picklable, so it travels to Dask workers."""

    source: str
    store: str
    meta: StoreMeta
    fine: tuple[bool, ...]  # per level 1..L, then the approximation: written by bricks?
    budget: int


@dataclass
class BrickResult:
    lo: tuple[int, ...]
    coarse: dict[tuple[int, str | None], np.ndarray] = field(default_factory=dict)
    partials: list[ErrorSums] = field(default_factory=list)  # per level 0..L
    # lossy stores: the brick's exceptions, (flat position in the volume, value bits) per column
    exceptions: np.ndarray = field(default_factory=lambda: np.empty((2, 0), np.uint64))


def encode_bricks(job: EncodeJob, boxes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]]) -> list[BrickResult]:
    """Encode ``boxes`` of ``job.source``: write their fine chunks, return the rest."""
    import zarr

    from .io.registry import open_source

    meta = job.meta
    files = _Files(job.store)
    source = open_source(job.source, budget=job.budget // 4)
    arrays: dict[str, Any] = {}

    def array(level: int, key: str | None) -> Any:
        path = array_path(level, key)
        if path not in arrays:
            arrays[path] = zarr.open_array(job.store, path=path, mode="r+")
        return arrays[path]

    results = []
    channel_axis = -1 if meta.channels > 1 else None
    try:
        # every chunk is written, all-zero ones too: a missing chunk must mean damage
        with zarr.config.set({"array.write_empty_chunks": True}):
            for lo, hi in boxes:
                data = source.read_box(lo, hi)
                coded, exceptions = data, (np.empty(0, np.int64), np.empty(0, np.uint64))
                if meta.quantizer is not None:  # lossy: the lossless transform codes the indices
                    coded, *exceptions = meta.quantizer.quantize(data)
                    meta.quantizer.check_exceptions(exceptions[0].size, data.size, f"{job.source} brick at {lo}")
                p = plan(coded.shape, meta.levels, coded.dtype, mode=meta.mode, channel_axis=channel_axis,
                         allow_excess=True)
                dec = decompose(coded, p)
                result = BrickResult(lo)
                result.exceptions = np.stack([volume_positions(exceptions[0], data.shape, lo, meta.shape),
                                              exceptions[1]])
                # every level's approximation: for the error figures, and what predicts its details
                approximations = [inverse(dec, level) for level in range(meta.levels + 1)]
                predict = predicts(meta.codec, meta.mode)
                pieces: list[tuple[int, str | None, np.ndarray]] = [(meta.levels, None, dec.approx)]
                for level, bands in enumerate(dec.details, start=1):
                    approx = to_work_domain(approximations[level], p) if predict else None
                    for key, band in bands.items():
                        if approx is not None:  # the brick is one share of every level: clamped at its edges
                            band = band - prediction(approx, (0, 0, 0), key, (0, 0, 0), band.shape[:3],
                                                     meta.brick >> level, approx.shape[:3], band.dtype)
                        pieces.append((level, key, band))
                for level, key, band in pieces:
                    stored = band if key is None or not meta.codec.zigzag or meta.mode != "lossless" else zigzag(band)
                    fine = job.fine[-1] if key is None else job.fine[level - 1]
                    if not fine:
                        result.coarse[(level, key)] = np.ascontiguousarray(stored)
                    elif band.size:
                        start = [a >> level for a in lo]
                        region = tuple(slice(s, s + n) for s, n in zip(start, band.shape[:3]))
                        array(level, key)[region] = stored
                # against the source: a lossy store reports its true error, level 0 included
                result.partials = [level_error_sums(data, _reconstruct(meta.quantizer, coded_level, level, exceptions),
                                                    level) for level, coded_level in enumerate(approximations)]
                # the journal entry only once the brick's chunks are on disk: a brick
                # missing from the journal is encoded again by a resume, its chunks rewritten
                files.sync(brick_chunk_keys(meta, job.fine, lo, hi))
                files.put(_journal_key(lo), _pack(result))
                results.append(result)
    finally:
        source.close()
    return results


def _reconstruct(quantizer: Quantizer | None, coded: np.ndarray, level: int, exceptions: Sequence[np.ndarray]
                 ) -> np.ndarray:
    """A brick's level ``level`` (``coded``, as the inverse transform returns it) in source
    values (what the reader returns for it)."""
    if quantizer is None:
        return coded
    return quantizer.reconstruct(coded, *exceptions) if level == 0 else quantizer.dequantize(coded)


def encode(
    source: str | Path,
    store: str | Path,
    *,
    levels: int | None = None,
    mode: str = "lossless",
    chunk: int | None = None,
    budget: int | None = None,
    codec: StoreCodec = StoreCodec(),
    workers: int | None = None,
    scheduler: str | None = None,
    overwrite: bool = False,
    resume: bool = False,
    max_error: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> StoreMeta:
    """Encode ``source`` (any path :func:`haarvol.io.open_volume` reads) into a store.

    Serial by default; ``workers=N`` starts a local Dask cluster of N processes on
    127.0.0.1, ``scheduler=ADDRESS`` uses a running one (every worker must reach the
    source and the store: a shared filesystem or an fsspec URL such as ``s3://``).
    ``resume=True`` finishes an interrupted encode of the same source and options
    (a fresh encode where there is no store): the bricks its journal records are kept,
    the rest are encoded, and the store is byte-identical to an uninterrupted run.
    ``max_error=E`` (> 0) stores values quantised so that every voxel of the
    reconstruction is within ``E`` of the source (:mod:`haarvol.quantize`); levels still
    stream coarse to fine. ``E`` below the source's resolution (< 1 for integers) is lossless.
    """
    import zarr

    from .io.registry import open_source

    if mode not in MODES:
        raise InvalidInputError(f"mode must be one of {MODES}, got {mode!r}")
    budget = budget or default_budget()
    store = str(store)
    src = open_source(source, budget=budget // 4)
    try:
        shape, dtype, channels, spacing = tuple(src.shape), np.dtype(src.dtype), src.channels, tuple(src.spacing)
    finally:
        src.close()
    quantizer = None if max_error is None else _quantizer(str(source), dtype, max_error, budget)
    if quantizer is not None and mode != "lossless":
        raise InvalidInputError(f"max_error needs mode 'lossless' (the transform of the indices), not {mode!r}")
    spatial = shape[:3]
    levels = default_levels(spatial) if levels is None else levels
    full = plan(shape, levels, dtype if quantizer is None else quantizer.index_dtype, mode=mode,
                channel_axis=-1 if channels > 1 else None)
    voxel_bytes = dtype.itemsize * channels
    brick = choose_brick(levels, voxel_bytes, budget, chunk)
    channel_chunk = (1,) if channels > 1 else ()
    fine = tuple((brick >> k) >= MIN_FINE_CHUNK for k in range(1, levels + 1)) + ((brick >> levels) >= MIN_FINE_CHUNK,)
    chunks = []
    for k in list(range(1, levels + 1)) + [levels]:
        level_shape = full.approx_shape(k)[:3]
        edge = brick >> k
        chunks.append(tuple(edge if edge >= MIN_FINE_CHUNK else max(1, min(COARSE_CHUNK, n)) for n in level_shape)
                      + channel_chunk)
    meta = StoreMeta(shape, dtype, channels, spacing, levels, mode, full.approx_dtype, full.detail_dtype, codec,
                     brick, tuple(chunks), source=str(source), quantizer=quantizer)

    files = _Files(store)
    boxes = brick_boxes(spatial, brick)
    job = EncodeJob(str(source), store, meta, fine, budget)
    if resume and files.exists():
        done = _prepare_resume(files, job, boxes)
    else:
        if files.exists():
            _refuse_replacing(files, overwrite)
        _create(files, meta, full)
        done = {}
    fresh = _run(job, [box for box in boxes if box[0] not in done], workers, scheduler, progress)
    done.update((result.lo, result) for result in fresh)
    results = [done[lo] for lo, _ in boxes]  # brick order, however the bricks ran
    group = zarr.open_group(store, mode="r+")
    with zarr.config.set({"array.write_empty_chunks": True}):
        _write_coarse(group, meta, fine, results)
        if quantizer is not None:
            quantizer = _write_exceptions(group, files, meta, results)
    final = replace(meta, quantizer=quantizer, level_info=_level_info(meta, full, results, files), complete=True)
    files.sync([name for level, key in _coarse_arrays(meta, fine) for name in _chunk_files(files, level, key)])
    # the journal goes first: a kill from here to the commit leaves an incomplete store
    # whose resume encodes every brick again (still right, only slower), never a
    # complete store with a journal in it
    files.remove_tree(JOURNAL)
    files.put("zarr.json", _group_document(final))  # the commit point
    return final


def _quantizer(source: str, dtype: np.dtype, max_error: float, budget: int) -> Quantizer | None:
    """The lossy mode's quantiser (``None``: lossless), its index dtype the narrowest for
    the source's value range, which costs one extra read of the source."""
    from .io.registry import open_source
    from .volumeops import value_range

    if Quantizer.for_source(dtype, max_error) is None:  # checks max_error first; below the resolution
        return None
    src = open_source(source, budget=budget // 4)
    try:
        found = value_range(src, budget=budget // 4)
    finally:
        src.close()
    return Quantizer.for_source(dtype, max_error, (min(found.minimum), max(found.maximum)))


def _group_document(meta: StoreMeta) -> bytes:
    """The root ``zarr.json`` of a store with ``meta``, as zarr-python writes it."""
    import zarr
    from zarr.storage import MemoryStore

    written: dict[str, Any] = {}
    zarr.open_group(MemoryStore(written), mode="w", attributes={ATTRIBUTE: meta.to_attrs()})
    return written["zarr.json"].to_bytes()


def _refuse_replacing(files: _Files, overwrite: bool) -> None:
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


def _is_empty_folder(files: _Files) -> bool:
    if files.fs is not None:
        return files.fs.isdir(files.path()) and not files.fs.ls(files.path())
    path = Path(files.root)
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def _create(files: _Files, meta: StoreMeta, full: Any) -> None:
    """Create the store's skeleton (root and array ``zarr.json``, an empty journal) so
    that it appears at once: built in a temporary folder beside the store and renamed
    into place (replacing an old store, which is moved aside first, then deleted). An
    object store has no rename: the array metadata is uploaded first, the root last."""
    import zarr

    if files.fs is not None:
        if files.exists():
            files.remove_tree("")
        with tempfile.TemporaryDirectory(prefix="haarvol-skeleton-") as temp:
            _skeleton(zarr, temp, meta, full)
            local = sorted(str(p.relative_to(temp)) for p in Path(temp).rglob("*") if p.is_file())
            for key in sorted(local, key=lambda k: k == "zarr.json"):  # the root last
                files.fs.put_file(os.path.join(temp, key), files.path(key))
        return
    target = Path(files.root)
    target.parent.mkdir(parents=True, exist_ok=True)
    for stale in target.parent.glob(f".{target.name}.*.partial"):  # left by a killed creation
        shutil.rmtree(stale, ignore_errors=True)
    temp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
    os.chmod(temp, directory_mode())  # mkdtemp's 0700 is for the temporary only
    _skeleton(zarr, str(temp), meta, full)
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


def _skeleton(zarr: Any, url: str, meta: StoreMeta, full: Any) -> None:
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


_RESUMED_FIELDS = ("format_version", "source", "shape", "dtype", "channels", "spacing", "levels", "mode",
                   "approx_dtype", "detail_dtype", "codec", "brick", "chunks", "quantizer")


def _prepare_resume(files: _Files, job: EncodeJob, boxes: list) -> dict[tuple[int, ...], BrickResult]:
    """Check that the store is this encode's, interrupted; clean what a kill left; the
    bricks its journal records."""
    meta, store = job.meta, job.store
    recorded = read_group_meta(open_byte_store(store))
    if recorded.complete:
        raise InvalidInputError(f"{store}: the store is complete (zarr.json says complete=true): nothing to "
                                "resume; nothing was changed")
    mine, theirs = meta.to_attrs(), recorded.to_attrs()
    differ = [f"field {name} is {theirs.get(name)!r} in the store, this encode gives {mine.get(name)!r}"
              for name in _RESUMED_FIELDS if mine.get(name) != theirs.get(name)]  # .get: "quantizer" only if lossy
    if differ:
        raise InvalidInputError(f"{store}/zarr.json: cannot resume: {'; '.join(differ)}; pass the source and "
                                "options of the interrupted encode, or overwrite=True (--overwrite) to start again")
    files.remove_partials()
    coarse = set(_coarse_arrays(meta, job.fine))
    done = {}
    for lo, hi in boxes:
        data = files.get(_journal_key(lo))
        result = None if data is None else _unpack(data, lo, meta, coarse)
        if result is None:  # its chunks may be half-written (zarr versions that write in place)
            files.remove(brick_chunk_keys(meta, job.fine, lo, hi))
        else:
            done[lo] = result
    for level, key in coarse:  # written whole by the coordinator, again
        files.remove_tree(f"{array_path(level, key)}/c")
    if files.fs is None:
        os.makedirs(files.path(f"{JOURNAL}/bricks"), exist_ok=True)  # gone if the kill hit the commit
    return done


def _coarse_arrays(meta: StoreMeta, fine: tuple[bool, ...]) -> list[tuple[int, str | None]]:
    keys = [(meta.levels, None)] + [(k, key) for k in range(1, meta.levels + 1) for key in subband_keys(3)]
    return [(level, key) for level, key in keys if not (fine[-1] if key is None else fine[level - 1])]


def _chunk_files(files: _Files, level: int, key: str | None) -> list[str]:
    if files.fs is not None:
        return []
    root = Path(files.path(f"{array_path(level, key)}/c"))
    return [str(p.relative_to(files.root)) for p in root.rglob("*") if p.is_file()] if root.is_dir() else []


def _run(job: EncodeJob, boxes: list, workers: int | None, scheduler: str | None,
         progress: Callable[[int, int], None] | None) -> list[BrickResult]:
    if not boxes:  # a resume whose journal holds every brick
        return []
    if workers is None and scheduler is None:
        results = []
        for done, box in enumerate(boxes, start=1):
            results += encode_bricks(job, [box])
            if progress:
                progress(done, len(boxes))
        return results
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise MissingDependencyError("distributed encoding needs dask.distributed; pip install haarvol[dask]") from None
    groups = [boxes[i : i + 4] for i in range(0, len(boxes), 4)]
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})
    client = Client(scheduler or cluster)
    try:
        futures = client.map(encode_bricks, [job] * len(groups), groups, pure=False)
        order = {f.key: i for i, f in enumerate(futures)}
        collected: list[list[BrickResult] | None] = [None] * len(groups)
        for done, future in enumerate(as_completed(futures), start=1):
            collected[order[future.key]] = future.result()
            if progress:
                progress(done, len(groups))
        return [r for group in collected for r in group or []]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _write_coarse(group: Any, meta: StoreMeta, fine: tuple[bool, ...], results: list[BrickResult]) -> None:
    for level, key in _coarse_arrays(meta, fine):
        target = group[array_path(level, key)]
        whole = np.zeros(target.shape, target.dtype)
        for result in results:
            band = result.coarse[(level, key)]
            start = [a >> level for a in result.lo]
            whole[tuple(slice(s, s + n) for s, n in zip(start, band.shape[:3]))] = band
        target[...] = whole


def _level_info(meta: StoreMeta, full: Any, results: list[BrickResult], files: _Files) -> tuple[LevelInfo, ...]:
    info = []
    for level in range(meta.levels, -1, -1):
        sums = ErrorSums()
        for result in results:  # in brick order, whatever order the bricks ran in
            sums.merge(result.partials[level])
        stats = sums.stats()
        prefix = "approx" if level == meta.levels else f"levels/{level + 1}"
        info.append(LevelInfo(level, full.approx_shape(level), files.stored_bytes(prefix), stats.max_abs,
                              stats.rmse, stats.psnr))
    return tuple(info)


def _write_exceptions(group: Any, files: _Files, meta: StoreMeta, results: list[BrickResult]) -> Quantizer:
    """Write a lossy store's exceptions, sorted by position, as the array ``exceptions``;
    return the quantiser recording their count."""
    table = np.concatenate([result.exceptions for result in results], axis=1)
    table = table[:, np.argsort(table[0], kind="stable")]
    count = table.shape[1]
    if count:
        target = group.create_array(EXCEPTIONS_PATH, shape=table.shape, dtype=np.uint64,
                                    chunks=(2, min(EXCEPTION_CHUNK, count)), fill_value=0, overwrite=True,
                                    serializer=meta.codec.zarr_serializer(), compressors=meta.codec.zarr_compressors(8),
                                    attributes={"zigzag": False})
        target[...] = table
        if files.fs is None:
            root = Path(files.path(EXCEPTIONS_PATH))
            files.sync([str(p.relative_to(files.root)) for p in root.rglob("*") if p.is_file()])
    assert meta.quantizer is not None
    return replace(meta.quantizer, exceptions=count)

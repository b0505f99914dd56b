"""What a scene reads: a source's summary for a panel, and the store it streams from (a
volume file is encoded once into a cache folder)."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from haarvol.encoder.layout import default_levels
from haarvol.encoder.runner import encode
from haarvol.errors import FormatError, HaarvolError
from haarvol.io.sources.formats import open_source
from haarvol.store.bytes import is_store
from haarvol.stream.refine import open_store
from haarvol.transform.plan import plan


@dataclass(frozen=True)
class LevelSummary:
    """One level of a source, for a panel: its shape and, for a store, its bytes and error."""

    level: int
    shape: tuple[int, ...]
    stored_bytes: int | None
    psnr: float | None
    rmse: float | None


@dataclass(frozen=True)
class SourceInfo:
    """What a source is, for a panel: shape ``(z, y, x)``, spacing, dtype, levels, and for a
    store each level's stored bytes and error against full resolution."""

    source: str
    kind: str                   # "store" or the file format
    shape: tuple[int, ...]
    spacing: tuple[float, float, float]
    dtype: str
    levels: int
    per_level: tuple[LevelSummary, ...]   # coarsest first; bytes and error only for a store

    def lines(self) -> list[str]:
        z, y, x = self.shape[:3]
        dz, dy, dx = self.spacing
        out = [f"{self.kind}: {x} x {y} x {z} voxels (x, y, z), {self.dtype}",
               f"spacing {dx:g} x {dy:g} x {dz:g}, {self.levels} levels"]
        for item in self.per_level:
            text = f"L{item.level}: {item.shape[2]}x{item.shape[1]}x{item.shape[0]}"
            if item.stored_bytes is not None:
                psnr = "exact" if item.psnr is not None and math.isinf(item.psnr) else f"{item.psnr:.1f} dB"
                text += f", {_human(item.stored_bytes)}, PSNR {psnr}"
            out.append(text)
        return out


def _human(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} GB"


def inspect_source(source: str) -> SourceInfo:
    """Read a store's metadata or a volume file's header (no voxels)."""

    text = str(source)
    if is_store(text):

        store = open_store(text)
        per_level = tuple(LevelSummary(i.level, tuple(i.shape), i.stored_bytes, i.psnr, i.rmse)
                          for i in store.meta.level_info)
        return SourceInfo(text, "store", tuple(store.shape), store.spacing, str(store.meta.dtype),
                          store.levels, per_level)

    src = open_source(text)
    try:
        dz, dy, dx = (float(s) for s in src.spacing)
        shape, spacing, dtype = tuple(src.shape), (dz, dy, dx), str(src.dtype)
        kind = str(getattr(src, "format", "") or Path(text).suffix.lstrip(".") or "volume")
    finally:
        src.close()
    levels = default_levels(shape[:3])
    p = plan(shape, levels, dtype, channel_axis=-1 if len(shape) == 4 else None)
    per_level = tuple(LevelSummary(k, tuple(p.approx_shape(k)), None, None, None) for k in range(levels, -1, -1))
    return SourceInfo(text, kind, shape, spacing, dtype, levels, per_level)


SAMPLE_BYTES = 4096     # read at each of SAMPLES places of a file for its content key
SAMPLES = 16


def content_key(path: Path) -> str:
    """What decides a volume file's content, as a short hash: its size, modification time,
    first bytes (the header) and bytes sampled evenly through it; for a folder (a DICOM
    series) the same of each file in it, by name. Not its path: a copy or another scene's
    reference to the same file has the same key."""
    digest = hashlib.sha1()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for file in files:
        st = file.stat()
        digest.update(f"{file.relative_to(path) if path.is_dir() else ''}|{st.st_size}|{st.st_mtime_ns}|".encode())
        with file.open("rb") as handle:
            for place in sorted({0, *(st.st_size * i // SAMPLES for i in range(1, SAMPLES))}):
                handle.seek(place)
                digest.update(handle.read(SAMPLE_BYTES))
    return digest.hexdigest()[:16]


def cached_store_path(source: str, cache_dir: str | Path) -> Path:
    """Where the store encoded from a volume file goes in a cache folder: the file's
    name and its :func:`content_key`, so every scene that reads the file shares one store
    and an edited file is encoded again."""
    text = str(source)
    path = Path(text)
    if path.exists():
        key = content_key(path)
        stem = path.name.split(".")[0] or "volume"
    else:
        key, stem = hashlib.sha1(text.encode()).hexdigest()[:16], "".join(c if c.isalnum() else "_" for c in text)
    return Path(cache_dir) / "stores" / f"{stem}_{key}.zarr"


def ensure_store(source: str, cache_dir: str | Path, *, levels: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> str:
    """The store to read ``source`` from: itself if it is one, else a store encoded once
    into the cache folder (reused while the file is unchanged)."""
    if is_store(str(source)):
        return str(source)

    target = cached_store_path(source, cache_dir)
    if (target / "zarr.json").is_file():
        try:
            open_store(str(target))
            return str(target)
        except FormatError:
            pass
        try:  # an interrupted encode (Blender closed, a crash): finish what it wrote
            encode(source, target, levels=levels, resume=True, progress=progress)
            return str(target)
        except HaarvolError:
            pass  # damaged, or other options: encode again
    target.parent.mkdir(parents=True, exist_ok=True)
    encode(source, target, levels=levels, overwrite=True, progress=progress)
    return str(target)

"""Section 7: coefficient coding: the ``haarvol-coef`` store codec against the lossless
anchors, and its speed against Blosc on the same chunks.

Per sample: bits per voxel in JPEG-LS, JPEG 2000 and HTJ2K slice by slice, zstd-3 on
the raw volume, each store codec of :data:`~haarvol.bench.rate.STORE_CODECS` (whole
stores, every chunk, checksum and header counted) and ``haarvol-coef`` without its
cross-level prediction (issue #10, part 2). Then the decode / encode speed of the store
codecs on every chunk of the same stores, from memory.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.ceilings import COMPRESS_1, DECOMPRESS_1, store_chunks
from haarvol.bench.data import save_source
from haarvol.bench.rate import STORE_CODECS, coef_label, slices_coded, whole_coded
from haarvol.bench.report import CEILING, NOT_INSTALLED, Context, Section, Table, Volume, optional, save_plot
from haarvol.bench.speed import timed_refinement
from haarvol.codecs.base import Codec
from haarvol.codecs.coef import CoefCodec
from haarvol.store.bytes import ByteStore
from haarvol.store.chunks import read_chunk
from haarvol.store.meta import ArrayMeta

__all__ = ["run", "speed_rows", "DEVELOPMENT"]

MRICRON = Path("/usr/share/mricron/templates")   # apt-get install mricron-data
JPEG_LS = "JPEG-LS, z slices"
# measured while the codec was built (Colin27, 4 levels, every subband coded whole); quoted, not re-measured
DEVELOPMENT = """\
Tried while building the codec (bits per voxel; Colin27 with 4 levels, each subband coded whole,
unless the row says otherwise; quoted from the codec's development, not re-measured by this run):

| change | before | after | kept |
|---|---|---|---|
| adaptation rates (fast, slow): (4, 7) -> (5, 8); (3, 6), (4, 6), (5, 7), (6, 6) gave 2.693..2.718 | 2.696 | 2.692 | yes |
| activity weights: three other neighbourhoods (larger, heavier, with the x-2 voxel) | 2.692 | 2.692..2.697 | no |
| per-chunk predictor: none / in-plane MED only -> the best of 7 (MED in each axis plane, one neighbour) | 2.692 | 2.630 | yes |
| zero-row flags (chunk padding, background): the emri_small store (1 level, 128^3 chunks for 5x32x32 bands) | 9.151 | 7.529 | yes |
| mantissa: second bit with a context, both by activity group (ch2better: 1.104 -> 1.092) | 2.628 | 2.617 | yes |
| unary bins also by the non-zero count of W, N, U; sign also by U's sign (ch2better: 1.092 -> 1.069) | 2.617 | 2.592 | yes |
| cross-level prediction (`predict`): the per-sample tables' two `store: haarvol-coef` rows | | | yes, measured above |
| reference: the coder (before row flags) on the voxels directly, in-plane MED, no levels | | 2.388 | (JPEG-LS: 2.509) |
"""  # noqa: E501 - the rows of a markdown table cannot wrap


def _nibabel_anatomical() -> Path:
    import nibabel

    return Path(nibabel.__file__).parent / "tests/data/anatomical.nii"


def _emri_small() -> Path:
    from pydicom.data import get_testdata_file

    found = get_testdata_file("emri_small.dcm")
    if not isinstance(found, str):  # None: pydicom's test data does not have it
        raise FileNotFoundError("emri_small.dcm is not in pydicom's test data")
    return Path(found)


# real scans of the full run besides the bench volumes: (name, slug, locate, note); mricron-data's
# ch2.nii.gz holds the same voxels as Colin27, its inia19 macaque T1 is float32 with non-integer values
REAL_SAMPLES: list[tuple[str, str, Callable[[], Path], str]] = [
    ("ch2better T1 MRI 0.5 mm", "ch2better", lambda: MRICRON / "ch2better.nii.gz", "apt package mricron-data"),
    ("nibabel anatomical.nii", "anatomical", _nibabel_anatomical, "nibabel's test data, an MRI"),
    ("pydicom emri_small.dcm", "emri", _emri_small, "pydicom-data's 12-bit MR"),
]


def samples(ctx: Context) -> tuple[list[Volume], list[str]]:
    """The bench volumes, a noisy CT phantom and (full run) the real scans found here;
    and a line for each real scan not found."""
    from haarvol.io import open_volume
    from haarvol.volume.phantom import shepp_logan

    edge = 64 if ctx.quick else 256
    noisy = Volume(f"CT phantom {edge}³ + noise", f"noisy{edge}", "", shepp_logan((edge,) * 3, noise_hu=10.0),
                   f"`haarvol.volume.phantom.shepp_logan` with Gaussian noise sigma 10 HU, {edge}³ int16")
    found = [*ctx.volumes, save_source(ctx.work, noisy)]
    missing = []
    for name, slug, locate, note in [] if ctx.quick else REAL_SAMPLES:
        try:
            path = locate()
        except (ImportError, OSError) as exc:
            missing.append(f"{name}: not found here ({exc})")
            continue
        if not path.is_file():
            missing.append(f"{name}: not found here ({path})")
            continue
        data = np.ascontiguousarray(open_volume(str(path))[...])
        found.append(save_source(ctx.work, Volume(name, slug, "", data, f"`{path}`: {note}")))
    return found, missing


def _anchors(data: NDArray[Any], codecs: Any) -> dict[str, tuple[int, float, bool] | str]:
    """(bytes, seconds, exact) of the volume in the lossless anchors."""
    names = (JPEG_LS, "JPEG 2000 reversible, z slices", "HTJ2K reversible, z slices", "zstd level 3, whole volume")
    if codecs is None:
        return {name: NOT_INSTALLED for name in names}
    return {
        names[0]: slices_coded(data, lambda p: codecs.jpegls_encode(p, level=0), codecs.jpegls_decode),
        names[1]: slices_coded(data, lambda p: codecs.jpeg2k_encode(p, reversible=True), codecs.jpeg2k_decode),
        names[2]: slices_coded(data, lambda p: codecs.htj2k_encode(p, reversible=True), codecs.htj2k_decode),
        names[3]: whole_coded(data, lambda a: codecs.zstd_encode(a, level=3), codecs.zstd_decode),
    }


def _coef_codec() -> tuple[str, CoefCodec]:
    return next((label, codec) for label, codec in STORE_CODECS if isinstance(codec, CoefCodec))


def _without_prediction() -> list[tuple[str, CoefCodec]]:
    """The store's ``haarvol-coef`` without the cross-level prediction, if it predicts:
    the row that shows what the prediction saves."""
    _, coef = _coef_codec()
    plain = replace(coef, predict=False)
    return [(coef_label(plain), plain)] if coef.predict else []


def size_table(ctx: Context, volume: Volume, codecs: Any) -> tuple[Table, dict[str, float], int]:
    """The lossless sizes of one sample: the table, bits per voxel by row, and levels."""
    import haarvol

    n = volume.data.size
    table = Table(["method", "bytes", "bits/voxel", "exact round trip"])
    bits: dict[str, float] = {}
    for name, result in _anchors(volume.data, codecs).items():
        if isinstance(result, str):
            table.add(name, result, None, None)
            continue
        nbytes, _, exact = result
        table.add(name, nbytes, nbytes * 8 / n, exact)
        bits[name] = nbytes * 8 / n
    levels = 0
    for label, codec in [*STORE_CODECS, *_without_prediction()]:
        store = haarvol.open(str(ctx.store(volume, codec)))
        nbytes, levels = sum(i.stored_bytes for i in store.meta.level_info), store.meta.levels
        exact = bool(np.array_equal(store.read(0), volume.data))
        table.add(f"store: {label}", nbytes, nbytes * 8 / n, exact)
        bits[f"store: {label}"] = nbytes * 8 / n
    if JPEG_LS in bits:
        table.ratio("bits/voxel", JPEG_LS)
    table.ratio("bits/voxel", f"store: {STORE_CODECS[0][0]}")
    return table, bits, levels


Chunks = list[tuple[str, ArrayMeta, int]]  # every chunk of a store: its key, its array's metadata, its bytes


def _in_memory(store: Path) -> tuple[ByteStore, Chunks]:
    """A copy of the store's chunks in an fsspec ``memory://`` store (reading it times no
    disk), and the chunks."""
    memory = ByteStore(f"memory://haarvol-bench-{uuid.uuid4().hex}")
    chunks: Chunks = []
    for key, info, raw in store_chunks(store):
        memory.put(key, raw)
        chunks.append((key, info, len(raw)))
    return memory, chunks


def _decode_all(memory: ByteStore, chunks: Chunks) -> list[NDArray[Any]]:
    """Every chunk read back as every reader reads it (fetched, checksummed, decoded)."""
    decoded = []
    for key, info, _ in chunks:
        found = read_chunk(memory, key, info)
        assert found is not None, f"{memory.url}/{key} was just written"
        decoded.append(found[1])
    return decoded


def _encode_all(codec: Codec, arrays: list[NDArray[Any]]) -> list[bytes]:
    return [codec.encode_chunk(a) for a in arrays]


def _best(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    """The best (CPU seconds, wall seconds) of ``repeats`` runs. CPU time is the figure
    reported: a shared machine's wall time also measures the neighbours."""
    cpu = wall = float("inf")
    for _ in range(max(1, repeats)):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu, wall = min(cpu, time.process_time() - c0), min(wall, time.perf_counter() - w0)
    return cpu, wall


def speed_rows(ctx: Context, volume: Volume, repeats: int, ceilings: Volume | None = None) -> Table:
    """Decode and encode speed of each store codec on every chunk of the volume's store
    (copied into memory first: no disk I/O timed; decoded through :func:`read_chunk`, the
    reader's own path), in MB/s of coefficients, CPU time, also against the one-thread
    codec ceilings of ``ceilings`` (the volume's own if None)."""
    table = Table(["codec", "chunks", "bits/voxel", "decode MB/s", "decode MB/s (wall)", "encode MB/s",
                   "decoded Mvoxel/s", "network it keeps up with, Mbit/s", f"{CEILING} (decode)",
                   f"{CEILING} (encode)"])
    borrowed = ceilings is not None and ceilings is not volume
    bounds = ceilings or volume
    for label, codec in STORE_CODECS:
        memory, chunks = _in_memory(ctx.store(volume, codec))
        try:
            decoded = _decode_all(memory, chunks)
            dec_cpu, dec_wall = _best(partial(_decode_all, memory, chunks), repeats)
        finally:
            memory.remove_tree("")
        # the arrays' coefficients (edge chunks are decoded whole, padding included, by both codecs)
        coefficient_bytes = sum(int(np.prod(info.shape)) * info.dtype.itemsize
                                for info in {id(info): info for _, info, _ in chunks}.values())
        compressed = sum(size for _, _, size in chunks)
        enc_cpu, _ = _best(partial(_encode_all, codec, decoded), repeats)
        table.add(label, len(chunks), compressed * 8 / volume.data.size, coefficient_bytes / dec_cpu / 1e6,
                  coefficient_bytes / dec_wall / 1e6, coefficient_bytes / enc_cpu / 1e6,
                  volume.data.size / dec_cpu / 1e6, compressed * 8 / dec_cpu / 1e6,
                  ctx.bound(bounds, DECOMPRESS_1, volume.data.size, dec_cpu, borrowed=borrowed),
                  ctx.bound(bounds, COMPRESS_1, volume.data.size, enc_cpu, borrowed=borrowed))
    table.ratio("decode MB/s", STORE_CODECS[0][0])
    table.ratio("encode MB/s", STORE_CODECS[0][0])
    return table


def prediction_read_rows(ctx: Context, volume: Volume, repeats: int) -> Table | None:
    """Read time per level of the ``haarvol-coef`` store with and without the cross-level
    prediction (the reader adds it back before each inverse cycle); None if it does not predict."""
    plain = _without_prediction()
    if not plain:
        return None
    (plain_label, plain_codec), (label, codec) = plain[0], _coef_codec()
    # a level's time: its step()s, fetching and reconstructing (section 2's timing)
    runs = {name: [{t.level: t.fetch + t.reconstruct for t in timed_refinement(str(ctx.store(volume, c))).levels}
                   for _ in range(repeats)]
            for name, c in ((plain_label, plain_codec), (label, codec))}
    best = {name: {level: min(run[level] for run in r) for level in r[0]} for name, r in runs.items()}
    levels = sorted(best[label], reverse=True)
    columns = [f"level {level}, ms" for level in levels]
    table = Table(["store", *columns])
    for name in (plain_label, label):
        table.add(name, *(1e3 * best[name][level] for level in levels))
    for column in columns:
        table.ratio(column, plain_label)
    return table


def findings(sizes: dict[str, dict[str, float]], speed: Table, name: str) -> list[str]:
    """The section's summary sentences, computed from its own figures."""
    label, _ = _coef_codec()
    blosc, coef = f"store: {STORE_CODECS[0][0]}", f"store: {label}"
    vs_blosc = {s: b[coef] / b[blosc] for s, b in sizes.items()}
    lines = [f"- {label} stores are {min(vs_blosc.values()):.3g}-{max(vs_blosc.values()):.3g}× the size of the "
             "Blosc stores (" + ", ".join(f"{s} {r:.3g}×" for s, r in vs_blosc.items()) + ")."]
    if all(JPEG_LS in b for b in sizes.values()):
        wins = [s for s, b in sizes.items() if b[coef] <= b[JPEG_LS]]
        missed = ", ".join(f"{s} {b[coef] / b[JPEG_LS]:.3g}×" for s, b in sizes.items() if s not in wins)
        lines.append(f"- At or below JPEG-LS slice coding (the target) on: {', '.join(wins) or 'none'}"
                     + (f"; above it on {missed}." if missed else "."))
    for plain_label, _ in _without_prediction():
        vs_plain = {s: b[coef] / b[f"store: {plain_label}"] for s, b in sizes.items()}
        lines.append("- With the cross-level prediction (`predict`, the default) the store is "
                     + ", ".join(f"{r:.3g}× on {s}" for s, r in vs_plain.items())
                     + " the size of the same codec without it.")
    rows = {row[0]: dict(zip(speed.columns, row)) for row in speed.rows}
    b, c = rows[STORE_CODECS[0][0]], rows[label]
    # the reader fetches, then decodes, chunk after chunk: seconds per voxel = bits / R + 1 / decode rate
    saved = b["bits/voxel"] - c["bits/voxel"]
    extra = 1 / (c["decoded Mvoxel/s"] * 1e6) - 1 / (b["decoded Mvoxel/s"] * 1e6)
    if saved <= 0:
        verdict = "it is never faster end to end (its chunks are not smaller)"
    elif extra <= 0:
        verdict = "it is faster end to end on any network"
    else:
        verdict = f"it is faster end to end only on networks slower than about {saved / extra / 1e6:.0f} Mbit/s"
    lines.append(f"- On {name}, {label} decodes {c['decode MB/s']:.0f} MB/s of coefficients on one core "
                 f"({b['decode MB/s']:.0f} MB/s for Blosc), enough for a "
                 f"{c['network it keeps up with, Mbit/s']:.0f} Mbit/s network; with haarvol's serial reader (fetch, "
                 f"then decode) {verdict}.")
    return lines


def run(ctx: Context) -> Section:
    section = Section("7. Coefficient coding")
    section.text(
        "Lossless size of each sample: the anchors slice by slice along z (int16 offset to uint16, losslessly) "
        "and zstd-3 on the raw volume (`imagecodecs`), each decoded and compared; whole stores of each store "
        "codec written by `haarvol.encode` with its default levels and bricks (every chunk, its checksum and its "
        "header counted; read back at level 0 and compared). The `haarvol-coef` row without `(predict)` is the "
        "same codec with `predict=False`: its detail arrays hold the details themselves instead of the residuals "
        "of the cross-level prediction from the level's approximation (issue #10 part 2).",
        "")
    codecs = optional("imagecodecs")
    volumes, missing = samples(ctx)
    section.text("Samples besides the two volumes above:", "",
                 *[f"- **{v.name}**: {v.description}." for v in volumes[len(ctx.volumes):]], "")
    if missing:
        section.text("Samples not measured: " + "; ".join(missing) + ".", "")
    sizes: dict[str, dict[str, float]] = {}
    for volume in volumes:
        ctx.log(f"[7] {volume.name}")
        table, bits, levels = size_table(ctx, volume, codecs)
        sizes[volume.name] = bits
        shape = "×".join(map(str, volume.data.shape))
        section.table(f"{volume.name} — {shape} {volume.data.dtype}, {levels} level{'s' * (levels != 1)}: "
                      "lossless size", table)
    speeds = []
    # the MRI, and the noisy phantom against the CT phantom's ceilings
    for volume, ceilings in ((volumes[0], volumes[0]), (volumes[len(ctx.volumes)], ctx.volumes[1])):
        ctx.log(f"[7] speed, {volume.name}")
        speeds.append((volume.name, speed_rows(ctx, volume, 1 if ctx.quick else 3, ceilings)))
    section.text("**Findings (computed from this run's figures)**", "",
                 *findings(sizes, speeds[0][1], speeds[0][0]), "")
    section.text(DEVELOPMENT)
    section.text(
        "Speed on the same chunks: every chunk of the store read back from an in-memory copy the way the reader "
        "reads it (`read_chunk`: fetch, checksum, decode) and re-encoded; MB/s of coefficients in CPU time, best of "
        f"{1 if ctx.quick else 3} (the wall-clock column shows the machine's load); the last column is the "
        "compressed bitrate one core consumes, i.e. the network speed below which fetching, not decoding, bounds "
        "reading. The cross-level prediction the reader adds back after decoding (`predict`) is not timed here. "
        "*÷ ceiling*: the CPU-time rate (one core's work, whatever Blosc's thread count) against section 0's Blosc "
        "store codec on one thread (the noisy phantom against the CT phantom's).",
        "")
    for name, table in speeds:
        section.table(f"{name} — decode and encode speed", table)
    reads = prediction_read_rows(ctx, volumes[0], 1 if ctx.quick else 3)
    if reads is not None:
        section.text("What the prediction costs the reader: seconds per level of a cold full read of the local "
                     f"store (fetch, decode, prediction, inverse; best of {1 if ctx.quick else 3}, wall clock).", "")
        section.table(f"{volumes[0].name} — read time per level, with and without the prediction", reads)

    def draw(axes: list[Any]) -> None:
        ax = axes[0]
        methods = list(dict.fromkeys(m for b in sizes.values() for m in b))
        width = 0.8 / len(methods)
        for i, method in enumerate(methods):
            xs = [j + (i - (len(methods) - 1) / 2) * width for j in range(len(sizes))]
            ax.bar(xs, [b.get(method, 0.0) for b in sizes.values()], width, label=method)
        ax.set_xticks(range(len(sizes)))
        ax.set_xticklabels(list(sizes), fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("bits per voxel (lossless)")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=6)

    save_plot(ctx, section, "bench-codec.png", draw, panels=1,
              title="Lossless bits per voxel: haarvol stores against the slice and generic codecs")
    return section

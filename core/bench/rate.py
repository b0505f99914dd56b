"""Section 1: rate against distortion of progressive streaming.

For each level of the Haar store, in each store codec of :data:`STORE_CODECS` (Blosc,
the default, and ``haarvol-coef``): cumulative bytes, bits per voxel, voxel-space max
abs / RMSE / PSNR and the slice renderer's image PSNR. On the same data: a redundant
pyramid of box-filtered levels in the same store codec (what OME-Zarr and Neuroglancer
precomputed store), ZFP (fixed rate, fixed accuracy) and SZ3 at each level's error, and
the lossless endpoint against zstd / Blosc2 on the raw volume and HTJ2K / JPEG-LS slice
by slice.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.bench.report import NOT_INSTALLED, Context, Section, Table, Volume, optional, save_plot
from haarvol.codecs.base import Codec
from haarvol.codecs.blosc import StoreCodec
from haarvol.codecs.coef import CoefCodec
from haarvol.metrics import ErrorStats, error_stats, level_error_sums

__all__ = ["STORE_CODECS", "coef_label", "run", "whole_coded", "slices_coded"]

def coef_label(codec: CoefCodec) -> str:
    """A ``haarvol-coef`` row's label, named after its parameters."""
    return "haarvol-coef (predict)" if codec.predict else "haarvol-coef"


# The store codecs compared: one (label, codec) entry per codec. Each gets its own Haar
# store (haarvol.encode(..., codec=codec)) and its own box-filtered pyramid (the codec's
# zarr_serializer and zarr_compressors), so adding a codec to the comparison is adding
# one entry here.
STORE_CODECS: list[tuple[str, Codec]] = [
    ("Blosc zstd 5 + shuffle", StoreCodec()),   # the default: the baseline of every comparison
    (coef_label(CoefCodec()), CoefCodec()),
]


@dataclass
class Point:
    """One way of storing one level: its bytes and its error against the source."""

    bytes: int
    error: ErrorStats
    seconds: float | None = None


def _bpv(nbytes: int, volume: Volume) -> float:
    return nbytes * 8 / volume.data.size


def haar_levels(ctx: Context, volume: Volume, codec: Codec) -> tuple[list[tuple[int, tuple[int, ...], Point]], bool]:
    """Every level of the store, coarsest first (cumulative bytes fetched and the store's
    own error figures, which the encoder computes against the source), and whether
    level 0 equals the source bit for bit."""
    import haarvol

    store = haarvol.open(str(ctx.store(volume, codec)))
    levels, exact = [], False
    for r in store.refine(store.request(0)):
        levels.append((r.level, r.data.shape,
                       Point(r.bytes_fetched, ErrorStats(r.stored.max_abs, r.stored.rmse, r.stored.psnr), r.seconds)))
        exact = r.level == 0 and r.data.dtype == volume.data.dtype and np.array_equal(r.data, volume.data)
    return levels, exact


def box_pyramid(ctx: Context, volume: Volume, codec: Codec, levels: int, chunk: int) -> tuple[list[Point], bool]:
    """Levels ``0..levels`` of a pyramid of 2x2x2 means (integers, rounded half up; odd
    edges repeat their last voxel), each stored whole in ``codec``; point ``k`` holds the
    bytes of streaming levels ``levels..k`` and level ``k``'s error (repeated voxels).
    Also whether level 0 reads back equal to the source."""
    import zarr

    path = ctx.work / f"{volume.slug}-pyramid-{id(codec)}.zarr"
    group = zarr.open_group(str(path), mode="w")
    level_data, own = volume.data, []
    for k in range(levels + 1):
        if k:
            pad = [(0, n % 2) for n in level_data.shape]
            padded = np.pad(level_data, pad, mode="edge") if any(p for _, p in pad) else level_data
            z, y, x = (n // 2 for n in padded.shape)
            sums = padded.reshape(z, 2, y, 2, x, 2).sum(axis=(1, 3, 5), dtype=np.int64)
            level_data = ((sums + 4) // 8).astype(volume.data.dtype)
        array = group.create_array(str(k), shape=level_data.shape, dtype=level_data.dtype,
                                   chunks=tuple(min(chunk, n) for n in level_data.shape),
                                   serializer=codec.zarr_serializer(),
                                   compressors=codec.zarr_compressors(level_data.dtype.itemsize), fill_value=0)
        array[...] = level_data
        error = level_error_sums(volume.data, level_data, k).stats()
        chunk_bytes = sum(f.stat().st_size for f in (path / str(k)).rglob("*") if f.is_file() and f.name != "zarr.json")
        own.append((chunk_bytes, error))
    level0 = group["0"]
    assert isinstance(level0, zarr.Array)  # written as an array above
    exact = bool(np.array_equal(level0[...], volume.data))
    return [Point(sum(b for b, _ in own[k:]), own[k][1]) for k in range(levels + 1)], exact


def _round_trip(volume: Volume, encode: Callable[[NDArray[Any]], bytes],
                decode: Callable[[bytes], NDArray[Any]], floats: NDArray[Any]) -> Point:
    """Bytes and error of a float codec on the volume; the decoded values are rounded and
    clipped to the source dtype, as an integer volume would be stored back."""
    t0 = time.perf_counter()
    blob = encode(floats)
    seconds = time.perf_counter() - t0
    info = np.iinfo(volume.data.dtype)
    decoded = np.clip(np.rint(decode(blob).reshape(volume.data.shape)), info.min, info.max).astype(volume.data.dtype)
    return Point(len(blob), error_stats(volume.data, decoded), seconds)


def lossy_codecs(volume: Volume, max_abs: float, bits_per_voxel: float, floats: NDArray[Any],
                 codecs: Any) -> dict[str, Point | str]:
    """ZFP fixed accuracy and SZ3 with the level's max abs error as the bound, ZFP fixed
    rate at the level's bits per voxel."""
    if codecs is None:
        return {name: NOT_INSTALLED for name in ("ZFP fixed accuracy", "ZFP fixed rate", "SZ3 abs")}
    shape, dtype = floats.shape, floats.dtype
    out: dict[str, Point | str] = {}
    trials = {
        f"ZFP fixed accuracy (tolerance {max_abs:g})": (
            lambda a: codecs.zfp_encode(a, level=max_abs, mode=codecs.ZFP.MODE.FIXED_ACCURACY), codecs.zfp_decode),
        f"ZFP fixed rate ({bits_per_voxel:.3g} bits/value)": (
            lambda a: codecs.zfp_encode(a, level=bits_per_voxel, mode=codecs.ZFP.MODE.FIXED_RATE), codecs.zfp_decode),
        f"SZ3 abs (bound {max_abs:g})": (
            lambda a: codecs.sz3_encode(a, mode="abs", abs=max_abs),
            lambda b: codecs.sz3_decode(b, shape=shape, dtype=dtype)),
    }
    for name, (encode, decode) in trials.items():
        try:
            out[name] = _round_trip(volume, encode, decode, floats)
        except (codecs.ZfpError, codecs.Sz3Error) as exc:   # e.g. a rate zfp cannot reach
            out[name] = f"failed: {exc}"
    return out


def lossless_codecs(volume: Volume, codecs: Any) -> dict[str, tuple[int, float, bool] | str]:
    """Bytes, seconds and exactness of the raw volume in general-purpose and image codecs
    (HTJ2K and JPEG-LS slice by slice; int16 offset to uint16, losslessly)."""
    names = ("zstd level 3, whole volume", "Blosc2 zstd 5 + shuffle, whole volume",
             "HTJ2K lossless, z slices", "JPEG-LS lossless, z slices")
    if codecs is None:
        return {name: NOT_INSTALLED for name in names}
    data = volume.data
    return {names[0]: whole_coded(data, lambda a: codecs.zstd_encode(a, level=3), codecs.zstd_decode),
            names[1]: whole_coded(data, lambda a: _blosc2(codecs, a), codecs.blosc2_decode),
            names[2]: slices_coded(data, codecs.htj2k_encode, codecs.htj2k_decode),
            names[3]: slices_coded(data, lambda p: codecs.jpegls_encode(p, level=0), codecs.jpegls_decode)}


def whole_coded(data: NDArray[Any], encode: Callable[[NDArray[Any]], bytes],
                decode: Callable[[bytes], bytes]) -> tuple[int, float, bool]:
    """Bytes, encode seconds and exactness of the whole volume in a byte codec."""
    t0 = time.perf_counter()
    blob = encode(data)
    seconds = time.perf_counter() - t0
    return len(blob), seconds, bytes(decode(blob)) == data.tobytes()


def slices_coded(data: NDArray[Any], encode: Callable[[NDArray[Any]], bytes],
                 decode: Callable[[bytes], NDArray[Any]]) -> tuple[int, float, bool]:
    """Bytes, encode seconds and exactness of the volume in an image codec, z slice by
    z slice (signed 16-bit offset to unsigned, losslessly: the image codecs' input)."""
    unsigned = data if data.dtype.kind == "u" else (data.view(np.uint16) ^ np.uint16(0x8000))
    t0 = time.perf_counter()
    blobs = [encode(np.ascontiguousarray(plane)) for plane in unsigned]
    seconds = time.perf_counter() - t0
    exact = all(np.array_equal(decode(b), plane) for b, plane in zip(blobs, unsigned))
    return sum(map(len, blobs)), seconds, exact


def _blosc2(codecs: Any, data: NDArray[Any]) -> bytes:
    """Blosc2 zstd level 5 with byte shuffle; imagecodecs renamed the keywords in 2026
    (``compressor``/``shuffle`` became ``codec``/``filters``), and CI meets both."""
    blob: bytes
    if hasattr(codecs.BLOSC2, "CODEC"):
        blob = codecs.blosc2_encode(data, 5, codec=codecs.BLOSC2.CODEC.ZSTD, filters=[codecs.BLOSC2.FILTER.SHUFFLE],
                                    typesize=data.dtype.itemsize)
    else:
        blob = codecs.blosc2_encode(data, 5, compressor=codecs.BLOSC2.COMPRESSOR.ZSTD,
                                    shuffle=codecs.BLOSC2.FILTER.SHUFFLE, typesize=data.dtype.itemsize)
    return blob


def image_errors(ctx: Context, volume: Volume) -> dict[int, tuple[float, float]] | str:
    """Image PSNR and SSIM of each level's slice-renderer image against level 0's."""
    from haarvol.errors import MissingDependencyError

    try:
        from haarvol.render.camera import Camera
        from haarvol.render.gl import Renderer
        from haarvol.render.sheet import render_levels

        size = 64 if ctx.quick else 256
        with Renderer((size, size)) as renderer:
            renders = render_levels(str(ctx.store(volume)), renderer, camera=Camera(30, 20), method="planes3d")
    except MissingDependencyError as exc:
        return f"not available ({exc})"
    errors = {}
    for r in renders:
        assert r.error is not None  # every level is compared with level 0
        errors[r.level] = (r.error.psnr, r.error.ssim)
    return errors


def run(ctx: Context) -> Section:
    import haarvol

    section = Section("1. Rate against distortion")
    section.text(
        "Each level of the Haar store in each store codec (Blosc, the default, and haarvol-coef, section 7's "
        "range coder; otherwise `haarvol.encode` defaults, streamed with `haarvol.open(url).refine()`), "
        "coarsest first: the bytes needed to reach it (cumulative), bits per voxel of the full volume, the "
        "store's own voxel-space error (each level voxel repeated 2^level times per axis; PSNR peak = the "
        "source's value range) and the slice renderer's image error against the level-0 image "
        "(`haarvol.render.render_levels`, `planes3d`, orthographic camera azimuth 30, elevation 20).",
        "",
        "Alongside, on the same voxels: a *box pyramid* (each level the rounded 2×2×2 mean of the one below, "
        "every level stored whole in the same codec, the layout of OME-Zarr and Neuroglancer precomputed; "
        "streaming it coarse to fine fetches every level on the way; in haarvol-coef its levels go through the same "
        "chunk coder, the cross-level prediction being a Haar-store feature), ZFP and SZ3 (`imagecodecs`, on the "
        "voxels as float32, decoded values rounded and clipped back to the source dtype) with the Haar level's "
        "max abs error as their bound (ZFP fixed accuracy, SZ3 absolute) or its bits per voxel as their rate "
        "(ZFP fixed rate). The error columns are measured, not the requested bounds.",
        "")
    codecs = optional("imagecodecs")
    curves: dict[str, dict[str, list[tuple[float, float]]]] = {}
    lossless_lines: dict[str, dict[str, float]] = {}
    for volume in ctx.volumes:
        ctx.log(f"[1] {volume.name}")
        raw = volume.data.nbytes
        curves[volume.name] = plot = {}
        images = image_errors(ctx, volume)
        floats = volume.data.astype(np.float32)
        streams = {}
        for label, codec in STORE_CODECS:
            levels, exact = haar_levels(ctx, volume, codec)
            meta = haarvol.open(str(ctx.store(volume, codec))).meta
            pyramid, pyramid_exact = box_pyramid(ctx, volume, codec, meta.levels, chunk=meta.chunks[0][0])
            streams[label] = (codec, levels, pyramid, exact, pyramid_exact)
            table = Table(["level", "shape (z, y, x)", "cumulative bytes", "bits/voxel", "max abs", "RMSE",
                           "PSNR dB", "image PSNR dB", "image SSIM"])
            table.add("raw voxels", "×".join(map(str, volume.data.shape)), raw, 8.0 * volume.data.itemsize,
                      0.0, 0.0, math.inf, math.inf, 1.0)
            for level, shape, p in levels:
                image = images.get(level, (None, None)) if isinstance(images, dict) else (images, images)
                table.add(f"L{level}", "×".join(map(str, shape)), p.bytes, _bpv(p.bytes, volume), p.error.max_abs,
                          p.error.rmse, p.error.psnr, *image)
            table.ratio("cumulative bytes", "raw voxels")
            section.table(f"{volume.name} — Haar store, {label}", table)
            plot[f"haarvol, {label}"] = [(p.bytes, p.error.psnr) for _, _, p in levels]
            plot[f"box pyramid, {label}"] = [(p.bytes, p.error.psnr) for p in pyramid]
        first_label = STORE_CODECS[0][0]
        first_levels = streams[first_label][1]
        for level, shape, base in first_levels:
            if level == 0:
                continue
            table = Table(["method", "bytes", "bits/voxel", "max abs", "RMSE", "PSNR dB", "encode s"])
            for label, (_, levels, pyramid, _, _) in streams.items():
                p = next(p for lv, _, p in levels if lv == level)
                table.add(f"haarvol, {label}", p.bytes, _bpv(p.bytes, volume), p.error.max_abs, p.error.rmse,
                          p.error.psnr, None)
                q = pyramid[level]
                table.add(f"box pyramid, {label}", q.bytes, _bpv(q.bytes, volume), q.error.max_abs, q.error.rmse,
                          q.error.psnr, None)
            for name, point in lossy_codecs(volume, base.error.max_abs, _bpv(base.bytes, volume), floats,
                                            codecs).items():
                if isinstance(point, str):
                    table.add(name, point, None, None, None, None, None)
                    continue
                table.add(name, point.bytes, _bpv(point.bytes, volume), point.error.max_abs, point.error.rmse,
                          point.error.psnr, point.seconds)
                plot.setdefault(name.split(" (")[0], []).append((point.bytes, point.error.psnr))
            table.ratio("bytes", f"haarvol, {first_label}")
            section.table(f"{volume.name} — level {level} {'×'.join(map(str, shape))}: the same error "
                          f"(max abs {base.error.max_abs:g}) or rate, other ways", table)
        del floats
        table = Table(["method", "bytes", "bits/voxel", "encode s", "exact round trip"])
        lossless_lines[volume.name] = {}
        for label, (codec, levels, pyramid, exact, pyramid_exact) in streams.items():
            total = levels[-1][2].bytes
            table.add(f"haarvol, {label}", total, _bpv(total, volume), ctx.encode_seconds[ctx.store(volume, codec)],
                      exact)
            table.add(f"box pyramid, {label}, every level", pyramid[0].bytes, _bpv(pyramid[0].bytes, volume), None,
                      pyramid_exact)
            lossless_lines[volume.name][f"haarvol, {label}"] = total
        for name, result in lossless_codecs(volume, codecs).items():
            if isinstance(result, str):
                table.add(name, result, None, None, None)
                continue
            nbytes, seconds, exact = result
            table.add(name, nbytes, _bpv(nbytes, volume), seconds, exact)
            lossless_lines[volume.name][name] = nbytes
        table.ratio("bytes", f"haarvol, {first_label}")
        section.table(f"{volume.name} — the lossless endpoint (level 0, {raw:,} raw bytes)", table,
                      "The haarvol store's encode time includes computing every level's error figures.")

    def draw(axes: list[Any]) -> None:
        for ax, (name, plot) in zip(axes, curves.items()):
            for label, points in plot.items():
                points = [(b, p) for b, p in points if math.isfinite(p)]
                if points:
                    style = "o-" if label.startswith(("haarvol", "box")) else "s--"
                    ax.plot([b for b, _ in points], [p for _, p in points], style, label=label, markersize=4)
            for label, nbytes in lossless_lines[name].items():
                ax.axvline(nbytes, linestyle=":", linewidth=1, color="grey")
                short = label.replace(",", "") if label.startswith("haarvol") else label.split(",")[0]
                ax.annotate(short, (nbytes, ax.get_ylim()[0]), rotation=90, fontsize=6, va="bottom", ha="right")
            ax.set_xscale("log")
            ax.set_xlabel("bytes (cumulative for the streams; dotted: lossless sizes)")
            ax.set_ylabel("PSNR dB (voxel space)")
            ax.set_title(name)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=6)

    save_plot(ctx, section, "bench-rate-distortion.png", draw, panels=len(curves),
              title="Bytes against PSNR: Haar streams and box pyramids in Blosc and haarvol-coef, ZFP, SZ3")
    return section

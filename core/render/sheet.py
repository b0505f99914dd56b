"""Image-space error per level of a progressive stream, and the contact sheet.

:func:`render_levels` renders every level of a store (or of an in-memory decomposition
of a volume file or array) with one camera, one transfer function, one plane count and
one world size, and compares each image with the level-0 image: so the stream's "speed
against error" is also reported where a viewer sees it. Errors are on the displayed RGB
(premultiplied colour over a black background), in ``[0, 1]``: max absolute, RMSE, PSNR
with peak 1, and SSIM (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03, as
scikit-image's ``structural_similarity(gaussian_weights=True,
use_sample_covariance=False, data_range=1)``, averaged over the channels).

An anatomical ``view`` (``"left"``, ...: :data:`haarvol.scene.frames.VIEWS`) needs a source
with a world frame: every level is turned to its closest canonical (RAS+) axes
(:func:`haarvol.scene.frames.to_canonical`, a view of the array) and the camera looks from
that side of the patient, so the same head stored flipped or transposed renders the same
image, bit for bit; a source with the unknown frame is refused.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.encoder.layout import default_levels
from haarvol.errors import InvalidInputError, MissingDependencyError
from haarvol.io.sources.formats import open_volume
from haarvol.render.camera import Camera, anatomical_orientation
from haarvol.render.geometry import default_planes, prepare
from haarvol.render.reference import resolve_transfer
from haarvol.render.transfer import TransferFunction
from haarvol.scene.frames import canonical_axes, canonical_geometry, index_directions, to_canonical
from haarvol.store.bytes import is_store
from haarvol.stream.refine import HaarStore, open_store
from haarvol.transform.haar import forward, inverse
from haarvol.volume.geometry import Geometry, geometry_of
from haarvol.volume.stats import Modality, ValueStats

if TYPE_CHECKING:
    from haarvol.render.gl import Renderer
    from haarvol.stream.refine import HaarStore

__all__ = ["ImageError", "image_error", "ssim", "LevelData", "LevelRender", "iter_levels", "render_levels",
           "contact_sheet", "to_rgb8", "save_png", "require_pillow"]


@dataclass(frozen=True)
class ImageError:
    """Error of an image against a reference, on displayed RGB in [0, 1]."""

    max_abs: float
    rmse: float
    psnr: float    # dB, peak 1; inf when identical
    ssim: float    # 1 when identical


def display(image: ArrayLike, background: Sequence[float] = (0.0, 0.0, 0.0)) -> NDArray[np.float64]:
    """Premultiplied RGBA composited over ``background``: float64 RGB."""
    rgba = np.asarray(image, np.float64)
    rgb: NDArray[np.float64] = rgba[..., :3] + (1.0 - rgba[..., 3:4]) * np.asarray(background, np.float64)
    return rgb


def _gaussian_filter(image: NDArray[np.float64], sigma: float = 1.5, truncate: float = 3.5) -> NDArray[np.float64]:
    """Separable Gaussian filter over the first two axes, edges mirrored as scipy's
    ``mode="reflect"``."""
    radius = int(truncate * sigma + 0.5)
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps /= taps.sum()
    out = image
    for axis in (0, 1):
        pad = [(0, 0)] * out.ndim
        pad[axis] = (radius, radius)
        padded = np.pad(out, pad, mode="symmetric")
        n = out.shape[axis]
        out = sum(w * np.take(padded, np.arange(k, k + n), axis=axis) for k, w in enumerate(taps))
    return out


def ssim(reference: ArrayLike, image: ArrayLike, *, data_range: float = 1.0) -> float:
    """Mean structural similarity of two ``(h, w[, c])`` float images (see the module)."""
    x = np.asarray(reference, np.float64)
    y = np.asarray(image, np.float64)
    if x.shape != y.shape:
        raise InvalidInputError(f"image shapes differ: {x.shape} vs {y.shape}")
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    ux, uy = _gaussian_filter(x), _gaussian_filter(y)
    vx = _gaussian_filter(x * x) - ux * ux
    vy = _gaussian_filter(y * y) - uy * uy
    vxy = _gaussian_filter(x * y) - ux * uy
    s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
    crop = 5  # half the 11-tap window: scikit-image leaves out the border it cannot fill
    if min(s.shape[:2]) > 2 * crop:
        s = s[crop:-crop, crop:-crop]
    return float(s.mean())


def image_error(reference: ArrayLike, image: ArrayLike) -> ImageError:
    """Error of ``image`` against ``reference`` (both premultiplied RGBA), over black."""
    a, b = display(reference), display(image)
    if a.shape != b.shape:
        raise InvalidInputError(f"image shapes differ: {a.shape} vs {b.shape}")
    diff = np.abs(a - b)
    rmse = float(np.sqrt(np.mean(diff * diff)))
    psnr = math.inf if rmse == 0 else 20.0 * math.log10(1.0 / rmse)
    return ImageError(float(diff.max()), rmse, psnr, 1.0 if rmse == 0 else ssim(a, b))


# -- the levels of a source -------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LevelData:
    """One level of a source, coarsest first."""

    level: int
    data: NDArray[Any]
    spacing: tuple[float, ...]   # (dz, dy, dx) of this level: the full spacing times 2**level
    extent: tuple[float, ...]    # (z, y, x) world size of the full-resolution volume
    nbytes: int                  # bytes needed to reach this level (cumulative)
    geometry: Geometry           # this level's world frame
    values: ValueStats | None = None    # a store's recorded value statistics (of level 0)
    modality: Modality | None = None    # a store's recorded modality
    modality_hint: str | None = None    # a volume file's hint (its source's ``modality_hint``)

    def canonical(self) -> LevelData:
        """This level turned to its closest canonical axes (see the module docstring): the
        data a view of it, spacing, extent and geometry turned with it."""
        order, _ = canonical_axes(self.geometry)
        return replace(self, data=to_canonical(self.data, self.geometry), spacing=tuple(self.spacing[a] for a in order),
                       extent=tuple(self.extent[a] for a in order),
                       geometry=canonical_geometry(self.geometry, self.data.shape))


def iter_levels(source: HaarStore | str | Path | ArrayLike, *, level: int = 0, spacing: Sequence[float] | None = None,
                options: Mapping[str, str | int] | None = None) -> Iterator[LevelData]:
    """The levels of ``source`` from the coarsest down to ``level``.

    ``source``: a store (opened, or a path or URL to one: bytes are those fetched), or a
    volume file or array (decomposed in memory with the encoder's default levels; no
    stream, so bytes are those of the level's own voxels: the file's voxel bytes at 0);
    ``options`` are the reader options of a volume file (``{"series": "3"}``). A
    ``spacing`` given replaces the source's world frame by the unknown frame of it.
    """

    if isinstance(source, (str, Path)) and is_store(str(source)):
        source = open_store(str(source))
    if isinstance(source, HaarStore):
        if options:
            raise InvalidInputError(f"{source.url}: a store takes no reader options ({', '.join(options)}: they "
                                    "choose what to read from a volume file, which its encode already did)")
        full = tuple(float(s) for s in source.spacing)
        extent = tuple(n * s for n, s in zip(source.shape[:3], full))
        for result in source.refine(source.request(level)):
            scale = 1 << result.level
            yield LevelData(result.level, result.data, tuple(s * scale for s in full), extent, result.bytes_fetched,
                            source.geometry.level(result.level), source.meta.values, source.meta.modality)
        return

    if isinstance(source, (str, Path)):

        proxy = open_volume(source, budget=None, **(options or {}))
        data = proxy[...]
        full = tuple(float(s) for s in (spacing or proxy.spacing))
        geometry = Geometry.from_spacing(full) if spacing else geometry_of(proxy.source)
        hint: str | None = getattr(proxy.source, "modality_hint", None)
    else:
        hint = None
        data = np.asarray(source)
        full = tuple(float(s) for s in (spacing or (1.0, 1.0, 1.0)))
        geometry = Geometry.from_spacing(full)
    channel_axis = -1 if data.ndim == 4 else None
    levels = default_levels(data.shape[:3])
    if not 0 <= level <= levels:
        raise InvalidInputError(f"level {level} is outside 0..{levels} for a volume of shape {data.shape}")
    dec = forward(data, levels, channel_axis=channel_axis)
    extent = tuple(n * s for n, s in zip(data.shape[:3], full))
    for k in range(levels, level - 1, -1):
        scaled = tuple(s * (1 << k) for s in full)
        voxels = data if k == 0 else inverse(dec, k)
        yield LevelData(k, voxels, scaled, extent, int(voxels.nbytes), geometry.level(k), modality_hint=hint)


@dataclass(frozen=True, eq=False)
class LevelRender:
    """One level's image and its figures."""

    level: int
    shape: tuple[int, ...]
    nbytes: int
    image: NDArray[np.float32]    # (h, w, 4), premultiplied RGBA
    seconds: float                # texture upload + draw + read back
    error: ImageError | None      # against the finest level rendered


def render_levels(source: HaarStore | str | Path | ArrayLike, renderer: Renderer, *, camera: Camera | None = None,
                  transfer: TransferFunction | str | None = None, method: str = "planes3d",
                  planes: int | None = None, spacing: Sequence[float] | None = None,
                  level: int = 0, every: bool = True, window: tuple[float, float] | None = None,
                  options: Mapping[str, str | int] | None = None, view: str | None = None,
                  jitter: bool = True) -> list[LevelRender]:
    """Render the levels of ``source`` (see :func:`iter_levels`) down to ``level``,
    coarsest first, each compared with the finest (``every=False``: only the finest,
    with no error figures); ``window`` (width, centre) replaces the transfer function's.
    ``view``: an anatomical view (see the module docstring), replacing the camera's
    azimuth and elevation (its projection, zoom and distance kept). ``jitter``: as
    :meth:`Renderer.render` (per-pixel plane offsets; ``False``: fixed depths).

    Every level is drawn at the full volume's world size with the same camera, the same
    plane count (``planes3d``: one per full-resolution spacing of depth unless given;
    ``stacks2d``: each level's own slices unless given) and one transfer function: an
    open window and the ``auto`` preset's statistics (where a store recorded none) are taken
    from the finest level rendered, and the opacity unit is the
    full-resolution spacing, so the finest image is exactly what
    :meth:`Renderer.render` draws of that level's data alone.
    """
    camera = camera or Camera()
    items = []
    for item in iter_levels(source, level=level, spacing=spacing, options=options):
        if view is not None:
            if item.geometry.frame == "unknown":   # checked on the coarsest level, before the rest is read
                where = source.url if isinstance(source, HaarStore) else (
                    str(source) if isinstance(source, (str, Path)) else "the volume")
                raise InvalidInputError(f"--view {view}: {where} has no anatomical orientation (its world frame is "
                                        f"unknown, source: {item.geometry.source_frame}); use --azimuth and "
                                        "--elevation")
            item = item.canonical()
        if every or item.level == level:
            items.append(item)
    if not items:
        raise InvalidInputError("the source has no levels to render")
    finest = items[-1]
    if view is not None:
        camera = replace(camera, orientation=anatomical_orientation(view, index_directions(finest.geometry)))
    full_spacing = min(finest.spacing) / (1 << finest.level)
    finest_prepared = prepare(finest.data, finest.spacing, extent=finest.extent)
    tf = resolve_transfer(transfer, finest_prepared, window, stats=finest.values, modality=finest.modality,
                          hint=finest.modality_hint)
    if not (isinstance(transfer, TransferFunction) and transfer.unit):
        tf = tf.with_unit(full_spacing)
    count = planes
    if count is None and method == "planes3d":
        count = default_planes(camera.frame(finest_prepared.box, renderer.size), finest_prepared.box, full_spacing)
    renders: list[LevelRender] = []
    for item in items:
        prepared = finest_prepared if item is finest else prepare(item.data, item.spacing, extent=item.extent)
        start = time.perf_counter()
        image = renderer.render(prepared, transfer=tf, camera=camera, method=method, planes=count, jitter=jitter)
        renders.append(LevelRender(item.level, tuple(item.data.shape), item.nbytes, image,
                                   time.perf_counter() - start, None))
    if not every:
        return renders
    reference = renders[-1].image
    return [LevelRender(r.level, r.shape, r.nbytes, r.image, r.seconds, image_error(reference, r.image))
            for r in renders]


# -- pictures -------------------------------------------------------------------------


def require_pillow() -> Any:
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError as exc:
        raise MissingDependencyError(f"writing PNG images needs Pillow ({exc}): pip install 'haarvol[render]'") from exc
    return Image, ImageDraw, ImageFont


def to_rgb8(image: ArrayLike, background: Sequence[float] = (0.0, 0.0, 0.0)) -> NDArray[np.uint8]:
    """Premultiplied float RGBA over ``background``, as ``(h, w, 3)`` uint8."""
    return np.clip(display(image, background) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def save_png(image: ArrayLike, path: str | Path, background: Sequence[float] = (0.0, 0.0, 0.0)) -> Path:
    Image, _, _ = require_pillow()
    path = Path(path)
    Image.fromarray(to_rgb8(image, background), "RGB").save(path)
    return path


def _font(size: int) -> Any:
    _, _, ImageFont = require_pillow()
    try:
        return ImageFont.load_default(size=size)   # scalable (Pillow >= 10.1 with FreeType)
    except (TypeError, OSError, AttributeError):
        return ImageFont.load_default()


def _format_bytes(n: int) -> str:
    for unit, scale in (("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}".replace(".0 ", " ")
    return f"{n} B"


def contact_sheet(renders: Sequence[LevelRender], *, title: str = "",
                  background: Sequence[float] = (0.0, 0.0, 0.0)) -> Any:
    """One tile per level, coarsest first, each captioned with its level, shape, bytes,
    PSNR and SSIM against the finest; returns a Pillow image."""
    Image, ImageDraw, _ = require_pillow()
    height, width = renders[0].image.shape[:2]
    gap = 8
    font_size = max(11, min(28, width // 14, 12 + width // 64))   # 16 px at 256 wide, 24 at 768
    font, title_font = _font(font_size), _font(font_size + 2)
    line = font_size + 4
    caption = 4 * line + gap
    top = (line + 2 + gap) if title else gap
    sheet = Image.new("RGB", (gap + len(renders) * (width + gap), top + height + caption), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((gap, gap // 2), title, fill=(235, 235, 235), font=title_font)
    for k, render in enumerate(renders):
        x = gap + k * (width + gap)
        sheet.paste(Image.fromarray(to_rgb8(render.image, background), "RGB"), (x, top))
        error = render.error
        psnr = "exact" if error is None or math.isinf(error.psnr) else f"{error.psnr:.1f} dB"
        lines = [f"level {render.level}  {'x'.join(map(str, render.shape[:3]))}",
                 f"{_format_bytes(render.nbytes)}",
                 f"PSNR {psnr}",
                 f"SSIM {error.ssim:.3f}" if error is not None else ""]
        for j, text in enumerate(lines):
            draw.text((x, top + height + 4 + j * line), text, fill=(235, 235, 235) if j == 0 else (190, 190, 190),
                      font=font)
    return sheet

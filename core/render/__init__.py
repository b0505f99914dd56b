"""haarvol.render: the headless slice renderer (``pip install 'haarvol[render]'``).

The seed thesis' two texture-mapping methods on moderngl with an offscreen EGL
context (Mesa llvmpipe without a GPU): ``"planes3d"``, view-aligned planes through a
3-D texture, and ``"stacks2d"``, the axis-aligned stack of 2-D textures most facing the
viewer; a numpy reference of the same compositing; the image-space error of every
level of a progressive stream, and its contact sheet. See ``docs/RENDER.md``.

Names load on first use, so ``import haarvol.render`` (and ``import haarvol``) costs
nothing and needs neither moderngl nor Pillow until a renderer or a PNG is made.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Renderer": "gl", "GLVolume": "gl", "NoGLContextError": "gl",
    "Camera": "camera", "Frame": "camera",
    "TransferFunction": "transfer", "preset": "transfer", "PRESETS": "transfer", "correct_opacity": "transfer",
    "prepare": "geometry", "Prepared": "geometry", "METHODS": "geometry",
    "render_reference": "reference", "composite_along_axis": "reference",
    "ImageError": "sheet", "image_error": "sheet", "ssim": "sheet", "LevelRender": "sheet",
    "render_levels": "sheet", "contact_sheet": "sheet", "to_rgb8": "sheet", "save_png": "sheet",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'haarvol.render' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

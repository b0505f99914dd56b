"""The headless slice renderer (``haarvol[render]``): takes levels and a camera, gives images
by the thesis' two texture-slicing methods (moderngl on EGL) and their numpy reference."""

from __future__ import annotations

import importlib
from typing import Any

# names load on first use (PEP 562): importing haarvol.render needs neither moderngl nor
# Pillow until a renderer or a PNG is made; methods and tolerances: docs/RENDER.md
_EXPORTS = {
    "Renderer": "gl", "GLVolume": "gl", "NoGLContextError": "gl",
    "Camera": "camera", "Frame": "camera",
    "TransferFunction": "transfer", "preset": "transfer", "PRESETS": "transfer", "correct_opacity": "transfer",
    "prepare": "geometry", "Prepared": "geometry", "METHODS": "geometry",
    "render_reference": "reference", "composite_along_axis": "reference", "ray_march": "raymarch",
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

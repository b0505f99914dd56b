"""The display window of an export: the one mapping from data values to display values.

A window ``(low, high)`` (data values, ``low < high``) maps a value ``v`` to
``w = (v - low) / (high - low)`` clipped to ``[0, 1]``, computed in float32. The outputs
that show values hold what it gives: an OpenVDB density grid and an EXR slice ``w``
itself, a PNG or TIFF slice and the multi-page TIFF the 8 bits ``floor(255 w + 0.5)``
(``low`` is 0, ``high`` 255, rounded as :func:`haarvol.render.sheet.to_rgb8` rounds). Every
channel gets the same window. ``"auto"`` (:func:`auto_window`) is the window of the ``auto``
transfer preset (:func:`haarvol.render.transfer.auto_transfer`): from the statistics and
modality the encoder recorded, so the same for every level. Without a window (:func:`default_window` gives none) every
output holds the level's values as they are; the USD stage holds no values (it points at
the ``.vdb`` files) and :func:`haarvol.io.exports.pyvista.to_pyvista` always the values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from haarvol.errors import InvalidInputError
from haarvol.volume.stats import Modality, ValueStats, guess_modality, value_stats

__all__ = ["AUTO", "Window", "checked_window", "auto_window", "default_window", "windows_by_default",
           "window_fraction", "display_values",
           "display_dtype"]

Window = tuple[float, float]
AUTO = "auto"


def checked_window(window: Sequence[float], where: str) -> Window:
    """``window`` as ``(low, high)`` floats; InvalidInputError naming ``where`` unless both are
    finite and ``low < high``."""
    if len(window) != 2:
        raise InvalidInputError(f"{where}: window must be (low, high), got {tuple(window)}")
    low, high = (float(w) for w in window)
    if not (math.isfinite(low) and math.isfinite(high) and high > low):
        raise InvalidInputError(f"{where}: window must be (low, high) with low < high, got {tuple(window)}")
    return low, high


def auto_window(stats: ValueStats | None, modality: Modality | None, data: NDArray[Any]) -> Window:
    """The ``auto`` preset's window, from the recorded ``stats`` and ``modality`` (a store's
    ``meta.values``/``meta.modality``); a store written before they were recorded gives
    ``None`` for both and the window comes from ``data`` (exact percentiles of a level)."""
    from haarvol.render.transfer import auto_transfer

    if stats is None:
        stats = value_stats(data)
        modality = modality or guess_modality(None, stats)
    return auto_transfer(modality, stats).window_ends()


def default_window(stats: ValueStats | None, modality: Modality | None, data: NDArray[Any]) -> Window | None:
    """The window of a level when none is given (and ``--raw`` is not): the ``auto`` one
    (:func:`auto_window`) when the source declared its modality (a DICOM Modality tag, a
    NIfTI text naming CT or MR), so that a CT's grid is not a fog of active -1024 voxels;
    else none, every output holding the values as they are (which is why ``export`` checks
    up front that each output can hold the store's dtype). The one place the default is
    decided."""
    return auto_window(stats, modality, data) if windows_by_default(modality) else None


def windows_by_default(modality: Modality | None) -> bool:
    """Whether :func:`default_window` windows a store of ``modality``: one the source declared
    as CT or MR. A modality only guessed from the values (or unknown) keeps the values."""
    # guess_modality says "from the source" for exactly the modalities a source declared
    return modality is not None and modality.name != "unknown" and modality.reason.startswith("from the source")


def window_fraction(values: ArrayLike, window: Window) -> NDArray[np.float32]:
    """``w``, float32 in ``[0, 1]``, of every value (see the module docstring)."""
    low, high = window
    fraction: NDArray[np.float32] = (np.asarray(values, np.float32) - np.float32(low)) / np.float32(high - low)
    np.clip(fraction, 0.0, 1.0, out=fraction)
    return fraction


def display_dtype(fmt: str) -> np.dtype[Any]:
    """What a windowed image of format ``fmt`` (``png``, ``tif``, ``tiff``, ``exr``) holds:
    EXR the fraction ``w`` as float32, the others 8 bits."""
    return np.dtype(np.float32) if fmt.lower().lstrip(".") == "exr" else np.dtype(np.uint8)


def display_values(values: ArrayLike, window: Window, fmt: str) -> NDArray[Any]:
    """``values`` windowed for an image of format ``fmt`` (:func:`display_dtype`)."""
    fraction = window_fraction(values, window)
    if display_dtype(fmt) == np.float32:
        return fraction
    fraction *= np.float32(255.0)
    fraction += np.float32(0.5)
    return fraction.astype(np.uint8)  # truncation of values in [0.5, 255.5]: floor

"""``haarvol bench``: one command that measures every figure and writes one report.

Ten sections (:data:`SECTIONS`), on the Colin27 MRI sample and a 512³ CT phantom
(tiny versions with ``quick``) and, for the codecs, more samples: rate against
distortion, speed against error, the transform, out-of-core encoding, rendering,
Blender, coefficient coding (``haarvol-coef``), the error-bounded lossy mode, paged
access and scene exports. Every comparison is measured in the same run and shown as
absolute figures and as ratios; plots are PNGs beside the report.
Heavy backends (matplotlib, imagecodecs, PyWavelets, moderngl, bpy, dask) load lazily.
"""

from __future__ import annotations

from haarvol.bench.runner import SECTIONS, run

__all__ = ["SECTIONS", "run"]

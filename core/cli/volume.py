"""TODO docstring."""

from __future__ import annotations

from __future__ import annotations
import argparse
import math
import sys
import time
from typing import TYPE_CHECKING, Sequence
import numpy as np
from . import __version__
from .errors import HaarvolError
from .haar import Decomposition, compiled_kernel_available, forward, inverse
from .metrics import LevelFigures, error_stats, expand
from .plan import MODES, max_levels


def _describe(proxy) -> dict:
    source = proxy.source
    return {
        "path": source.name,
        "format": source.format,
        "shape": list(source.shape),
        "axes": "zyxc" if source.channels > 1 else "zyx",
        "dtype": str(source.dtype),
        "channels": source.channels,
        "bit_depths": list(getattr(source, "bit_depths", ())) or None,
        "spacing": list(source.spacing),
        "nbytes": int(proxy.nbytes),
    }


def _info(args: argparse.Namespace) -> int:
    import json

    from .io.registry import open_volume

    if _is_store(args.path):
        return _store_info(args)
    from .volumeops import stderr_progress, value_range

    proxy = open_volume(args.path, budget=args.memory_budget)
    info = _describe(proxy)
    progress = stderr_progress("info: value range", 256 << 20, info["nbytes"])
    found = value_range(proxy.source, budget=args.memory_budget, progress=progress)
    info["min"], info["max"], info["non_finite"] = list(found.minimum), list(found.maximum), found.non_finite
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    for key in ("path", "format", "shape", "axes", "dtype", "channels", "bit_depths", "spacing", "nbytes",
                "min", "max", "non_finite"):
        if info[key] is not None:
            print(f"{key:>10}: {info[key]}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from .io.registry import open_volume
    from .volumeops import convert, stderr_progress

    proxy = open_volume(args.source, budget=args.memory_budget)
    progress = stderr_progress("convert", 256 << 20, proxy.nbytes)
    start = time.perf_counter()
    target = convert(proxy.source, args.destination, budget=args.memory_budget, progress=progress,
                     source_paths=[args.source])
    seconds = time.perf_counter() - start
    print(f"wrote {target} ({proxy.nbytes:,} bytes of voxels in {seconds:.2f} s)")
    return 0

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


_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def parse_bytes(text: str) -> int:
    """``"512M"``, ``"2G"``, ``"1048576"`` -> bytes (binary units)."""
    value = text.strip().upper().removesuffix("IB").removesuffix("B")
    unit = value[-1:] if value[-1:] in _UNITS else ""
    try:
        number = float(value[: len(value) - len(unit)])
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (use e.g. 256M or 2G)") from None
    if number <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return int(number * _UNITS[unit])


def parse_roi(text: str) -> tuple[tuple[int, int], ...]:
    """``"z0:z1,y0:y1,x0:x1"`` (full-resolution voxels) -> ``((z0, z1), (y0, y1), (x0, x1))``."""
    try:
        parts = [tuple(int(v) for v in part.split(":")) for part in text.split(",")]
    except ValueError:
        raise InvalidInputError(f"roi {text!r}: expected z0:z1,y0:y1,x0:x1 (integers)") from None
    if len(parts) != 3 or any(len(p) != 2 or p[1] <= p[0] or p[0] < 0 for p in parts):
        raise InvalidInputError(f"roi {text!r}: expected z0:z1,y0:y1,x0:x1 with 0 <= start < stop")
    return tuple(parts)  # type: ignore[return-value]


def argparse_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """An argparse type from a parser raising InvalidInputError (argparse prints the message)."""

    def convert(text: str) -> Any:
        try:
            return parse(text)
        except InvalidInputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = parse.__name__
    return convert


def _numbers(count: int, separator: str, what: str) -> Callable[[str], tuple[float, ...]]:
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(separator))
        except ValueError:
            values = ()
        if len(values) != count or not all(math.isfinite(v) for v in values):
            raise InvalidInputError(f"{what} {text!r}: expected {count} numbers separated by {separator!r}")
        return values

    parse.__name__ = what
    return parse

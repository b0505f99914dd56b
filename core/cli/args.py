"""Argument helpers every command shares: sizes (``--memory-budget``), regions (``--roi``),
reader options (``--series``), number lists, and argparse types from haarvol's own parsers."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from typing import TypeAlias, TypeVar

from haarvol.errors import InvalidInputError

_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}

# what ``add_subparsers()`` returns, on which each command adds its parser (a string: the
# class is not subscriptable at run time)
Commands: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"

T = TypeVar("T")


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


def argparse_type(parse: Callable[[str], T]) -> Callable[[str], T]:
    """An argparse type from a parser raising InvalidInputError (argparse prints the message)."""

    def convert(text: str) -> T:
        try:
            return parse(text)
        except InvalidInputError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = parse.__name__
    return convert


def number_list(count: int, separator: str, what: str) -> Callable[[str], tuple[float, ...]]:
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


# below this the page cache holds a handful of 512-byte pages and a read takes 100x longer
MIN_MEMORY_BUDGET = 8 << 20


def parse_memory_budget(text: str) -> int:
    """A ``--memory-budget``: a size, raised to :data:`MIN_MEMORY_BUDGET` with a warning."""
    budget = parse_bytes(text)
    if budget < MIN_MEMORY_BUDGET:
        print(f"haarvol: warning: --memory-budget {text} is below the minimum; using {MIN_MEMORY_BUDGET >> 20}M",
              file=sys.stderr)
        return MIN_MEMORY_BUDGET
    return budget


def add_memory_budget(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--memory-budget", type=parse_memory_budget, default=None, metavar="SIZE",
                        help="memory for the page cache and working buffers, e.g. 256M (default: 1/8 of RAM, "
                             f"64M..4G; at least {MIN_MEMORY_BUDGET >> 20}M)")


def add_roi(parser: argparse.ArgumentParser) -> None:
    from haarvol.stream.requests import parse_roi  # the store's stack: for the commands that take --roi

    parser.add_argument("--roi", type=argparse_type(parse_roi), default=None, metavar="z0:z1,y0:y1,x0:x1",
                        help="a region in full-resolution voxels")


# the reader options (haarvol.io.sources.base.Format.options) as flags, with their help; a
# format that does not take one refuses it
READER_OPTIONS = {
    "series": "the series to read from a folder of several (DICOM): its SeriesNumber, SeriesInstanceUID or "
              "SeriesDescription (the error for a folder of several lists them)",
}


def add_reader_options(parser: argparse.ArgumentParser) -> None:
    """The flags of :data:`READER_OPTIONS` (``--series``), for a command that reads a source."""
    for name, what in READER_OPTIONS.items():
        parser.add_argument(f"--{name}", default=None, metavar=name.upper(), help=what)


def reader_options(args: argparse.Namespace) -> dict[str, str]:
    """The reader options given on the command line, as ``open_source`` takes them."""
    return {name: value for name in READER_OPTIONS if (value := getattr(args, name, None)) is not None}


def add_json(parser: argparse.ArgumentParser, what: str = "print JSON for machines") -> None:
    parser.add_argument("--json", action="store_true", help=what)

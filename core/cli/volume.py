"""The volume-file commands: ``haarvol info`` (also of a store) and ``haarvol convert``."""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

from haarvol.cli.args import Commands, add_json, add_memory_budget, add_reader_options, reader_options
from haarvol.errors import InvalidInputError
from haarvol.io.sources.formats import READ_FORMATS, open_volume
from haarvol.volume.geometry import geometry_of, shortest
from haarvol.volume.ops import streaming_budget
from haarvol.volume.source import VolumeProxy


def _describe(proxy: VolumeProxy) -> dict[str, Any]:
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
        "geometry": geometry_of(source).summary(),
    }


def _is_store(path: str) -> bool:
    """:func:`~haarvol.store.bytes.is_store`, without loading the store's stack (HTTP, threads)
    for a plain file, which is never a store."""
    if os.path.isfile(path):
        return False
    from haarvol.store.bytes import is_store

    return is_store(path)


def _info(args: argparse.Namespace) -> int:
    import json

    if _is_store(args.path):
        if reader_options(args):
            raise InvalidInputError(f"{args.path}: a store takes no --{' --'.join(reader_options(args))} (it chooses "
                                    "what to read from a volume file, which its encode already did)")
        from haarvol.cli.store import _store_info  # the store's stack, for stores only

        return _store_info(args)
    from haarvol.cli.progress import stderr_progress
    from haarvol.volume.ops import value_range

    # one pass in file order: a page cache of a few slabs, whatever the budget
    proxy = open_volume(args.path, budget=streaming_budget(args.memory_budget), **reader_options(args))
    info = _describe(proxy)
    progress = stderr_progress("info: value range", 256 << 20, info["nbytes"])
    found = value_range(proxy.source, budget=args.memory_budget, progress=progress)
    info["min"], info["max"], info["non_finite"] = list(found.minimum), list(found.maximum), found.non_finite
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    info["spacing"] = "(" + ", ".join(shortest(s) for s in info["spacing"]) + ") mm (dz, dy, dx)"
    for key in ("path", "format", "shape", "axes", "dtype", "channels", "bit_depths", "spacing", "nbytes",
                "min", "max", "non_finite"):
        if info[key] is not None:
            print(f"{key:>10}: {info[key]}")
    for label, text in geometry_of(proxy.source).describe():
        print(f"{label:>10}: {text}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from haarvol.cli.progress import stderr_progress
    from haarvol.volume.ops import convert

    proxy = open_volume(args.source, budget=streaming_budget(args.memory_budget), **reader_options(args))
    progress = stderr_progress("convert", 256 << 20, proxy.nbytes)
    start = time.perf_counter()
    target = convert(proxy.source, args.destination, budget=args.memory_budget, progress=progress,
                     source_paths=[args.source])
    seconds = time.perf_counter() - start
    print(f"wrote {target} ({proxy.nbytes:,} bytes of voxels in {seconds:.2f} s)")
    return 0


def add_info(commands: Commands) -> None:
    """``haarvol info PATH``."""
    info = commands.add_parser("info", help="describe a volume file: format, shape, dtype, spacing, value range",
                               description="Describe PATH; the value range is computed out-of-core.")
    info.add_argument("path", help="a haarvol store, or a volume: " + READ_FORMATS.as_help())
    add_json(info, "print JSON for machines")
    add_memory_budget(info)
    add_reader_options(info)
    info.set_defaults(run=_info)


def add_convert(commands: Commands) -> None:
    """``haarvol convert SOURCE DESTINATION``."""
    from haarvol.io.sources.writers import WRITE_FORMATS

    convert = commands.add_parser("convert", help="convert a volume between formats, slab by slab",
                                  description="Convert SOURCE to DESTINATION; formats follow the extensions.")
    convert.add_argument("source", help="a volume: " + READ_FORMATS.as_help())
    convert.add_argument("destination", help="a format haarvol writes: " + WRITE_FORMATS.as_help())
    add_memory_budget(convert)
    add_reader_options(convert)
    convert.set_defaults(run=_convert)

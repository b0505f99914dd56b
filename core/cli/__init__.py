"""The ``haarvol`` command: takes a command line, gives an exit status (0 ok, 2 a clear
error). Each command is one module here, its parser beside the function that runs it."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from haarvol._version import __version__
from haarvol.cli.bench import add_bench
from haarvol.cli.export import add_export
from haarvol.cli.render import add_render
from haarvol.cli.store import add_decode, add_encode, add_serve, add_stream, add_verify
from haarvol.cli.transform import add_transform
from haarvol.cli.volume import add_convert, add_info
from haarvol.errors import HaarvolError

COMMANDS = (add_transform, add_info, add_convert, add_encode, add_stream, add_decode, add_serve, add_verify,
            add_bench, add_render, add_export)


def parser() -> argparse.ArgumentParser:
    """The whole command line: one subcommand per entry of :data:`COMMANDS`."""
    command_line = argparse.ArgumentParser(
        prog="haarvol",
        description="Progressive, out-of-core 3-D Haar wavelet volumes: coarse preview first, exact at the end.",
    )
    command_line.add_argument("--version", action="version", version=f"haarvol {__version__}")
    commands = command_line.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(commands)
    return command_line


def main(argv: Sequence[str] | None = None) -> int:
    command_line = parser()
    args = command_line.parse_args(argv)
    if args.command is None:
        command_line.print_help()
        return 0
    try:
        status: int = args.run(args)
        return status
    except HaarvolError as exc:
        print(f"haarvol {args.command}: error: {exc}", file=sys.stderr)
        return 2


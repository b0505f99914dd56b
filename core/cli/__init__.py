"""The ``haarvol`` command: takes a command line, gives an exit status (see :data:`EXIT`).
Each command is one module here, its parser beside the function that runs it; running a
command imports its module alone (``haarvol info FILE`` loads no store, codec or export code)."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import warnings
from collections.abc import Iterable, Sequence
from typing import TextIO

from haarvol._version import __version__
from haarvol.errors import HaarvolError, HaarvolWarning

# command -> the module of haarvol.cli whose add_<command> adds its parser, in the order of the help
COMMANDS = {"transform": "transform", "info": "volume", "convert": "volume", "encode": "store", "stream": "store",
            "decode": "store", "serve": "store", "verify": "store", "bench": "bench", "render": "render",
            "export": "export"}

# Exit statuses, the same for every command: 0 done; 1 a store that verify found damaged;
# 2 a clear error (bad input, a file that cannot be read or written, a missing optional
# backend, a busy port); 3 an incomplete store (verify); 130 interrupted (Ctrl-C); 141 the
# reader of stdout went away (``| head``), as for a program killed by SIGPIPE.
EXIT = {"ok": 0, "damaged": 1, "error": 2, "incomplete": 3, "interrupted": 130, "broken pipe": 141}

# Ctrl-C during these leaves a store that --resume finishes
_RESUMABLE = {"encode"}


def parser(commands: Iterable[str] = COMMANDS) -> argparse.ArgumentParser:
    """The command line with the subcommands ``commands`` (default: all of :data:`COMMANDS`)."""
    command_line = argparse.ArgumentParser(
        prog="haarvol",
        description="Progressive, out-of-core 3-D Haar wavelet volumes: coarse preview first, exact at the end.",
        epilog="exit status: 0 ok, 1 damaged store (verify), 2 error, 3 incomplete store (verify), "
               "130 interrupted, 141 broken pipe",
    )
    command_line.add_argument("--version", action="version", version=f"haarvol {__version__}")
    subcommands = command_line.add_subparsers(dest="command", metavar="COMMAND")
    for name in commands:
        getattr(importlib.import_module(f"haarvol.cli.{COMMANDS[name]}"), f"add_{name}")(subcommands)
    return command_line


def _needed(words: Sequence[str]) -> Iterable[str]:
    """The subcommands that parsing ``words`` needs: the one they run (their first word: the
    top level has no option that takes a value), none for a leading ``--version``, all for
    the rest (help, usage errors)."""
    if words[:1] and words[0] in COMMANDS:
        return words[:1]
    return () if words[:1] == ["--version"] else COMMANDS


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; every failure a user can cause is one line on stderr and an
    exit status from :data:`EXIT`, never a traceback."""
    words = sys.argv[1:] if argv is None else list(argv)
    command_line = parser(_needed(words))
    args = command_line.parse_args(words)
    if args.command is None:
        command_line.print_help()
        return EXIT["ok"]
    try:
        with warnings.catch_warnings():
            _warn_in_one_line(args.command)
            status: int = args.run(args)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler below
        return status
    except HaarvolError as exc:
        return _fail(args.command, str(exc))
    except KeyboardInterrupt:
        hint = "; run the same command with --resume to finish it" if args.command in _RESUMABLE else ""
        _fail(args.command, f"interrupted{hint}")
        return EXIT["interrupted"]
    except BrokenPipeError:
        # stdout's reader is gone: say nothing more on it (Python would complain at exit)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT["broken pipe"]
    except ImportError as exc:  # an optional backend of a backend (fsspec's s3fs, gcsfs ...)
        return _fail(args.command, f"a module it needs is not installed: {exc}")
    except OSError as exc:
        return _fail(args.command, describe_os_error(exc))


def _warn_in_one_line(command: str) -> None:
    """Print every :class:`HaarvolWarning` as one line (``haarvol COMMAND: warning: ...``);
    other warnings as Python prints them. Call inside ``warnings.catch_warnings()``."""
    python_prints = warnings.showwarning

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: TextIO | None = None, line: str | None = None) -> None:
        if issubclass(category, HaarvolWarning):
            print(f"haarvol {command}: warning: {message}", file=sys.stderr)
        else:
            python_prints(message, category, filename, lineno, file, line)

    warnings.simplefilter("always", HaarvolWarning)
    warnings.showwarning = show


def describe_os_error(exc: OSError) -> str:
    """``path: reason`` from an OSError, in words (a port ``serve`` cannot bind is its own
    error, raised where the server is made)."""
    reason = exc.strerror or str(exc)
    if exc.filename is not None:
        return f"{exc.filename}: {reason}"
    return reason


def _fail(command: str, message: str) -> int:
    try:
        print(f"haarvol {command}: error: {message}", file=sys.stderr)
    except OSError:  # stderr itself is gone
        pass
    return EXIT["error"]

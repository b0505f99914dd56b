"""``haarvol bench``: :mod:`haarvol.bench` and its heavy backends load only when it runs."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from haarvol.cli.args import Commands


def _bench(args: argparse.Namespace) -> int:
    from haarvol.bench import run as run_bench

    run_bench(args.output, quick=args.quick, only=args.only)
    return 0


def add_bench(commands: Commands) -> None:
    """``haarvol bench``."""
    bench = commands.add_parser(
        "bench", help="measure every benchmark figure into one markdown report with PNG plots",
        description="Rate/distortion, speed/error, the transform, out-of-core encoding, rendering, Blender, "
                    "the coefficient codec, the error-bounded lossy mode, paged access and scene exports, each "
                    "compared side by side in one run; plots are written beside the report.")
    bench.add_argument("--quick", action="store_true", help="every section on tiny inputs (about a minute)")
    bench.add_argument("-o", "--output", default="haarvol-bench.md",
                       help="the report, in the working folder by default (haarvol-bench.md); the repository's "
                            "shipped report is docs/BENCHMARKS.md")
    bench.add_argument("--only", nargs="+", default=None, metavar="SECTION",
                       help="run only these sections: ceilings rate speed transform outofcore render blender codec "
                            "lossy read export http ngff integrity scale")
    bench.set_defaults(run=_bench)

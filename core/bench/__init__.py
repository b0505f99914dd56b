"""``haarvol bench`` (the ``bench`` extra): takes the samples and the machine, gives one
report of every figure against baselines measured in the same run (docs/BENCHMARKS.md)."""

from __future__ import annotations

from haarvol.bench.runner import SECTIONS, run

__all__ = ["SECTIONS", "run"]

"""TODO docstring."""

from __future__ import annotations

from typing import Any, Sequence

from haarvol.errors import FormatError


def refuse_unknown_parameters(data: dict[str, Any], known: Sequence[str]) -> None:
    """A codec parameter this haarvol does not know may change the bit stream (as
    ``predict`` did): refuse the store rather than read it wrong."""
    unknown = sorted(set(data) - {"name", *known})
    if unknown:
        raise FormatError(f"codec {data!r}: field(s) {', '.join(unknown)} unknown to this haarvol (it knows "
                          f"{', '.join(known)}); the store was written by a newer version: upgrade haarvol")

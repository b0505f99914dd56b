"""The synthetic CT phantom as a source named ``phantom:N`` (an N-voxel cube) or
``phantom:ZxYxX``: :func:`haarvol.volume.phantom.shepp_logan`, made in memory."""

from __future__ import annotations

import re
from pathlib import Path

from haarvol.errors import InvalidInputError
from haarvol.io.sources.base import Format
from haarvol.volume.phantom import shepp_logan
from haarvol.volume.source import ArraySource

__all__ = ["open_phantom", "FORMAT"]

_SPEC = re.compile(r"phantom:(\d+)(?:x(\d+)x(\d+))?$")


def _is_phantom(path: Path) -> bool:
    return _SPEC.match(str(path)) is not None


def open_phantom(spec: str | Path) -> ArraySource:
    """The phantom that ``spec`` (``phantom:N`` or ``phantom:ZxYxX``) names."""
    text = str(spec)
    match = _SPEC.match(text)
    if match is None:
        raise InvalidInputError(f"{text}: not phantom:N or phantom:ZxYxX")
    z = int(match.group(1))
    shape = (z, int(match.group(2)), int(match.group(3))) if match.group(2) else (z, z, z)
    return ArraySource(shepp_logan(shape), format="phantom", name=text)


FORMAT: Format = Format(
    name="phantom", description="phantom:N or phantom:ZxYxX, the synthetic CT phantom", suffixes=(),
    open=lambda path, budget: open_phantom(path), detect=_is_phantom,
)

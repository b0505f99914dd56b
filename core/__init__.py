"""haarvol: progressive, out-of-core 3-D Haar wavelet volumes.

Axis convention: arrays are C-ordered ``(z, y, x)`` (``(z, y, x, c)`` with channels);
spacing is ``(dz, dy, dx)``. See :mod:`haarvol.transform.plan` for shapes and subband keys.
Importing haarvol needs only numpy; optional backends are imported when used. The names
below load their modules on first use, so that ``import haarvol`` (and the command line's
start) costs almost nothing.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from haarvol._version import __version__
from haarvol.errors import HaarvolError

if TYPE_CHECKING:
    from haarvol.encoder.runner import encode
    from haarvol.store.verify import verify
    from haarvol.stream.refine import HaarStore
    from haarvol.transform.haar import Decomposition, compiled_kernel_available, forward, inverse
    from haarvol.transform.plan import Plan, max_levels, plan

# public name -> the module that defines it, imported by the first access (module __getattr__)
_LAZY = {
    "Decomposition": "haarvol.transform.haar",
    "compiled_kernel_available": "haarvol.transform.haar",
    "forward": "haarvol.transform.haar",
    "inverse": "haarvol.transform.haar",
    "Plan": "haarvol.transform.plan",
    "max_levels": "haarvol.transform.plan",
    "plan": "haarvol.transform.plan",
    "encode": "haarvol.encoder.runner",
    "verify": "haarvol.store.verify",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'haarvol' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later accesses are plain lookups
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


def open(url: str, *, cache_bytes: int = 256 << 20, retries: int = 3, timeout: float = 10.0,  # noqa: A001
         threads: int | None = None) -> HaarStore:
    """Open a haarvol store (folder, ``file://``, ``http(s)://``, ``s3://``) for progressive reading;
    remote fetches time out after ``timeout`` seconds and are retried ``retries`` times; chunks
    decode on ``threads`` threads (None: the cores; 1: serially)."""
    from haarvol.stream.refine import open_store

    return open_store(url, cache_bytes=cache_bytes, retries=retries, timeout=timeout, threads=threads)


__all__ = [
    "__version__",
    "HaarvolError",
    "Decomposition",
    "Plan",
    "compiled_kernel_available",
    "forward",
    "inverse",
    "max_levels",
    "plan",
    "open",
    "encode",
    "verify",
]

"""haarvol: progressive, out-of-core 3-D Haar wavelet volumes.

Axis convention: arrays are C-ordered ``(z, y, x)`` (``(z, y, x, c)`` with channels);
spacing is ``(dz, dy, dx)``. See :mod:`haarvol.transform.plan` for shapes and subband keys.
Importing haarvol needs only numpy; optional backends are imported when used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from haarvol._version import __version__
from haarvol.errors import HaarvolError
from haarvol.store.verify import verify  # eager: the function must shadow its module haarvol.verify (numpy only)
from haarvol.transform.haar import Decomposition, compiled_kernel_available, forward, inverse
from haarvol.transform.plan import Plan, max_levels, plan

if TYPE_CHECKING:  # type checkers see encode's real signature; at run time it loads on first call
    from pathlib import Path
    from typing import Any

    from haarvol.encoder.runner import encode
    from haarvol.store.meta import StoreMeta
    from haarvol.stream.refine import HaarStore
else:
    def encode(source: str | Path, store: str | Path, **options: Any) -> StoreMeta:
        """Encode a volume into a store (``max_error=E``: every voxel within E, the lossy
        mode); see :func:`haarvol.encoder.runner.encode`."""
        from haarvol.encoder.runner import encode as _encode

        return _encode(source, store, **options)


def open(url: str, *, cache_bytes: int = 256 << 20, retries: int = 3, timeout: float = 10.0) -> HaarStore:  # noqa: A001
    """Open a haarvol store (folder, ``file://``, ``http(s)://``, ``s3://``) for progressive reading;
    remote fetches time out after ``timeout`` seconds and are retried ``retries`` times."""
    from haarvol.stream.refine import open_store

    return open_store(url, cache_bytes=cache_bytes, retries=retries, timeout=timeout)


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

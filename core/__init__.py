"""haarvol: progressive, out-of-core 3-D Haar wavelet volumes.

Axis convention: arrays are C-ordered ``(z, y, x)`` (``(z, y, x, c)`` with channels);
spacing is ``(dz, dy, dx)``. See :mod:`haarvol.plan` for shapes and subband keys.
Importing haarvol needs only numpy; optional backends are imported when used.
"""

from ._version import __version__
from .errors import HaarvolError
from .haar import Decomposition, compiled_kernel_available, forward, inverse
from .plan import Plan, max_levels, plan


def open(url: str, *, cache_bytes: int = 256 << 20):  # noqa: A001 - the public name the issues ask for
    """Open a haarvol store (folder, ``file://``, ``http(s)://``, ``s3://``) for progressive reading."""
    from .stream import open_store

    return open_store(url, cache_bytes=cache_bytes)


def encode(source, store, **options):
    """Encode a volume into a store; see :func:`haarvol.encoder.encode`."""
    from .encoder import encode as _encode

    return _encode(source, store, **options)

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
]

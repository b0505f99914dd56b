"""The one error hierarchy of haarvol.

Every error haarvol raises on purpose is a :class:`HaarvolError` (a ``ValueError``);
subclasses also derive from the built-in that fits, so callers may catch either.
"""

from __future__ import annotations

__all__ = [
    "HaarvolError",
    "InvalidInputError",
    "UnsupportedDtypeError",
    "LevelError",
    "FormatError",
    "MissingDependencyError",
    "NetworkError",
    "DiskFullError",
    "HaarvolWarning",
]


class HaarvolError(ValueError):
    """Base class of every error raised by haarvol."""


class InvalidInputError(HaarvolError):
    """An argument or array is not acceptable (empty, wrong shape, bad option)."""


class UnsupportedDtypeError(HaarvolError, TypeError):
    """An array's dtype cannot be transformed (complex, object, strings, ...)."""


class LevelError(HaarvolError):
    """A requested decomposition level does not exist or exceeds the maximum."""


class FormatError(HaarvolError, OSError):
    """A file or stream is malformed or corrupt; the message names file and field."""


class MissingDependencyError(HaarvolError, ImportError):
    """An optional backend is not installed; the message names the extra to install."""


class NetworkError(HaarvolError, OSError):
    """A remote store could not be reached or answered with an error."""


class DiskFullError(HaarvolError, OSError):
    """A write found the disk or the quota full (ENOSPC, EDQUOT); the message names the
    store, the space still needed and how to finish (``--resume``)."""


class HaarvolWarning(UserWarning):
    """Something haarvol did on its own that the user should know of (files it skipped...);
    the command line prints it as one line."""

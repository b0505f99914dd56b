"""Readers and writers at haarvol's edges; heavy backends are imported lazily.

Every reader returns arrays in haarvol's ``(z, y, x[, c])`` order with ``(dz, dy, dx)``
spacing, converting the file's own order here and nowhere else. The formats are one table
(:mod:`haarvol.io.sources.formats`); :func:`register_format` adds a :class:`Format` to it.
"""

from haarvol.io.sources.base import Format
from haarvol.io.sources.formats import READ_FORMATS, open_source, open_volume, register_format, unregister_format

__all__ = ["READ_FORMATS", "Format", "open_source", "open_volume", "register_format", "unregister_format"]

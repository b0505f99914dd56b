"""Readers and writers at haarvol's edges; heavy backends are imported lazily.

Every reader returns arrays in haarvol's ``(z, y, x[, c])`` order with ``(dz, dy, dx)``
spacing, converting the file's own order here and nowhere else.
"""

from haarvol.io.sources.formats import READ_FORMATS, open_source, open_volume

__all__ = ["READ_FORMATS", "open_source", "open_volume"]

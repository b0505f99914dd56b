"""Readers and writers at haarvol's edges: takes paths, gives lazy ``(z, y, x[, c])`` sources
(converted from the file's order here and nowhere else) and scene exports."""

# the formats are one table (haarvol.io.sources.formats); register_format adds one
from haarvol.io.sources.base import Format
from haarvol.io.sources.formats import READ_FORMATS, open_source, open_volume, register_format, unregister_format

__all__ = ["READ_FORMATS", "Format", "open_source", "open_volume", "register_format", "unregister_format"]

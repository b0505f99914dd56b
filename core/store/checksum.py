"""TODO docstring."""

from __future__ import annotations


def crc32c(data: bytes) -> int:
    try:
        import google_crc32c

        return google_crc32c.value(data)
    except ImportError:
        import crc32c

        return crc32c.crc32c(data)

"""CRC-32C (Castagnoli) of stored bytes, from ``google-crc32c`` or else ``crc32c``."""

from __future__ import annotations


def crc32c(data: bytes) -> int:
    """The CRC-32C of ``data``."""
    try:
        import google_crc32c

        return int(google_crc32c.value(data))  # both libraries are untyped
    except ImportError:
        import crc32c

        return int(crc32c.crc32c(data))

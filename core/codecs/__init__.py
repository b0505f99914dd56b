"""Chunk codecs: takes one chunk of coefficients, gives its stored bytes and back; the lossy
value transform; one registry by name for stores, the CLI and the reader."""

# the built-ins register themselves on import
from haarvol.codecs import blosc, coef, quantize  # noqa: F401

"""Chunk codecs: takes one chunk of coefficients, gives its stored bytes and back; the
lossy stores' value transform; a registry by name so that stores, the CLI and the
reader find every codec in one place (:mod:`haarvol.codecs.registry`)."""

# the built-ins register themselves on import
from haarvol.codecs import blosc, coef, quantize  # noqa: F401, E402

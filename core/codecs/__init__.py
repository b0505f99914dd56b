"""Chunk codecs: takes one chunk of coefficients, gives its stored bytes and back; a
registry by name so that stores, the CLI and zarr-python find every codec in one place."""

# the built-in codecs register themselves on import
from haarvol.codecs import blosc, coef  # noqa: F401, E402

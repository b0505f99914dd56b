"""haarvol: progressive, out-of-core 3-D Haar wavelet volumes.

Axis convention: arrays are C-ordered ``(z, y, x)`` (``(z, y, x, c)`` with channels);
spacing is ``(dz, dy, dx)``. See :mod:`haarvol.plan` for shapes and subband keys.
Importing haarvol needs only numpy; optional backends are imported when used.
"""

from ._version import __version__
from .errors import HaarvolError
from .haar import Decomposition, compiled_kernel_available, forward, inverse
from .plan import Plan, max_levels, plan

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
]

"""Peak extra memory of forward and inverse on a 256**3 uint8 volume.

Measured with tracemalloc: numpy reports its data buffers to it (PyTraceMalloc_Track), so
the peak covers every array the transform allocates, its result included. Not covered:
the C kernel's own row buffers (plain malloc, a few rows: kilobytes) and memory numpy
caches instead of freeing. The input is allocated before tracing starts.

Measured on the 2-core development machine (Python 3.11, numpy 1.26, 8 levels):
    forward  numpy    37.7 MiB  (2.35x input)   compiled  33.8 MiB  (2.11x)
    inverse  numpy    22.5 MiB  (1.41x input)   compiled  18.0 MiB  (1.13x)
The forward result itself is 32.0 MiB (seven int16 subbands of 128**3 are 28 MiB, the
coarser levels the rest), so forward cannot go below 2x; the limit is 3x (48 MiB).
"""

from __future__ import annotations

import gc
import tracemalloc

import numpy as np
import pytest

import haarvol

SHAPE = (256, 256, 256)
LIMIT = 3  # times the input's bytes (16 MiB)
MiB = 1 << 20


@pytest.fixture(scope="module")
def volume() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=SHAPE, dtype=np.uint8)


def peak_extra(fn):
    """(result, peak bytes allocated while fn runs above what was allocated before)."""
    gc.collect()
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        base, _ = tracemalloc.get_traced_memory()
        result = fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return result, peak - base


@pytest.mark.parametrize("backend", ["numpy", "compiled"])
def test_peak_memory_forward_and_inverse(volume, backend):
    levels = haarvol.max_levels(SHAPE)
    dec, forward_peak = peak_extra(lambda: haarvol.forward(volume, levels, backend=backend))
    out, inverse_peak = peak_extra(lambda: haarvol.inverse(dec, backend=backend))
    np.testing.assert_array_equal(out, volume)  # the measured runs did the real work
    result_bytes = dec.approx.nbytes + sum(b.nbytes for bands in dec.details for b in bands.values())
    print(
        f"\n{backend}: input {volume.nbytes / MiB:.1f} MiB; forward peak {forward_peak / MiB:.1f} MiB "
        f"({forward_peak / volume.nbytes:.2f}x; result {result_bytes / MiB:.1f} MiB), "
        f"inverse peak {inverse_peak / MiB:.1f} MiB ({inverse_peak / volume.nbytes:.2f}x)"
    )
    # the measurement is not vacuous: it sees at least what forward returns / inverse returns
    assert forward_peak >= result_bytes
    assert inverse_peak >= out.nbytes
    assert forward_peak <= LIMIT * volume.nbytes
    assert inverse_peak <= LIMIT * volume.nbytes

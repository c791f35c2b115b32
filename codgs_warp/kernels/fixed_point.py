"""Order-independent sums: float64 terms accumulated as two-word fixed point in int64 atomics (beyond the paper).

A float atomic sum depends on the order its terms arrive in, which on CUDA changes from run to run: one rounding flip in
a voxel's moments can flip a discrete choice downstream (valid / moving, the scale a Gaussian takes), and two runs of
the same frames then differ by centimetres. Integer addition is associative, so these sums are exact and the same in
any order, on every device.

Each term x (float64) of a sum in the unit u (the voxel size s, s^2 or 1; a scale so mm- and km-scale scenes keep the
same relative precision) is written y = x / u * 2^HI_BITS and split into two words: hi = floor(y) and
lo = round((y - hi) * 2^LO_BITS) in [0, 2^LO_BITS]; ``acc[row, 2 k]`` and ``acc[row, 2 k + 1]`` add them up. The
value read back is (sum hi + sum lo * 2^-LO_BITS) * 2^-HI_BITS * u, so:

* quantum: u * 2^-(HI_BITS + LO_BITS) = u * 2^-56 per term (about 1.4e-17 u), rounding error <= half of it per term:
  a sum of N terms is within N * u * 2^-57 of the exact sum of the float64 terms (1e-11 u for a million terms);
* range: exact while sum |hi| < 2^63 and sum lo < 2^63, i.e. N * max |x / u| < 2^39 and N < 2^31 (a voxel of 10^7
  terms each up to 5 * 10^4 voxel sizes away);
* the read-back converts the hi sum to float64, exact up to 2^53 (relative 1e-16 beyond).

Non-finite terms must not reach :func:`fixed_add` (the callers' terms are finite by construction: points that passed
the lift's tests, projectors of unit rays).
"""

from __future__ import annotations

import warp as wp

HI_BITS = 24
LO_BITS = 32
HI_SCALE = wp.constant(wp.float64(2.0**HI_BITS))
LO_SCALE = wp.constant(wp.float64(2.0**LO_BITS))


@wp.func
def fixed_add(acc: wp.array2d(dtype=wp.int64), row: int, k: int, x: wp.float64, unit: wp.float64):
    """Add the term ``x`` (in the unit ``unit``) to sum ``k`` of ``row``: two int64 atomics (module docstring)."""
    y = x / unit * HI_SCALE
    h = wp.floor(y)
    lo = wp.floor((y - h) * LO_SCALE + wp.float64(0.5))
    wp.atomic_add(acc, row, 2 * k, wp.int64(h))
    wp.atomic_add(acc, row, 2 * k + 1, wp.int64(lo))


@wp.func
def fixed_value(acc: wp.array2d(dtype=wp.int64), row: int, k: int, unit: wp.float64) -> wp.float64:
    """Sum ``k`` of ``row`` as float64, in metres^p where ``unit`` is s^p (the inverse of :func:`fixed_add`)."""
    return (wp.float64(acc[row, 2 * k]) + wp.float64(acc[row, 2 * k + 1]) / LO_SCALE) / HI_SCALE * unit


@wp.func
def fixed_clear(acc: wp.array2d(dtype=wp.int64), row: int):
    """Zero every sum of ``row``."""
    for j in range(acc.shape[1]):
        acc[row, j] = wp.int64(0)

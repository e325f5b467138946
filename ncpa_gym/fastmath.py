"""Elementwise float32 maths faster than NumPy's own where the physics core is bound by it."""

from __future__ import annotations

import numpy as np

_CBRT_MAGIC = np.int32(0x2A5137A0)
"""Bits of an initial cube root: ``bits(a) // 3 + magic`` is within 3.5 % of ``cbrt(a)`` for every
normal float32 ``a`` (the exponent divided by 3, the mantissa roughly so)."""
_THIRD = np.float32(1.0 / 3.0)
_NORMAL_LOW = np.uint32(0x00800000)  # bits of the smallest normal float32
_NORMAL_SPAN = np.uint32(0x7F000000)  # bits of +inf minus those of the smallest normal
NEWTON_MIN_SIZE = 2048
"""Below this many elements ``cbrt32`` is ``np.cbrt``: the iteration's dozen NumPy calls cost more
than libm's loop on one 33 x 33 image (26 against 15 us; even at two, 4.4 x faster at 64)."""


def cbrt32(x: np.ndarray) -> np.ndarray:
    """``np.cbrt`` of a float32 array, a new array, 4-5 x faster on a batch of images: NumPy's
    float32 ``cbrt`` is a scalar libm loop, a fifth of the 64-env vector step.

    Newton's iteration ``y <- (2 y + a / y^2) / 3`` from a bit-level first guess, twice, then once
    more as a correction ``y + (a / y^2 - y) / 3``, which rounds better: at most 0.73 ulp from the
    exact cube root over every mantissa of the exponents tested (``np.cbrt`` itself: 0.92), so
    the two differ in the last bit on about one element in seven. Zeros, subnormals, infinities
    and NaN, where the first guess is off, are NumPy's, and so is an array of fewer than
    ``NEWTON_MIN_SIZE`` elements (a single env's image: its observations stay bit for bit).
    """
    x = np.asarray(x)
    if x.dtype != np.float32:
        raise TypeError(f"cbrt32 takes float32, got {x.dtype}")
    if x.size < NEWTON_MIN_SIZE:
        return np.cbrt(x)
    a = np.abs(x)
    bits = a.view(np.uint32)
    y = (bits.view(np.int32) // 3 + _CBRT_MAGIC).view(np.float32)
    t = np.empty_like(a)
    with np.errstate(all="ignore"):  # the special values' iterations; replaced below
        _newton(a, y, t)
    special = (bits - _NORMAL_LOW) >= _NORMAL_SPAN  # not a normal finite number (wraps below)
    if special.any():
        y[special] = np.cbrt(a[special])
    return np.copysign(y, x, out=y)


def _newton(a: np.ndarray, y: np.ndarray, t: np.ndarray) -> None:
    """Refine ``y`` towards ``cbrt(a)`` in place (``t``: scratch of the same shape)."""
    for _ in range(2):
        np.multiply(y, y, out=t)
        np.divide(a, t, out=t)
        t += y
        t += y
        np.multiply(t, _THIRD, out=y)
    np.multiply(y, y, out=t)
    np.divide(a, t, out=t)
    t -= y
    t *= _THIRD
    y += t

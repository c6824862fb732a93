"""Angles: the one wrap to (-pi, pi] used everywhere (drivers, simulator, server)."""

from __future__ import annotations

import math

import numpy as np

#: Python scalars (and numpy's float64, a float): wrapped with ``math`` alone.
_SCALARS = (float, int)
#: Arrays of up to this many angles are wrapped one by one on the scalar path: numpy's
#: four calls cost more (measured: 3.5 us against 1.7 us for two angles; even at 9).
_FEW = 8


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Angles [rad] wrapped to (-pi, pi]: ``w = ((a + pi) mod 2 pi) - pi``, and -pi -> pi.

    A Python or numpy scalar gives a float, an array an array of the same shape. Python's
    float ``%`` and ``np.mod`` are the same floored remainder (``fmod``, plus the divisor
    when the signs differ), so the scalar and the array path give the same bits.
    """
    if isinstance(a, _SCALARS):  # the scalar path: the filters call it every step
        w = (a + math.pi) % (2.0 * math.pi) - math.pi
        return math.pi if w == -math.pi else float(w)
    w = np.asarray(a, dtype=float)
    if w.ndim > 0 and w.size <= _FEW:  # e.g. a filter's few wall angles at every update
        return np.array([wrap_angle(x) for x in w.ravel().tolist()]).reshape(w.shape)
    w = np.mod(w + math.pi, 2.0 * math.pi)
    w -= math.pi
    if w.ndim == 0:
        return math.pi if w == -math.pi else float(w)
    w[w == -math.pi] = math.pi
    return w

"""Angles: the one wrap to (-pi, pi] used everywhere (drivers, simulator, server)."""

from __future__ import annotations

import math

import numpy as np

#: Python scalars (and numpy's float64, a float): wrapped with ``math`` alone.
_SCALARS = (float, int)


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Angles [rad] wrapped to (-pi, pi]: ``w = ((a + pi) mod 2 pi) - pi``, and -pi -> pi.

    A Python or numpy scalar gives a float, an array an array of the same shape.
    """
    if isinstance(a, _SCALARS):  # the scalar path: the filters call it every step
        w = (a + math.pi) % (2.0 * math.pi) - math.pi
        return math.pi if w == -math.pi else float(w)
    w = np.mod(np.asarray(a, dtype=float) + math.pi, 2.0 * math.pi)
    w -= math.pi
    if w.ndim == 0:
        return math.pi if w == -math.pi else float(w)
    w[w == -math.pi] = math.pi
    return w

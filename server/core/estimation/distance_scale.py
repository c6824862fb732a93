"""The NorthStar's x/y as a measurement of how far the robot went (the forward scale).

The walls of a push-broom scan never see the distance driven along them; the NorthStar
does, within a projector's reach. Its x/y come in the projector room's own frame, rotated
and shifted against the world and distorted (:mod:`drivers.sim.northstar_model`, fitted to
the thesis's grid): ``q_meas = A q + b(h) + n`` with ``q`` the true position in the room
frame, ``A`` (2x2) the sensor's linear map (gains near 0.55 and a shear: the thesis's
readings), ``b`` an offset depending on the ceiling and ``n`` white noise of decimetres.
Displacements cancel ``b``; ``A^-1`` undoes the gains; the room's rotation and the robot's
start are never needed because only the *size* of the displacements is compared.

One visit of a room (consecutive readings, see :meth:`DistanceScaleWindow.add`) pairs the
readings ``q_i = A^-1 q_meas_i`` with the filter's estimated positions ``e_i`` at their
times. The 2-D similarity ``q_i = c R(phi) e_i + t`` fitted by least squares (noise in q
only) gives, with ``e~ = e - mean(e)``, ``q~ = q - mean(q)``::

    a = sum e~ . q~,   b = sum e~ x q~,   phi = atan2(b, a)
    c = sqrt(a^2 + b^2) / sum |e~|^2                                    (true / estimated)
    var(c) = sum ((R e~_i) . r_i)^2 / (sum |e~|^2)^2,   r_i = q~_i - c R e~_i

(the sandwich form: ``c`` is linear in the q, so only the residual along each ``R e~_i``
counts, whatever the noise's anisotropy). Readings whose residual exceeds
``OUTLIER_SIGMAS`` times the RMS residual are dropped once and the fit repeated. A visit
whose estimated positions spread less than ``min_span_m`` (RMS about their mean) gives no
measurement: the ratio of two short distances is mostly noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from server.core.params import SlamParams

#: Readings whose fit residual exceeds this many RMS residuals are dropped before the refit.
OUTLIER_SIGMAS = 3.0
#: Fewest readings a visit needs for a measurement.
MIN_READINGS = 10


@dataclass(frozen=True)
class ScaleMeasurement:
    """One visit's ratio of true to estimated distance [-], its variance [-], the readings
    used and the RMS spread of the estimated positions [m]."""

    ratio: float
    variance: float
    readings: int
    span_m: float


def similarity_scale(e: np.ndarray, q: np.ndarray) -> tuple[float, float, np.ndarray]:
    """The scale c, var(c) and the residuals (n x 2) of ``q ~ c R e + t`` (module docstring)
    for estimated positions ``e`` and sensor positions ``q`` (n x 2 each) [m]."""
    et = e - e.mean(axis=0)
    qt = q - q.mean(axis=0)
    a = float(np.sum(et * qt))
    b = float(np.sum(et[:, 0] * qt[:, 1] - et[:, 1] * qt[:, 0]))
    see = float(np.sum(et * et))
    phi = math.atan2(b, a)
    c = math.hypot(a, b) / see
    cs, sn = math.cos(phi), math.sin(phi)
    re = np.column_stack([cs * et[:, 0] - sn * et[:, 1], sn * et[:, 0] + cs * et[:, 1]])
    resid = qt - c * re
    var = float(np.sum(np.sum(re * resid, axis=1) ** 2)) / see**2
    return c, var, resid


class DistanceScaleWindow:
    """Collects the NorthStar readings of one room visit and measures the distance scale.

    ``xy_map`` = (A00, A01, A10, A11), the sensor's linear map [-]; a visit ends at a reading
    whose sensor or estimated position jumped more than ``jump_m`` [m] from the previous one
    (another room's frame, or the robot came back after leaving the reach), or when the
    robot drove ``jump_m`` since the last reading with a fix. ``var_scale`` [-] multiplies
    the fitted variance (the readings' errors need not be independent).
    """

    def __init__(
        self,
        xy_map: tuple[float, float, float, float],
        min_span_m: float,
        jump_m: float,
        var_scale: float,
    ) -> None:
        self.a_inv = np.linalg.inv(np.array(xy_map, dtype=float).reshape(2, 2))
        self.min_span_m = min_span_m
        self.jump_m = jump_m
        self.var_scale = var_scale
        self._e: list[tuple[float, float]] = []
        self._q: list[tuple[float, float]] = []
        self._last_fix_m = 0.0

    @classmethod
    def from_params(cls, slam: SlamParams) -> DistanceScaleWindow:
        """The window the SLAM parameters ``northstar_xy_map`` and ``northstar_scale_*`` set."""
        return cls(
            slam.northstar_xy_map,
            slam.northstar_scale_min_span_m,
            slam.northstar_scale_jump_m,
            slam.northstar_scale_var_scale,
        )

    def add(
        self, xy: tuple[float, float] | None, estimate: tuple[float, float], driven_m: float
    ) -> ScaleMeasurement | None:
        """One NorthStar reading: ``xy`` [m] in its room frame (None without a fix), the
        filter's estimated position [m] and the distance driven [m] at its time. Returns the
        measurement of the visit this reading ended, if it gives one."""
        if xy is None:
            if self._e and driven_m - self._last_fix_m > self.jump_m:
                return self.close()
            return None
        q = np.dot(self.a_inv, np.asarray(xy, dtype=float)).tolist()  # floats for math.dist
        done = None
        if self._e:
            de = math.dist(estimate, self._e[-1])
            dq = math.dist(q, self._q[-1])
            if de > self.jump_m or abs(dq - de) > self.jump_m:
                done = self.close()
        self._e.append((float(estimate[0]), float(estimate[1])))
        self._q.append((float(q[0]), float(q[1])))
        self._last_fix_m = driven_m
        return done

    def close(self) -> ScaleMeasurement | None:
        """End the visit; its measurement, or None when it is too short."""
        e, q = np.array(self._e), np.array(self._q)
        self._e, self._q = [], []
        if len(e) < MIN_READINGS:
            return None
        span = math.sqrt(float(np.sum((e - e.mean(axis=0)) ** 2)) / len(e))
        if span < self.min_span_m:
            return None
        _, _, resid = similarity_scale(e, q)
        r = np.hypot(resid[:, 0], resid[:, 1])
        keep = r <= OUTLIER_SIGMAS * math.sqrt(float(np.mean(r * r)))
        if keep.sum() < MIN_READINGS:
            return None
        c, var, _ = similarity_scale(e[keep], q[keep])
        return ScaleMeasurement(c, var * self.var_scale, int(keep.sum()), span)

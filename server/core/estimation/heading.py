"""NorthStar 2 headings for the filter: the frame alignment and the distance window.

The NorthStar reports poses in its projector's frame, rotated by an unknown offset
against the start frame, and its heading error is mostly a *position-dependent bias*
(the thesis's grid measurements: bias field s.d. ~7.6 deg, white part ~5.4 deg), so
successive readings at 10 Hz are far from independent. Two consequences:

- :class:`NorthStarAlignment` finds the offset from readings spread over a driven
  distance, not one spot, so that one spot's bias does not tilt the whole map;
- :class:`HeadingWindow` turns the readings taken over each ``window_m`` of travel into
  one heading measurement (the circular mean of their innovations), which the EKF fuses
  with the variance of such a window mean. A robot standing still collects no new
  information about the bias, and indeed closes no window.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.angles import wrap_angle


class NorthStarAlignment:
    """The rigid transform between the NorthStar frame and the world (start) frame.

    ``theta_world = theta_ns - offset``. The offset is the circular mean of
    ``theta_ns - theta_estimate`` over the first valid readings, once there are at least
    ``n`` of them *and* the robot has driven ``distance_m`` [m] since the first; the
    translation, for display, the mean of ``p_estimate - R(-offset) p_ns`` over the same
    readings.
    """

    def __init__(self, n: int, distance_m: float = 0.0) -> None:
        self.n = n
        self.distance_m = distance_m
        self._start_odo: float | None = None
        self._sin = 0.0
        self._cos = 0.0
        self._pairs: list[tuple[float, float, float, float, float]] = []
        self.offset: float | None = None
        self.translation: tuple[float, float] = (0.0, 0.0)

    @property
    def ready(self) -> bool:
        """True once the offset is known."""
        return self.offset is not None

    def observe(
        self, ns: tuple[float, float, float], est: tuple[float, float, float], odo_m: float
    ) -> None:
        """Add one (NorthStar pose, estimated pose) pair while the offset is unknown;
        ``odo_m`` is the distance driven so far [m]."""
        if self.ready:
            return
        if self._start_odo is None:
            self._start_odo = odo_m
        self._pairs.append((*ns, est[0], est[1]))
        d = ns[2] - est[2]
        self._sin += math.sin(d)
        self._cos += math.cos(d)
        if len(self._pairs) >= self.n and odo_m - self._start_odo >= self.distance_m:
            self.offset = math.atan2(self._sin, self._cos)
            c, s = math.cos(-self.offset), math.sin(-self.offset)
            tx = [ex - (c * x - s * y) for x, y, _, ex, _ in self._pairs]
            ty = [ey - (s * x + c * y) for x, y, _, _, ey in self._pairs]
            self.translation = (float(np.mean(tx)), float(np.mean(ty)))
            self._pairs.clear()

    def heading(self, theta_ns: float) -> float:
        """A NorthStar heading in the world frame (requires :attr:`ready`)."""
        return wrap_angle(theta_ns - (self.offset or 0.0))

    def pose(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """A NorthStar pose in the world frame (requires :attr:`ready`)."""
        off = self.offset or 0.0
        c, s = math.cos(-off), math.sin(-off)
        tx, ty = self.translation
        return c * x - s * y + tx, s * x + c * y + ty, self.heading(theta)


class HeadingWindow:
    """Averages heading innovations over each ``window_m`` [m] of travel.

    Each reading contributes ``nu_i = wrap(theta_i - theta_est_i)`` (world frame). When the
    robot has driven ``window_m`` since the window opened, :meth:`add` returns the window's
    heading measurement ``theta_est_now + circmean(nu)``, and a new window opens.
    """

    def __init__(self, window_m: float) -> None:
        self.window_m = window_m
        self._sin = self._cos = 0.0
        self._n = 0
        self._start: float | None = None

    def add(self, theta: float, theta_est: float, odo_m: float) -> float | None:
        """Add a world-frame heading; the window's measurement when it closes, else None."""
        if self._start is None:
            self._start = odo_m
        nu = wrap_angle(theta - theta_est)
        self._sin += math.sin(nu)
        self._cos += math.cos(nu)
        self._n += 1
        if odo_m - self._start < self.window_m:
            return None
        mean = math.atan2(self._sin, self._cos)
        self._sin = self._cos = 0.0
        self._n = 0
        self._start = odo_m
        return wrap_angle(theta_est + mean)

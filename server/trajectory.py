"""A growing, time-ordered log of poses (t, x, y, theta) with interpolation."""

from __future__ import annotations

import numpy as np

from server.kinematics import wrap_angle


class TrajectoryLog:
    """Poses appended in time order into a doubling numpy buffer (no object per pose)."""

    def __init__(self, capacity: int = 1024) -> None:
        self._buf = np.empty((capacity, 4))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, t: float, x: float, y: float, theta: float) -> None:
        """Add a pose at time ``t`` [s]; times must not decrease."""
        if self._n == len(self._buf):
            self._buf = np.concatenate([self._buf, np.empty_like(self._buf)])
        self._buf[self._n] = (t, x, y, theta)
        self._n += 1

    @property
    def array(self) -> np.ndarray:
        """(N, 4): t [s], x [m], y [m], theta [rad] (a view)."""
        return self._buf[: self._n]

    @property
    def last_t(self) -> float:
        """The newest time stamp, or -inf when empty."""
        return float(self._buf[self._n - 1, 0]) if self._n else -np.inf

    def interpolate(self, times: np.ndarray) -> np.ndarray:
        """Poses (len(times), 3) at ``times``, linear between entries, held at the ends.

        Heading is interpolated along the shorter arc.
        """
        a = self.array
        if self._n == 0:
            raise ValueError("cannot interpolate an empty trajectory")
        times = np.asarray(times, dtype=float)
        if self._n == 1:
            return np.repeat(a[:1, 1:], times.size, axis=0)
        i = np.clip(np.searchsorted(a[:, 0], times, side="right"), 1, self._n - 1)
        t0, t1 = a[i - 1, 0], a[i, 0]
        span = np.where(t1 > t0, t1 - t0, 1.0)
        w = np.clip((times - t0) / span, 0.0, 1.0)
        p0, p1 = a[i - 1, 1:], a[i, 1:]
        out = p0 + (p1 - p0) * w[:, None]
        out[:, 2] = wrap_angle(p0[:, 2] + wrap_angle(p1[:, 2] - p0[:, 2]) * w)
        return out

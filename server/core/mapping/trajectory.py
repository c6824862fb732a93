"""Growing, time-ordered logs: poses (t, x, y, theta) with interpolation, and the pose
estimate's standard deviations along and across the direction of travel."""

from __future__ import annotations

import bisect
import math

import numpy as np

from drivers.angles import wrap_angle

#: Up to this many times, :meth:`TrajectoryLog.interpolate` finds their range in Python.
_FEW_TIMES = 64


class TrajectoryLog:
    """Poses appended in time order into a doubling numpy buffer (no object per pose).

    A fifth column keeps the heading unwrapped, ``u_k = u_{k-1} + wrap(theta_k -
    theta_{k-1})``, so that interpolation along the shorter arc is a plain linear one.
    """

    def __init__(self, capacity: int = 1024) -> None:
        self._buf = np.empty((max(capacity, 1), 5))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def copy(self) -> TrajectoryLog:
        """An independent copy (a snapshot to read outside the session's lock)."""
        out = TrajectoryLog(self._n)
        out._buf[: self._n] = self._buf[: self._n]
        out._n = self._n
        return out

    @classmethod
    def of(cls, rows: np.ndarray) -> TrajectoryLog:
        """A log of the poses ``rows`` (N, 4: t, x, y, theta), times not decreasing."""
        rows = np.asarray(rows, dtype=float).reshape(-1, 4)
        out = cls(len(rows))
        n = len(rows)
        out._buf[:n, :4] = rows
        if n:
            th = rows[:, 3]
            out._buf[:n, 4] = th[0] + np.concatenate([[0.0], np.cumsum(wrap_angle(np.diff(th)))])
        out._n = n
        return out

    def append(self, t: float, x: float, y: float, theta: float) -> None:
        """Add a pose at time ``t`` [s]; times must not decrease."""
        if self._n == len(self._buf):
            self._buf = np.concatenate([self._buf, np.empty_like(self._buf)])
        n = self._n
        u = theta if n == 0 else self._buf[n - 1, 4] + wrap_angle(theta - self._buf[n - 1, 3])
        self._buf[n] = (t, x, y, theta, u)
        self._n = n + 1

    @property
    def array(self) -> np.ndarray:
        """(N, 4): t [s], x [m], y [m], theta [rad] (a view)."""
        return self._buf[: self._n, :4]

    @property
    def last_t(self) -> float:
        """The newest time stamp, or -inf when empty."""
        return float(self._buf[self._n - 1, 0]) if self._n else -np.inf

    def interpolate(self, times: np.ndarray) -> np.ndarray:
        """Poses (len(times), 3) at ``times``, linear between entries, held at the ends.

        Heading is interpolated along the shorter arc: the unwrapped heading is, and the
        result wrapped.
        """
        if self._n == 0:
            raise ValueError("cannot interpolate an empty trajectory")
        times = np.asarray(times, dtype=float)
        if times.size == 0:
            return np.empty((0, 3))
        t = self._buf[: self._n, 0]
        # only the entries that bracket [min(times), max(times)] take part (for a scan's
        # few times, Python's min and max of a list cost less than numpy's reductions)
        few = times.size <= _FEW_TIMES
        if few:
            listed = times.ravel().tolist()
            t_first, t_last = min(listed), max(listed)
        else:
            t_first, t_last = times.min(), times.max()
        lo = max(int(t.searchsorted(t_first, "left")) - 1, 0)
        hi = min(int(t.searchsorted(t_last, "right")) + 1, self._n)
        seg = self._buf[lo:hi]
        if len(seg) == 1:
            return np.tile(seg[0, 1:4], (times.size, 1))
        if few:
            return np.array(_interpolated_rows(listed, seg.tolist()))
        out = np.empty((times.size, 3))
        ts = seg[:, 0]
        out[:, 0] = np.interp(times, ts, seg[:, 1])
        out[:, 1] = np.interp(times, ts, seg[:, 2])
        out[:, 2] = wrap_angle(np.interp(times, ts, seg[:, 4]))
        return out


def _interpolated_rows(
    times: list[float], rows: list[list[float]]
) -> list[tuple[float, float, float]]:
    """np.interp of x, y and the unwrapped heading (columns 1, 2, 4 of ``rows``, at least
    two, their times in column 0) at a few finite ``times``, the heading wrapped, in Python
    floats: numpy's arithmetic (held at the ends, an entry's own values at its time, else
    ``f_j + slope (t - t_j)`` with ``slope = (f_{j+1} - f_j) / (t_{j+1} - t_j)``) and
    :func:`wrap_angle`'s scalar path (the same bits as its array path) without four calls'
    overhead."""
    ts = [r[0] for r in rows]
    out = []
    for x in times:
        j = bisect.bisect_right(ts, x) - 1  # ts[j] <= x < ts[j + 1]
        if j < 0 or j == len(ts) - 1 or ts[j] == x:
            r = rows[max(j, 0)]
            out.append((r[1], r[2], wrap_angle(r[4])))
            continue
        a, b = rows[j], rows[j + 1]
        dt, d = b[0] - a[0], x - a[0]
        out.append(
            (
                (b[1] - a[1]) / dt * d + a[1],
                (b[2] - a[2]) / dt * d + a[2],
                wrap_angle((b[4] - a[4]) / dt * d + a[4]),
            )
        )
    return out


class PoseStdLog:
    """The pose estimate's standard deviations over time, in the robot's travel frame.

    For the pose covariance ``P`` (its x, y block, world frame [m^2]) at heading
    ``theta``, with ``h = (cos theta, sin theta)`` along the heading and ``n = (-sin
    theta, cos theta)`` across it::

        sigma_along = sqrt(h^T P h),    sigma_across = sqrt(n^T P n)    [m]

    A push-broom map's points are as uncertain along the track as the pose they were
    projected with: a single pass down a featureless corridor lets ``sigma_along`` grow
    with the distance driven, which the map cannot show by itself.
    """

    def __init__(self) -> None:
        self._buf = np.empty((1024, 3))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, t: float, theta: float, covariance: np.ndarray) -> None:
        """Add the covariance (3x3, x, y [m], theta [rad]) at time ``t`` [s] and heading
        ``theta`` [rad]; times must not decrease."""
        if self._n == len(self._buf):
            self._buf = np.concatenate([self._buf, np.empty_like(self._buf)])
        c, s = math.cos(theta), math.sin(theta)
        pxx, pxy, pyy = covariance[0, 0], covariance[0, 1], covariance[1, 1]
        along = c * c * pxx + 2.0 * c * s * pxy + s * s * pyy
        across = s * s * pxx - 2.0 * c * s * pxy + c * c * pyy
        self._buf[self._n] = (t, math.sqrt(max(along, 0.0)), math.sqrt(max(across, 0.0)))
        self._n += 1

    @property
    def array(self) -> np.ndarray:
        """(N, 3): t [s], sigma_along [m], sigma_across [m] (a view)."""
        return self._buf[: self._n]

    def along_at(self, times: np.ndarray) -> np.ndarray:
        """sigma_along [m] at ``times`` [s], linear between entries, held at the ends;
        NaN everywhere when the log is empty (a mode with no covariance)."""
        times = np.asarray(times, dtype=float)
        if self._n == 0:
            return np.full(times.shape, np.nan)
        return np.interp(times, self._buf[: self._n, 0], self._buf[: self._n, 1])

    def copy(self) -> PoseStdLog:
        """An independent copy (a snapshot to read outside the session's lock)."""
        out = PoseStdLog()
        out._buf = self._buf[: max(self._n, 1)].copy()
        out._n = self._n
        return out

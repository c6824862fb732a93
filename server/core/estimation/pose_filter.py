"""What the two Kalman filters share: the pose accessors, the heading gate, Q, the checks.

The pose EKF (:class:`server.core.estimation.ekf.PoseEKF`, state (x, y, theta)) and the
wall-SLAM EKF (:class:`server.core.estimation.slam.WallSlamEKF`, state (x, y, theta,
kappa, walls...)) both begin with the robot pose ``(x, y, theta)`` [m, m, rad] in the world
frame fixed at the start pose; :class:`PoseFilter` gives their common interface on it.

Heading gate: a world-frame heading ``theta_z`` [rad] is accepted when its normalized
innovation passes::

    nu = wrap(theta_z - theta),   |nu| / sqrt(P_tt + r) <= heading_gate

with ``r`` the filter's heading variance [rad^2] (``r_theta``, scaled in the SLAM filter).
Each filter then applies the accepted heading with its own update form: the pose EKF with
filterpy's Joseph form on its 3x3 ``P``, the SLAM filter with the scalar update on its
sparse ``H`` (see the two modules).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import DriveLayout
from server.core.params import FilterParams

#: Standard deviation [m, m, rad] of the start pose in both filters.
INITIAL_STD = (1e-3, 1e-3, 1e-3)


def wrapped_residual(z: np.ndarray, hx: np.ndarray, angle_rows: tuple[int, ...]) -> np.ndarray:
    """z - hx with the rows in ``angle_rows`` wrapped to (-pi, pi]."""
    nu = np.asarray(z, dtype=float) - np.asarray(hx, dtype=float)
    for r in angle_rows:
        nu[r] = wrap_angle(nu[r])
    return nu


def wheel_variances(params: FilterParams, wheels: np.ndarray) -> np.ndarray:
    """The diagonal of Q (3,) [(rad/s)^2]: q_wheel + q_wheel_rel * u^2 for wheel speeds
    ``u``."""
    return np.asarray(params.q_wheel) + params.q_wheel_rel * wheels**2


def wheel_noise(params: FilterParams, wheels: np.ndarray) -> np.ndarray:
    """Q (3x3) [(rad/s)^2]: diag(q_wheel + q_wheel_rel * u^2) for wheel speeds ``u``."""
    return np.diag(wheel_variances(params, wheels))


def checked_input(wheels: np.ndarray, dt: float) -> np.ndarray | None:
    """The wheel speeds as floats, or None when they or ``dt`` cannot be a prediction step
    (dt <= 0, or anything not finite): such a step is skipped."""
    if not (dt > 0.0 and math.isfinite(dt)):
        return None
    wheels = np.asarray(wheels, dtype=float)
    # math.isfinite over the three floats: np.isfinite(...).all() costs several times more
    return wheels if all(map(math.isfinite, wheels.ravel().tolist())) else None


def symmetrized(p: np.ndarray) -> np.ndarray:
    """(P + P^T) / 2: a covariance kept symmetric after every step."""
    return 0.5 * (p + p.T)


@dataclass
class HeadingStats:
    """How many NorthStar headings the gate accepted and rejected."""

    accepted: int = 0
    rejected: int = 0


class PoseFilter(ABC):
    """A Kalman filter whose state begins with the pose (x, y, theta); see the module
    docstring for the heading gate both filters share."""

    def __init__(self, params: FilterParams, drive: DriveLayout) -> None:
        self.params = params
        self.drive = drive
        self.heading_stats = HeadingStats()

    @property
    @abstractmethod
    def _x(self) -> np.ndarray:
        """The whole state vector (n,) (a view: the filter's own storage)."""

    @property
    @abstractmethod
    def _p(self) -> np.ndarray:
        """The whole covariance (n, n) (a view: the filter's own storage)."""

    @property
    def state(self) -> np.ndarray:
        """(x, y, theta) [m, m, rad], a copy."""
        return self._x[:3].copy()

    @property
    def covariance(self) -> np.ndarray:
        """The pose block P_rr (3x3), a copy."""
        return self._p[:3, :3].copy()

    def set_params(self, params: FilterParams) -> None:
        """Apply new Q, R, gate or mode from the next step on."""
        self.params = params

    @abstractmethod
    def predict(self, wheels: np.ndarray, dt: float) -> None:
        """Propagate the pose by wheel speeds ``wheels`` [rad/s] held for ``dt`` [s]."""

    @abstractmethod
    def correct_pose(self, x: float, y: float, theta: float | None) -> bool:
        """The ``thesis`` correction with z = (x, y[, theta]) [m, m, rad], H = I. Returns
        whether theta passed the gate (False when no theta was given)."""

    def correct_heading(self, theta: float) -> bool:
        """Correct with a world-frame heading ``theta`` [rad]; False if gated out."""
        r = self._heading_variance()
        nu = self._gated_heading(theta, r)
        if nu is None:
            return False
        self._update_heading(theta, nu, r)
        return True

    def _heading_variance(self) -> float:
        """r [rad^2]: the variance a heading is fused with."""
        return self.params.r_theta

    @abstractmethod
    def _update_heading(self, theta: float, nu: float, r: float) -> None:
        """Apply an accepted heading ``theta`` (innovation ``nu``, variance ``r``)."""

    def _gated_heading(self, theta: float, r: float) -> float | None:
        """The wrapped innovation of heading ``theta`` [rad] if it passes the gate
        |nu| / sqrt(P_tt + r) <= heading_gate, else None; counted either way."""
        if not math.isfinite(theta):
            self.heading_stats.rejected += 1
            return None
        nu = wrap_angle(theta - self._x[2])
        if not abs(nu) / math.sqrt(self._p[2, 2] + r) <= self.params.heading_gate:
            self.heading_stats.rejected += 1
            return None
        self.heading_stats.accepted += 1
        return nu

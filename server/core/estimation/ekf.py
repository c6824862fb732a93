"""The Extended Kalman Filter on the robot pose (the seed's "Filtro"), built on filterpy.

State ``s = (x, y, theta)`` [m, m, rad] in the world frame fixed at the start pose, with
covariance ``P`` (3x3). Two correction modes (``FilterParams.mode``), switchable at any
time:

``thesis`` — the original system. Prediction from the *commanded* motion: the last
:class:`~server.core.events.DriveCommand` turned into wheel speeds ``u``. Correction with
``z = (x_odometry, y_odometry, theta_northstar)``, ``H = I3``, ``R = diag(r_x, r_y,
r_theta)`` (``H`` = the first two rows when no fresh NorthStar heading is at hand).

``increment`` — odometry increments drive the prediction: the displacement between two
odometry readings, expressed in the robot frame (:func:`server.core.kinematics.body_increment`)
and turned into the equivalent wheel speeds, is applied from the filter's own heading;
the NorthStar heading is the only correction, ``z = theta``, ``H = (0, 0, 1)``.

Prediction (both modes)::

    s-  = f(s, u, dt)                                   (server.core.kinematics.motion)
    P-  = A_x P A_x^T + A_u Q A_u^T,   Q = diag(q_wheel + q_wheel_rel * u^2)  [(rad/s)^2]

Correction (filterpy's ``update``, Joseph form)::

    nu = wrap(z - H s-),   S = H P- H^T + R,   K = P- H^T S^-1
    s  = s- + K nu,        P = (I - K H) P- (I - K H)^T + K R K^T

Every angle residual is wrapped to (-pi, pi]. A heading whose normalized innovation
``|nu| / sqrt(S)`` exceeds ``heading_gate`` is rejected and counted. ``P`` is kept
symmetric after every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from drivers.omnidrive import DriveLayout
from server.core.kinematics import jacobians, motion, wrap_angle
from server.core.params import FilterParams

_H_THETA = np.array([[0.0, 0.0, 1.0]])


def wrapped_residual(z: np.ndarray, hx: np.ndarray, angle_rows: tuple[int, ...]) -> np.ndarray:
    """z - hx with the rows in ``angle_rows`` wrapped to (-pi, pi]."""
    nu = np.asarray(z, dtype=float) - np.asarray(hx, dtype=float)
    for r in angle_rows:
        nu[r] = wrap_angle(nu[r])
    return nu


def wheel_noise(params: FilterParams, wheels: np.ndarray) -> np.ndarray:
    """Q (3x3) [(rad/s)^2]: diag(q_wheel + q_wheel_rel * u^2) for wheel speeds ``u``."""
    return np.diag(np.asarray(params.q_wheel) + params.q_wheel_rel * wheels**2)


def checked_input(wheels: np.ndarray, dt: float) -> np.ndarray | None:
    """The wheel speeds as floats, or None when they or ``dt`` cannot be a prediction step
    (dt <= 0, or anything not finite): such a step is skipped."""
    if not (dt > 0.0 and math.isfinite(dt)):
        return None
    wheels = np.asarray(wheels, dtype=float)
    return wheels if np.all(np.isfinite(wheels)) else None


@dataclass
class HeadingStats:
    """How many NorthStar headings the gate accepted and rejected."""

    accepted: int = 0
    rejected: int = 0


class PoseEKF:
    """The 3-state pose filter; see the module docstring for its equations."""

    def __init__(
        self,
        params: FilterParams,
        drive: DriveLayout,
        initial: tuple[float, float, float] = (0.0, 0.0, 0.0),
        initial_std: tuple[float, float, float] = (1e-3, 1e-3, 1e-3),
    ) -> None:
        self.params = params
        self.drive = drive
        self._kf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
        self._kf.x = np.array(initial, dtype=float).reshape(3, 1)
        self._kf.P = np.diag(np.square(initial_std))
        self.heading_stats = HeadingStats()

    @property
    def state(self) -> np.ndarray:
        """(x, y, theta) [m, m, rad], a copy."""
        return self._kf.x[:, 0].copy()

    @property
    def covariance(self) -> np.ndarray:
        """P (3x3), a copy."""
        return self._kf.P.copy()

    def set_params(self, params: FilterParams) -> None:
        """Apply new Q, R, gate or mode from the next step on."""
        self.params = params

    def predict(self, wheels: np.ndarray, dt: float) -> None:
        """Propagate the state by wheel speeds ``wheels`` [rad/s] held for ``dt`` [s]."""
        wheels = checked_input(wheels, dt)
        if wheels is None:
            return
        kf = self._kf
        s = kf.x[:, 0]
        a_x, a_u = jacobians(s, wheels, dt, self.drive)
        q = wheel_noise(self.params, wheels)
        kf.x = motion(s, wheels, dt, self.drive).reshape(3, 1)
        kf.x[2, 0] = wrap_angle(kf.x[2, 0])
        kf.P = a_x @ kf.P @ a_x.T + a_u @ q @ a_u.T
        self._symmetrize()

    def correct_heading(self, theta: float) -> bool:
        """Correct with a heading ``theta`` [rad] in the world frame; False if gated out."""
        if not self._heading_passes(theta):
            return False
        r = self.params.r_theta
        self._kf.update(
            np.array([[theta]]),
            HJacobian=lambda _x: _H_THETA,
            Hx=lambda x: _H_THETA @ x,
            R=np.array([[r]]),
            residual=lambda z, hx: wrapped_residual(z, hx, (0,)),
        )
        self._finish_update()
        return True

    def correct_pose(self, x: float, y: float, theta: float | None) -> bool:
        """The ``thesis`` correction with z = (x, y[, theta]), H = I. Returns whether theta
        passed the gate (False when no theta was given)."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        use_theta = theta is not None and self._heading_passes(theta)
        p = self.params
        if use_theta:
            h = np.eye(3)
            z = np.array([[x], [y], [theta]])
            r = np.diag([p.r_x, p.r_y, p.r_theta])
            angle_rows: tuple[int, ...] = (2,)
        else:
            h = np.eye(3)[:2]
            z = np.array([[x], [y]])
            r = np.diag([p.r_x, p.r_y])
            angle_rows = ()
        self._kf.update(
            z,
            HJacobian=lambda _x: h,
            Hx=lambda s: h @ s,
            R=r,
            residual=lambda zz, hx: wrapped_residual(zz, hx, angle_rows),
        )
        self._finish_update()
        return use_theta

    def _heading_passes(self, theta: float) -> bool:
        """The Mahalanobis gate on a heading: |nu| / sqrt(P_tt + r_theta) <= gate."""
        if not math.isfinite(theta):
            return False
        nu = wrap_angle(theta - self._kf.x[2, 0])
        ok = abs(nu) / math.sqrt(self._kf.P[2, 2] + self.params.r_theta) <= self.params.heading_gate
        if ok:
            self.heading_stats.accepted += 1
        else:
            self.heading_stats.rejected += 1
        return ok

    def _finish_update(self) -> None:
        self._kf.x[2, 0] = wrap_angle(self._kf.x[2, 0])
        self._symmetrize()

    def _symmetrize(self) -> None:
        p = self._kf.P
        self._kf.P = 0.5 * (p + p.T)

"""The Extended Kalman Filter on the robot pose (the thesis's "Filtro"), built on filterpy.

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
``|nu| / sqrt(S)`` exceeds ``heading_gate`` is rejected and counted (the gate both filters
share, :mod:`server.core.estimation.pose_filter`). ``P`` is kept symmetric after every step.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from drivers.angles import wrap_angle
from drivers.omnidrive import DriveLayout
from server.core.estimation.pose_filter import (
    INITIAL_STD,
    PoseFilter,
    checked_input,
    symmetrized,
    wheel_noise,
    wrapped_residual,
)
from server.core.kinematics import linearized
from server.core.params import FilterParams

_H_THETA = np.array([[0.0, 0.0, 1.0]])


class PoseEKF(PoseFilter):
    """The 3-state pose filter; see the module docstring for its equations."""

    def __init__(
        self,
        params: FilterParams,
        drive: DriveLayout,
        initial: tuple[float, float, float] = (0.0, 0.0, 0.0),
        initial_std: tuple[float, float, float] = INITIAL_STD,
    ) -> None:
        super().__init__(params, drive)
        self._kf = ExtendedKalmanFilter(dim_x=3, dim_z=1)
        self._kf.x = np.array(initial, dtype=float).reshape(3, 1)
        self._kf.P = np.diag(np.square(initial_std))

    @property
    def _x(self) -> np.ndarray:
        return self._kf.x[:, 0]

    @property
    def _p(self) -> np.ndarray:
        return self._kf.P

    def predict(self, wheels: np.ndarray, dt: float) -> None:
        """Propagate the state by wheel speeds ``wheels`` [rad/s] held for ``dt`` [s]."""
        wheels = checked_input(wheels, dt)
        if wheels is None:
            return
        kf = self._kf
        s = kf.x[:, 0]
        x_next, a_x, a_u = linearized(s, wheels, dt, self.drive)
        q = wheel_noise(self.params, wheels)
        kf.x = x_next.reshape(3, 1)
        kf.x[2, 0] = wrap_angle(kf.x[2, 0])
        kf.P = symmetrized(a_x @ kf.P @ a_x.T + a_u @ q @ a_u.T)

    def _update_heading(self, theta: float, nu: float, r: float) -> None:
        self._update(np.array([[theta]]), _H_THETA, np.array([[r]]), (0,))

    def correct_pose(self, x: float, y: float, theta: float | None) -> bool:
        """The ``thesis`` correction with z = (x, y[, theta]), H = I (the first two rows
        without theta). Returns whether theta passed the gate (False when none was given)."""
        if not (math.isfinite(x) and math.isfinite(y)):
            return False
        p = self.params
        use_theta = theta is not None and self._gated_heading(theta, p.r_theta) is not None
        if use_theta:
            z = np.array([[x], [y], [theta]])
            self._update(z, np.eye(3), np.diag([p.r_x, p.r_y, p.r_theta]), (2,))
        else:
            z = np.array([[x], [y]])
            self._update(z, np.eye(3)[:2], np.diag([p.r_x, p.r_y]), ())
        return use_theta

    def _update(
        self, z: np.ndarray, h: np.ndarray, r: np.ndarray, angle_rows: tuple[int, ...]
    ) -> None:
        """filterpy's Joseph-form update with a linear ``H`` and the rows ``angle_rows`` of
        the residual wrapped; then theta wrapped and ``P`` symmetrised."""
        self._kf.update(
            z,
            HJacobian=lambda _x: h,
            Hx=lambda s: h @ s,
            R=r,
            residual=lambda zz, hx: wrapped_residual(zz, hx, angle_rows),
        )
        self._kf.x[2, 0] = wrap_angle(self._kf.x[2, 0])
        self._kf.P = symmetrized(self._kf.P)

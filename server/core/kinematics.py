"""The omnidirectional motion model of the EKF (the thesis's "Modelo").

State ``s = (x, y, theta)``: position [m] and heading [rad] of the robot in the world frame
(fixed at the start pose). Input ``u = (w1, w2, w3)``: wheel angular speeds [rad/s], held
for a time step ``dt`` [s]. With J the layout's body matrix (:mod:`drivers.omnidrive`),
the body velocity is ``(vx, vy, omega) = J u`` (robot frame) and the motion model with the
mid-point heading ``m = theta + omega dt / 2`` is::

    x'     = x + (cos m * vx - sin m * vy) dt
    y'     = y + (sin m * vx + cos m * vy) dt
    theta' = theta + omega dt

Its Jacobians are ``A_x = df/ds`` (3x3) and ``A_u = df/du = df/dv @ J`` (3x3), used by the
EKF's prediction ``P- = A_x P A_x^T + A_u Q A_u^T``.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import PRESETS, DriveLayout, layout

__all__ = [
    "PRESETS",
    "DriveLayout",
    "OdometryCorrection",
    "body_increment",
    "jacobians",
    "layout",
    "linearized",
    "motion",
    "odometry_to_start_frame",
]


def _mid_point(
    state: np.ndarray, wheels: np.ndarray, dt: float, drive: DriveLayout
) -> tuple[tuple[float, float, float], tuple[float, float, float], float, float]:
    """The pose (x, y, theta), the body velocity (vx, vy, omega) and cos m, sin m of the
    mid-point heading ``m = theta + omega dt / 2``, as floats (numpy scalars are slower)."""
    vx, vy, om = drive.wheels_to_body(wheels).tolist()
    x, y, th = np.asarray(state, dtype=float).tolist()
    m = th + 0.5 * om * dt
    return (x, y, th), (vx, vy, om), math.cos(m), math.sin(m)


def _motion(pose: tuple, v: tuple, c: float, s: float, dt: float) -> np.ndarray:
    (x, y, th), (vx, vy, om) = pose, v
    return np.array([x + (c * vx - s * vy) * dt, y + (s * vx + c * vy) * dt, th + om * dt])


def _jacobians(
    v: tuple, c: float, s: float, dt: float, drive: DriveLayout
) -> tuple[np.ndarray, np.ndarray]:
    vx, vy, _ = v
    dx_dm = (-s * vx - c * vy) * dt
    dy_dm = (c * vx - s * vy) * dt
    a_x = np.array([[1.0, 0.0, dx_dm], [0.0, 1.0, dy_dm], [0.0, 0.0, 1.0]])
    df_dv = np.array(
        [
            [c * dt, -s * dt, dx_dm * 0.5 * dt],
            [s * dt, c * dt, dy_dm * 0.5 * dt],
            [0.0, 0.0, dt],
        ]
    )
    return a_x, np.dot(df_dv, drive.body_matrix)  # np.dot: @ costs more on 3x3


def motion(state: np.ndarray, wheels: np.ndarray, dt: float, drive: DriveLayout) -> np.ndarray:
    """f(s, u): the pose after holding wheel speeds ``wheels`` [rad/s] for ``dt`` [s]."""
    pose, v, c, s = _mid_point(state, wheels, dt, drive)
    return _motion(pose, v, c, s, dt)


def jacobians(
    state: np.ndarray, wheels: np.ndarray, dt: float, drive: DriveLayout
) -> tuple[np.ndarray, np.ndarray]:
    """(A_x, A_u): the analytic Jacobians of :func:`motion` w.r.t. state and wheel speeds."""
    _, v, c, s = _mid_point(state, wheels, dt, drive)
    return _jacobians(v, c, s, dt, drive)


def linearized(
    state: np.ndarray, wheels: np.ndarray, dt: float, drive: DriveLayout
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(f(s, u), A_x, A_u): :func:`motion` and :func:`jacobians` at once (the EKF
    prediction needs both), the body velocity and mid-point heading evaluated once."""
    pose, v, c, s = _mid_point(state, wheels, dt, drive)
    return (_motion(pose, v, c, s, dt), *_jacobians(v, c, s, dt, drive))


def body_increment(
    prev: tuple[float, float, float], cur: tuple[float, float, float]
) -> tuple[float, float, float]:
    """The displacement between two odometry poses (x, y, phi), in the robot frame.

    Returns ``(dx, dy, dphi)`` with the translation expressed in the robot frame at the
    mid-point heading ``phi_prev + dphi / 2``, the inverse of :func:`motion`'s integration,
    so that ``motion`` with the equivalent wheel speeds reproduces the odometry exactly.
    """
    dphi = wrap_angle(cur[2] - prev[2])
    m = prev[2] + 0.5 * dphi
    c, s = math.cos(m), math.sin(m)
    gx, gy = cur[0] - prev[0], cur[1] - prev[1]
    return c * gx + s * gy, -s * gx + c * gy, dphi


def odometry_to_start_frame(
    origin: tuple[float, float, float], cur: tuple[float, float, float]
) -> tuple[float, float, float]:
    """An odometry pose (x, y, phi) in the world frame fixed at the first reading ``origin``."""
    c, s = math.cos(origin[2]), math.sin(origin[2])
    gx, gy = cur[0] - origin[0], cur[1] - origin[1]
    return c * gx + s * gy, -s * gx + c * gy, wrap_angle(cur[2] - origin[2])


class OdometryCorrection:
    """Odometry poses re-integrated with calibrated scale factors.

    ``scale`` = (s_x, s_y, s_theta): the odometry reports s times the true motion per axis
    (:class:`server.core.params.OdometryScale`). Each increment between two raw poses,
    (dx, dy, dphi) = :func:`body_increment`, becomes (dx / s_x, dy / s_y, dphi / s_theta)
    and is integrated at the mid-point heading like :func:`motion`. With all scales 1 the
    raw poses pass through unchanged (bit for bit).
    """

    def __init__(self) -> None:
        self._raw: tuple[float, float, float] | None = None
        self._pose: tuple[float, float, float] | None = None

    def correct(
        self, raw: tuple[float, float, float], scale: tuple[float, float, float]
    ) -> tuple[float, float, float]:
        """The corrected pose for the raw odometry pose ``raw`` (x, y, phi)."""
        prev, self._raw = self._raw, raw
        if prev is None or self._pose is None or scale == (1.0, 1.0, 1.0):
            self._pose = raw
            return raw
        dx, dy, dphi = body_increment(prev, raw)
        dx, dy, dphi = dx / scale[0], dy / scale[1], dphi / scale[2]
        x, y, phi = self._pose
        m = phi + 0.5 * dphi
        c, s = math.cos(m), math.sin(m)
        self._pose = (x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(phi + dphi))
        return self._pose

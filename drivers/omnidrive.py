"""The Robotino's omnidirectional drive layout, as the robot's own controller computes it.

This is the official drive-layout code (REC API2 ``OmniDriveModel``, controld2/3) and the
single source of the wheel geometry for the estimator (:mod:`server.core.kinematics`) and the
simulated robot (:mod:`drivers.sim`).

Geometry (robot frame: x forward, y left, counter-clockwise angles): three omni wheels at
``alpha_i`` = 60, 180 and 300 deg from +x at distance ``rb`` [m] from the centre, radius
``rw`` [m], motor gear ``gear``:1. Wheel i's rim speed for a body velocity
``v = (vx, vy, omega)`` is ``-sin(alpha_i) vx + cos(alpha_i) vy + rb omega``, so

    wheel angular speed  w = (1/rw) A v,   A = [[-sin a_i, cos a_i, rb]]_i      [rad/s]
    motor speed          m = w * gear * 60 / (2 pi)                             [rpm]

which is the official code's ``m1 = (-(sqrt3/2) vx + vy/2 + rb omega) k`` etc. with
``k = 60 gear / (2 pi rw)`` (docs/reference/robotino-rest-api.md, Kinematics).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: Wheel mounting angles [rad] from the robot's +x axis; motor 2 is at the rear.
WHEEL_ANGLES = np.radians([60.0, 180.0, 300.0])


@dataclass(frozen=True)
class DriveLayout:
    """Wheel geometry of one Robotino model: centre-to-wheel ``rb`` [m], radius ``rw`` [m]."""

    rb: float
    rw: float
    gear: float
    name: str = "custom"

    def __post_init__(self) -> None:
        if not (self.rb > 0 and self.rw > 0 and self.gear > 0):
            raise ValueError(f"drive layout needs rb, rw, gear > 0, got {self}")

    @cached_property
    def rim_matrix(self) -> np.ndarray:
        """A (3x3): wheel rim speeds [m/s] = A @ (vx, vy, omega)."""
        a = WHEEL_ANGLES
        return np.column_stack([-np.sin(a), np.cos(a), np.full(3, self.rb)])

    @cached_property
    def wheel_matrix(self) -> np.ndarray:
        """A / rw: wheel angular speeds [rad/s] = M @ (vx, vy, omega)."""
        return self.rim_matrix / self.rw

    @cached_property
    def body_matrix(self) -> np.ndarray:
        """J = inverse of :attr:`wheel_matrix`: (vx, vy, omega) = J @ wheel speeds [rad/s]."""
        return np.linalg.inv(self.wheel_matrix)

    @property
    def rpm_per_rad_s(self) -> float:
        """Motor rpm per wheel rad/s: gear * 60 / (2 pi)."""
        return self.gear * 60.0 / (2.0 * math.pi)

    def body_to_wheels(self, v: np.ndarray) -> np.ndarray:
        """Wheel angular speeds [rad/s] for body velocities ``v`` (..., 3)."""
        # np.dot: the same product as @ for a 2-D right side, at less cost per call
        return np.dot(np.asarray(v, dtype=float), self.wheel_matrix.T)

    def wheels_to_body(self, w: np.ndarray) -> np.ndarray:
        """Body velocities (vx, vy, omega) for wheel angular speeds ``w`` (..., 3) [rad/s]."""
        return np.dot(np.asarray(w, dtype=float), self.body_matrix.T)  # see body_to_wheels

    def body_to_rpm(self, v: np.ndarray) -> np.ndarray:
        """Motor speeds [rpm] for body velocities ``v``."""
        return self.body_to_wheels(v) * self.rpm_per_rad_s

    def rpm_to_body(self, m: np.ndarray) -> np.ndarray:
        """Body velocities for motor speeds ``m`` [rpm]."""
        return self.wheels_to_body(np.asarray(m, dtype=float) / self.rpm_per_rad_s)


PRESETS: dict[str, DriveLayout] = {
    "robotino2": DriveLayout(rb=0.132, rw=0.040, gear=16.0, name="robotino2"),
    "robotino3": DriveLayout(rb=0.175, rw=0.060, gear=32.0, name="robotino3"),
}


def layout(name: str) -> DriveLayout:
    """The preset ``name`` (``robotino2`` or ``robotino3``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown robot model {name!r}; choose one of {sorted(PRESETS)}") from None

"""A careful operator: drives a waypoint route from the robot's TRUE pose.

The route is a polyline of floor-plan waypoints (x, y) [m]. For each leg the operator first
turns on the spot to face the leg (omega = sign(e) min(OMEGA_TURN, 0.8 sqrt(2 alpha |e|),
K_TURN |e|), e the heading error, alpha the robot's angular acceleration: it brakes in time
and settles without overshoot at the 10 Hz command rate), then drives forward along
it: vx = min(cruise, 0.9 sqrt(2 a d)) with d the distance left (so it stops on the
waypoint), vy = -K_CROSS * c (c the signed cross-track offset, left positive) and
omega = K_HEADING * e. A leg ends within ARRIVE_M of its end point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from drivers.angles import wrap_angle

OMEGA_TURN = 0.8  # [rad/s]
K_HEADING = 2.0  # [1/s]
K_TURN = 2.0  # [1/s] proportional gain of the final approach of a turn
K_CROSS = 1.0  # [1/s]
MAX_VY = 0.1  # [m/s]
ARRIVE_M = 0.02
ALIGNED_RAD = math.radians(0.3)


class WaypointFollower:
    """Velocity commands (vx, vy, omega) [robot frame] that drive ``waypoints`` in order.

    ``cruise`` [m/s] is the driving speed, ``accel`` [m/s^2] and ``alpha`` [rad/s^2] the
    robot's limits the operator respects when stopping. ``leg`` is the index of the leg
    being driven (leg k goes from waypoint k to k + 1); ``done`` is true at the end.
    """

    def __init__(
        self,
        waypoints: Sequence[tuple[float, float]],
        cruise: float = 0.4,
        accel: float = 0.4,
        alpha: float = 3.0,
    ) -> None:
        if len(waypoints) < 2:
            raise ValueError("a route needs at least two waypoints")
        self.waypoints = [(float(x), float(y)) for x, y in waypoints]
        self.cruise, self.accel, self.alpha = cruise, accel, alpha
        self.leg = 0
        self.turning = True

    @property
    def done(self) -> bool:
        return self.leg >= len(self.waypoints) - 1

    def command(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """The command for the true pose (x, y [m], theta [rad]); zeros once done."""
        while not self.done:
            (x0, y0), (x1, y1) = self.waypoints[self.leg], self.waypoints[self.leg + 1]
            length = math.hypot(x1 - x0, y1 - y0)
            ux, uy = (x1 - x0) / length, (y1 - y0) / length
            along = (x - x0) * ux + (y - y0) * uy
            if length - along > ARRIVE_M:
                break
            self.leg += 1
            self.turning = True
        if self.done:
            return 0.0, 0.0, 0.0
        heading = math.atan2(uy, ux)
        err = wrap_angle(heading - theta)
        if self.turning:
            if abs(err) > ALIGNED_RAD:
                w = min(OMEGA_TURN, 0.8 * math.sqrt(2.0 * self.alpha * abs(err)), K_TURN * abs(err))
                return 0.0, 0.0, math.copysign(w, err)
            self.turning = False
        cross = -(x - x0) * uy + (y - y0) * ux  # left of the leg positive
        left = length - along
        vx = min(self.cruise, 0.9 * math.sqrt(2.0 * self.accel * max(left, 0.0)))
        vy_world = max(-MAX_VY, min(MAX_VY, -K_CROSS * cross))
        # The lateral correction is along the leg's left normal; express it in the robot frame.
        nx, ny = -uy * vy_world, ux * vy_world
        c, s = math.cos(theta), math.sin(theta)
        return vx + (c * nx + s * ny), -s * nx + c * ny, K_HEADING * err

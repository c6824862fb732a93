"""The reactive navigator: a pure state machine (no clock, no I/O).

States:

- ``IDLE``: zero velocity.
- ``CRUISE``: drive the course (``course`` = (vx, vy, omega), by default straight ahead at
  ``cruise_speed``).
- ``AVOID``: entered from CRUISE when any front IR sensor (sensor 1 at 0 deg, sensor 2 at
  +40 deg, sensor 9 at -40 deg) reads under ``ir_threshold_m``; rotate counter-clockwise
  at ``turn_rate`` until all three read at least ``ir_threshold_m + ir_hysteresis_m``,
  then CRUISE again.
- ``MANUAL``: the operator's velocity, dropped to zero when not refreshed for
  ``manual_timeout_s`` (the dead-man).
- ``ESTOP``: the bumper was pressed (in any moving state): zero until :meth:`reset_estop`.
- ``FAULT``: IR or odometry data older than ``stale_timeout_s`` while moving: zero until
  the operator starts again.

Every velocity is clamped to ``max_speed`` [m/s] (on the norm of (vx, vy)) and
``max_omega`` [rad/s]. Times ``t`` are the events' seconds.
"""

from __future__ import annotations

import math
from enum import StrEnum

from server.core.params import NavigationParams

#: Indices (0-based) of the three front IR sensors: 0 deg, +40 deg, -40 deg.
FRONT_SENSORS = (0, 1, 8)


class NavState(StrEnum):
    """The navigator's states."""

    IDLE = "idle"
    CRUISE = "cruise"
    AVOID = "avoid"
    MANUAL = "manual"
    ESTOP = "estop"
    FAULT = "fault"


Velocity = tuple[float, float, float]
ZERO: Velocity = (0.0, 0.0, 0.0)


class Navigator:
    """See the module docstring."""

    def __init__(self, params: NavigationParams) -> None:
        self.params = params
        self.state = NavState.IDLE
        self.fault_reason = ""
        self.course: Velocity | None = None
        self._manual: Velocity = ZERO
        self._manual_t = -math.inf
        self._last_ir: tuple[float, ...] | None = None
        self._last_ir_t: float | None = None
        self._last_odo_t: float | None = None
        self._bumper = False

    # -- operator commands -------------------------------------------------------------
    def start_autonomous(self, t: float, course: Velocity | None = None) -> None:
        """Cruise along ``course`` (default: straight ahead at the cruise speed)."""
        if self.state is not NavState.ESTOP:
            self.course = course
            self.state = NavState.CRUISE
            self._mark_fresh(t)

    def start_manual(self, t: float) -> None:
        """Hand the robot to the operator (zero until the first drive command)."""
        if self.state is not NavState.ESTOP:
            self._manual, self._manual_t = ZERO, -math.inf
            self.state = NavState.MANUAL
            self._mark_fresh(t)

    def drive(self, t: float, vx: float, vy: float, omega: float) -> bool:
        """An operator velocity, held for ``manual_timeout_s``; False unless in MANUAL."""
        if self.state is not NavState.MANUAL:
            return False
        self._manual = self._clamp((vx, vy, omega))
        self._manual_t = t
        return True

    def stop(self) -> None:
        """Back to IDLE (an e-stop stays until reset)."""
        if self.state is not NavState.ESTOP:
            self.state = NavState.IDLE

    def reset_estop(self) -> bool:
        """Leave ESTOP for IDLE; False while the bumper is still pressed or not in ESTOP."""
        if self.state is NavState.ESTOP and not self._bumper:
            self.state = NavState.IDLE
            return True
        return False

    # -- sensor inputs -----------------------------------------------------------------
    def on_ir(self, t: float, distances: tuple[float, ...]) -> None:
        """Take the nine IR distances [m]."""
        self._last_ir, self._last_ir_t = distances, t

    def on_odometry(self, t: float) -> None:
        """Note that odometry is alive."""
        self._last_odo_t = t

    def on_bumper(self, pressed: bool) -> None:
        """A pressed bumper in any state but IDLE/FAULT is an e-stop."""
        self._bumper = pressed
        if pressed and self.state not in (NavState.IDLE, NavState.FAULT):
            self.state = NavState.ESTOP

    # -- output --------------------------------------------------------------------------
    def command(self, t: float) -> Velocity:
        """The velocity to send at time ``t`` (advances CRUISE/AVOID and the timeouts)."""
        if self.state in (NavState.CRUISE, NavState.AVOID, NavState.MANUAL):
            stale = self._stale_source(t)
            if stale:
                self.state = NavState.FAULT
                self.fault_reason = f"{stale} data older than {self.params.stale_timeout_s} s"
        match self.state:
            case NavState.CRUISE | NavState.AVOID:
                return self._autonomous()
            case NavState.MANUAL:
                if t - self._manual_t > self.params.manual_timeout_s:
                    return ZERO
                return self._manual
            case _:
                return ZERO

    def set_params(self, params: NavigationParams) -> None:
        """Apply new speeds, threshold or timeouts."""
        self.params = params

    # -- internals -----------------------------------------------------------------------
    def _autonomous(self) -> Velocity:
        p = self.params
        front = [self._last_ir[i] for i in FRONT_SENSORS] if self._last_ir else []
        if self.state is NavState.CRUISE and any(d < p.ir_threshold_m for d in front):
            self.state = NavState.AVOID
        elif self.state is NavState.AVOID and all(
            d >= p.ir_threshold_m + p.ir_hysteresis_m for d in front
        ):
            self.state = NavState.CRUISE
        if self.state is NavState.AVOID:
            return self._clamp((0.0, 0.0, p.turn_rate))
        return self._clamp(self.course or (p.cruise_speed, 0.0, 0.0))

    def _clamp(self, v: Velocity) -> Velocity:
        vx, vy, om = (x if math.isfinite(x) else 0.0 for x in v)
        speed = math.hypot(vx, vy)
        if speed > self.params.max_speed:
            k = self.params.max_speed / speed
            vx, vy = vx * k, vy * k
        om = max(-self.params.max_omega, min(self.params.max_omega, om))
        return (vx, vy, om)

    def _mark_fresh(self, t: float) -> None:
        """Starting counts as fresh data, so a start is judged from now on."""
        self._last_ir_t = t if self._last_ir_t is None else max(self._last_ir_t, t)
        self._last_odo_t = t if self._last_odo_t is None else max(self._last_odo_t, t)

    def _stale_source(self, t: float) -> str:
        limit = self.params.stale_timeout_s
        if self._last_odo_t is not None and t - self._last_odo_t > limit:
            return "odometry"
        if self._last_ir_t is not None and t - self._last_ir_t > limit:
            return "IR"
        return ""

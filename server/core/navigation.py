"""The navigator: a pure state machine (no clock, no I/O) that drives a corridor on its own.

Inputs, all from events (the pipeline hands them over): the nine IR distances, odometry
liveness, the bumper, after every odometry reading the odometry pose (x, y, theta
[m, m, rad] in the start frame: smooth, so the local geometry uses it) and the filter's
position estimate (for the done check), and each scan's wall-base points (in the same
odometry frame, one per side of the robot; the push-broom laser's scan plane is across the
direction of travel, so they are the corridor's walls beside the robot). Times ``t`` are
the events' seconds.

States (autonomous ones marked *):

- ``IDLE``: zero velocity.
- ``CRUISE`` *: follow the corridor at ``cruise_speed``. A straight line is fitted to each
  side's wall points of the last ``wall_memory_m`` of travel; the corridor axis psi is their
  mean direction and the offset e from the middle is (d_left - d_right) / 2 (d: distance to
  a side's line; with one side only, its distance minus the last half width seen). The
  heading command is psi + clamp(follow_gain * e, +-follow_max_correction_rad) and
  omega = heading_gain * wrap_angle(command - theta), at most ``turn_rate``. With no wall, straight
  on. A ``course`` given to :meth:`Navigator.start_autonomous` replaces the following.
- ``AVOID`` *: the thesis's rule. Entered from CRUISE when any front IR sensor (sensor 1 at
  0 deg, sensor 2 at +40 deg, sensor 9 at -40 deg) reads under ``ir_threshold_m`` and
  nothing more is known: rotate counter-clockwise at ``turn_rate`` until all three read at
  least min(ir_threshold_m + ir_hysteresis_m, ir_max_m), then CRUISE. Also when only a
  +-40 deg sensor is blocked (something beside the path).
- ``CORNER`` *: the sensor straight ahead is blocked where one side's wall has ended (the
  corridor turns): rotate towards the open side to psi +- pi/2, then CRUISE (a new
  corridor: the walls are forgotten).
- ``TURN_AROUND`` *: the sensor straight ahead is blocked with walls on both sides (a dead
  end, or something across the corridor), or after BACKOFF: rotate counter-clockwise to
  psi + pi (after BACKOFF: theta + pi), then CRUISE back along the same walls (left and
  right swapped).
- ``BACKOFF`` *: a turn found no way out after a full circle (2 pi), or the robot stayed
  within ``stuck_radius_m`` of one spot for ``stuck_timeout_s``: reverse at
  ``backoff_speed`` for ``backoff_distance_m`` (less when a rear IR sensor, 160 or 200 deg,
  reads under the threshold; at most twice the time that takes), then TURN_AROUND.
  A CORNER or TURN_AROUND that reaches its heading with the front still blocked keeps
  turning the same way until the front is clear, so its full circle also ends in BACKOFF.
- ``DONE``: the route is covered (a TURN_AROUND was completed: the corridor is driven
  both ways; or the heading turned by a full lap, |net rotation| >= 2 pi - pi/4: a loop)
  and the position estimate, back within ``done_radius_m`` of the start (which it left by
  at least ``done_excursion_m``), has passed its closest approach to it (the thesis's
  two-pass drive, or a lap of a loop): zero velocity, :attr:`Navigator.done` is true. The
  estimate is the filter's: as good as the EKF mode (``slam`` closes a loop within
  centimetres; ``increment`` may be metres off).
- ``MANUAL``: the operator's velocity, dropped to zero when not refreshed for
  ``manual_timeout_s`` (the dead-man).
- ``ESTOP``: the bumper was pressed (in any moving state): zero until :meth:`reset_estop`.
- ``FAULT``: IR or odometry data older than ``stale_timeout_s`` while moving: zero until
  the operator starts again.

Every velocity is clamped to ``max_speed`` [m/s] (on the norm of (vx, vy)) and
``max_omega`` [rad/s]. Every change of state is logged with its time and reason
(:attr:`Navigator.transitions`).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from drivers.angles import wrap_angle
from server.core.landmarks.wall_base import column_median
from server.core.params import NavigationParams

#: Indices (0-based) of the three front IR sensors: 0 deg, +40 deg, -40 deg.
FRONT_SENSORS = (0, 1, 8)
#: Indices of the two rear IR sensors: 160 deg and 200 deg.
REAR_SENSORS = (4, 5)
#: Wall sides, as the laser's wall-base points carry them (left = +y of the robot).
LEFT, RIGHT = 1, -1
#: A side counts as walled at a blockage when its wall was seen within this travel [m].
SIDE_RECENT_M = 0.5
#: A side's wall line is used only within this angle of the heading [rad].
WALL_ALIGN_RAD = math.radians(50.0)
#: Points farther than this from a side's median line are not on the wall [m].
WALL_OUTLIER_M = 0.15
#: Fewest points and least extent [m] for a side's wall line.
WALL_MIN_POINTS, WALL_MIN_EXTENT_M = 5, 0.3
#: A side's line is refitted once this many new points came (one per scan and side).
REFIT_POINTS = 3
#: Wall points of scans begun this soon [s] after a turn ended are not taken (still turning).
WALL_SETTLE_S = 0.5
#: The half width assumed before both walls of a corridor were seen [m].
DEFAULT_HALF_WIDTH_M = 1.0
#: Within the done radius, the start counts as reached once the distance to it has grown
#: again by this much [m] (the closest approach is past).
DONE_PASSED_M = 0.05
#: Net heading change [rad] that counts as a lap of a loop.
LAP_ROTATION_RAD = 2.0 * math.pi - math.pi / 4
#: Transitions kept in :attr:`Navigator.transitions`.
TRANSITION_LOG = 200


class NavState(StrEnum):
    """The navigator's states."""

    IDLE = "idle"
    CRUISE = "cruise"
    AVOID = "avoid"
    CORNER = "corner"
    TURN_AROUND = "turn_around"
    BACKOFF = "backoff"
    DONE = "done"
    MANUAL = "manual"
    ESTOP = "estop"
    FAULT = "fault"


#: The states in which the navigator drives by itself.
AUTONOMOUS = frozenset(
    {NavState.CRUISE, NavState.AVOID, NavState.CORNER, NavState.TURN_AROUND, NavState.BACKOFF}
)
#: The states in which the robot may move.
MOVING = AUTONOMOUS | {NavState.MANUAL}
_TURNING = frozenset({NavState.AVOID, NavState.CORNER, NavState.TURN_AROUND})

Velocity = tuple[float, float, float]
ZERO: Velocity = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Transition:
    """One change of state at event time ``t`` [s], with the reason."""

    t: float
    source: NavState
    target: NavState
    reason: str

    def as_dict(self) -> dict:
        """The status document's form: ``t``, ``from``, ``to``, ``reason``."""
        return {
            "t": self.t,
            "from": self.source.value,
            "to": self.target.value,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class WallLine:
    """A side's wall in the odometry's start frame: unit direction ``u`` along the heading, a point
    ``c`` on it, and the robot's distance ``d`` [m] to it."""

    u: np.ndarray
    c: np.ndarray
    d: float


class Navigator:
    """See the module docstring."""

    def __init__(self, params: NavigationParams) -> None:
        self.params = params
        self.state = NavState.IDLE
        self.fault_reason = ""
        self.course: Velocity | None = None
        self.transitions: deque[Transition] = deque(maxlen=TRANSITION_LOG)
        self.transition_count = 0
        self.done = False
        self.done_t: float | None = None
        self.distance_m = 0.0  # travelled since the last start [m], from the pose estimate
        self._manual: Velocity = ZERO
        self._manual_t = -math.inf
        self._last_ir: tuple[float, ...] | None = None
        self._last_ir_t: float | None = None
        self._last_odo_t: float | None = None
        self._bumper = False
        self._pose: tuple[float, float, float] | None = None
        self._position: tuple[float, float] | None = None  # best estimate, for done
        self._start: tuple[float, float] | None = None
        self._excursion = 0.0
        self._net_rotation = 0.0  # signed heading change since the start [rad]
        self._turned_around = False
        self._closest = math.inf  # closest approach to the start within the done radius [m]
        self._anchor: tuple[float, float, float] | None = None  # (x, y, t) of the last progress
        self._walls = {LEFT: WallTrace(), RIGHT: WallTrace()}
        self._lines: dict[int, WallLine] | None = None  # until the pose or walls change
        self._half_width = DEFAULT_HALF_WIDTH_M
        self._turned = 0.0  # |rotation| since entering the current state [rad]
        self._turn_needed = 0.0  # rotation the current turn asks for [rad]
        self._turn_dir = 1.0
        self._state_t = 0.0
        self._now = 0.0  # the latest event time seen [s]: transitions without a time get it
        self._backoff_from: tuple[float, float] | None = None

    # -- operator commands -------------------------------------------------------------
    def start_autonomous(self, t: float, course: Velocity | None = None) -> None:
        """Drive by itself from here (``course``: a fixed (vx, vy, omega) instead of
        following the corridor); the current pose becomes the start."""
        if self.state is not NavState.ESTOP:
            self.course = course
            self.done, self.done_t = False, None
            self.distance_m, self._excursion = 0.0, 0.0
            self._net_rotation, self._turned_around = 0.0, False
            self._closest = math.inf
            self._start = self._position
            self._anchor = (*self._pose[:2], t) if self._pose else None
            self._forget_walls()
            self._set(t, NavState.CRUISE, "started autonomous")
            self._mark_fresh(t)

    def start_manual(self, t: float) -> None:
        """Hand the robot to the operator (zero until the first drive command)."""
        if self.state is not NavState.ESTOP:
            self._manual, self._manual_t = ZERO, -math.inf
            self._set(t, NavState.MANUAL, "started manual")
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
            self._set(self._now, NavState.IDLE, "stopped")

    def reset_estop(self) -> bool:
        """Leave ESTOP for IDLE; False while the bumper is still pressed or not in ESTOP."""
        if self.state is NavState.ESTOP and not self._bumper:
            self._set(self._now, NavState.IDLE, "e-stop reset")
            return True
        return False

    # -- sensor inputs -----------------------------------------------------------------
    def on_ir(self, t: float, distances: tuple[float, ...]) -> None:
        """Take the nine IR distances [m]."""
        self._last_ir, self._last_ir_t = distances, t
        self._now = max(self._now, t)

    def on_odometry(self, t: float) -> None:
        """Note that odometry is alive."""
        self._last_odo_t = t
        self._now = max(self._now, t)

    def on_pose(
        self,
        t: float,
        x: float,
        y: float,
        theta: float,
        estimate: tuple[float, float] | None = None,
    ) -> None:
        """The pose after an odometry reading: (x, y, theta) [m, m, rad] in the odometry's
        start frame, smooth from reading to reading (travel, rotation, progress and the
        wall lines use it), and ``estimate`` (x, y) [m], the best estimate of the position
        in the start frame (the done check uses it; default the odometry's)."""
        if self._pose is not None:
            step = math.hypot(x - self._pose[0], y - self._pose[1])
            dtheta = wrap_angle(theta - self._pose[2])
            self._turned += abs(dtheta)
            if self.state in MOVING:
                self.distance_m += step
                self._net_rotation += dtheta
        self._pose = (x, y, theta)
        self._lines = None
        self._position = estimate if estimate is not None else (x, y)
        if self.state not in AUTONOMOUS:
            return
        if self._start is None:
            self._start = self._position
        self._excursion = max(self._excursion, math.dist(self._position, self._start))
        if self._anchor is None or math.dist((x, y), self._anchor[:2]) > self.params.stuck_radius_m:
            self._anchor = (x, y, t)

    @property
    def now(self) -> float:
        """The latest event time the navigator has seen [s]."""
        return self._now

    @property
    def takes_walls(self) -> bool:
        """Whether :meth:`on_walls` would use wall points now (it does while cruising)."""
        return self.state is NavState.CRUISE and self._pose is not None

    def on_walls(self, t: float, points: np.ndarray, sides: np.ndarray) -> None:
        """One scan's wall-base points: (k, 2+) world x, y [m], their sides (1 left,
        -1 right), scan time ``t`` [s]. Taken only while cruising, from WALL_SETTLE_S after
        a turn (a scan taken in a turn sweeps across the walls), and only within
        ``wall_max_m`` of the robot."""
        if (
            self._pose is None
            or self.state is not NavState.CRUISE
            or t < self._state_t + WALL_SETTLE_S
        ):
            return
        x, y = self._pose[:2]
        s_min = self.distance_m - self.params.wall_memory_m
        for (px, py), side in zip(np.asarray(points)[:, :2], np.asarray(sides), strict=True):
            trace = self._walls.get(int(side))
            if trace is not None and math.hypot(px - x, py - y) <= self.params.wall_max_m:
                trace.add(self.distance_m, float(px), float(py), s_min)
                self._lines = None

    def on_bumper(self, pressed: bool) -> None:
        """A pressed bumper in any state but IDLE/FAULT/DONE is an e-stop."""
        self._bumper = pressed
        if pressed and self.state not in (NavState.IDLE, NavState.FAULT, NavState.DONE):
            self._set(self._now, NavState.ESTOP, "bumper pressed")

    # -- output --------------------------------------------------------------------------
    def command(self, t: float) -> Velocity:
        """The velocity to send at time ``t`` (advances the autonomous states and the
        timeouts)."""
        if self.state in MOVING:
            stale = self._stale_source(t)
            if stale:
                self.fault_reason = f"{stale} data older than {self.params.stale_timeout_s} s"
                self._set(t, NavState.FAULT, self.fault_reason)
        if self.state in AUTONOMOUS:
            return self._clamp(self._autonomous(t))
        if self.state is NavState.MANUAL:
            if t - self._manual_t > self.params.manual_timeout_s:
                return ZERO
            return self._manual
        return ZERO

    def summary(self, last: int = 8) -> dict:
        """The status document's ``navigation``: ``state``, ``done``, ``distance_m`` driven
        since the start, ``transitions`` (the ``last`` ones, oldest first: t, from, to,
        reason) and their total ``transition_count``."""
        return {
            "state": self.state.value,
            "done": self.done,
            "distance_m": round(self.distance_m, 3),
            "transitions": [tr.as_dict() for tr in list(self.transitions)[-last:]],
            "transition_count": self.transition_count,
        }

    def set_params(self, params: NavigationParams) -> None:
        """Apply new speeds, thresholds, gains or timeouts."""
        self.params = params

    def wall_lines(self) -> dict[int, WallLine]:
        """The side walls the corridor following uses now: each side's line (fitted to its
        points of the last ``wall_memory_m`` of travel) within WALL_ALIGN_RAD of the
        heading, oriented along it, with the robot's distance to it."""
        if self._pose is None:
            return {}
        if self._lines is not None:
            return self._lines
        x, y, th = self._pose
        heading = np.array([math.cos(th), math.sin(th)])
        out = {}
        for side, trace in self._walls.items():
            line = trace.line(self.distance_m - self.params.wall_memory_m)
            if line is None:
                continue
            u, c = line
            u = u if float(u @ heading) >= 0.0 else -u
            if float(u @ heading) >= math.cos(WALL_ALIGN_RAD):
                d = abs(float(u[0] * (y - c[1]) - u[1] * (x - c[0])))
                out[side] = WallLine(u, c, d)
        self._lines = out
        return out

    # -- internals -----------------------------------------------------------------------
    def _set(self, t: float, state: NavState, reason: str) -> None:
        self._now = max(self._now, t)
        if state is not self.state:
            self.transitions.append(Transition(t, self.state, state, reason))
            self.transition_count += 1
        self.state, self._state_t, self._turned = state, t, 0.0

    def _autonomous(self, t: float) -> Velocity:
        p = self.params
        ir = self._last_ir or (p.ir_max_m,) * 9
        front = [ir[i] for i in FRONT_SENSORS]
        blocked = any(d < p.ir_threshold_m for d in front)
        clear = all(d >= min(p.ir_threshold_m + p.ir_hysteresis_m, p.ir_max_m) for d in front)
        if self._is_done():
            self.done, self.done_t = True, t
            self._set(t, NavState.DONE, f"back at the start ({self._closest:.2f} m)")
            return ZERO
        if (
            self.state is not NavState.BACKOFF
            and self._anchor is not None
            and t - self._anchor[2] > p.stuck_timeout_s
        ):
            self._backoff(t, f"no progress for {p.stuck_timeout_s:g} s")
        if self.state in _TURNING and self._turned >= 2.0 * math.pi and not clear:
            self._backoff(t, "a full turn found no way out")
        match self.state:
            case NavState.CRUISE:
                if blocked:
                    return self._on_blocked(t)
                if self.course is not None:
                    return self.course
                return self._follow()
            case NavState.AVOID:
                if clear:
                    self._set(t, NavState.CRUISE, "front clear")
                    return self._follow()
                return (0.0, 0.0, p.turn_rate)
            case NavState.CORNER | NavState.TURN_AROUND:
                if self._turned >= self._turn_needed - p.turn_tolerance_rad and clear:
                    if self.state is NavState.CORNER:
                        self._forget_walls()
                    else:
                        self._swap_walls()
                        self._turned_around = True
                    self._set(t, NavState.CRUISE, "turn done")
                    return self._follow()
                return (0.0, 0.0, self._turn_dir * p.turn_rate)
            case _:  # BACKOFF
                return self._backing(t, ir)

    def _on_blocked(self, t: float) -> Velocity:
        """CRUISE with the front blocked: a dead end, a corner, or the thesis's avoid turn."""
        p = self.params
        axis = self._axis(self.wall_lines())
        walled = {side: self._recent(side) for side in (LEFT, RIGHT)}
        ahead = self._last_ir is not None and self._last_ir[0] < p.ir_threshold_m
        if not ahead:  # only a +-40 deg sensor: something beside the path, not its end
            axis = None
        if axis is not None and walled[LEFT] and walled[RIGHT]:
            self._turn(t, NavState.TURN_AROUND, axis + math.pi, 1.0, "dead end")
        elif axis is not None and walled[LEFT] != walled[RIGHT]:
            side = 1.0 if walled[RIGHT] else -1.0  # turn towards the open side
            name = "left" if side > 0 else "right"
            self._turn(t, NavState.CORNER, axis + side * math.pi / 2, side, f"corner, {name} open")
        else:
            self._set(t, NavState.AVOID, f"front IR under {p.ir_threshold_m} m")
            return (0.0, 0.0, p.turn_rate)
        return (0.0, 0.0, self._turn_dir * p.turn_rate)

    def _turn(self, t: float, state: NavState, target: float, direction: float, why: str) -> None:
        th = self._pose[2] if self._pose else 0.0
        self._set(t, state, why)
        self._turn_dir = direction
        self._turn_needed = (direction * (target - th)) % (2.0 * math.pi)

    def _backoff(self, t: float, why: str) -> None:
        self._set(t, NavState.BACKOFF, why)
        self._backoff_from = self._pose[:2] if self._pose else None
        if self._pose is not None:
            self._anchor = (*self._pose[:2], t)

    def _backing(self, t: float, ir: tuple[float, ...]) -> Velocity:
        p = self.params
        backed = math.dist(self._pose[:2], self._backoff_from) if self._backoff_from else 0.0
        rear_blocked = any(ir[i] < p.ir_threshold_m for i in REAR_SENSORS)
        too_long = t - self._state_t > 2.0 * p.backoff_distance_m / p.backoff_speed
        if backed >= p.backoff_distance_m or rear_blocked or too_long:
            th = self._pose[2] if self._pose else 0.0
            self._turn(t, NavState.TURN_AROUND, th + math.pi, 1.0, "backed off")
            return (0.0, 0.0, p.turn_rate)
        return (-p.backoff_speed, 0.0, 0.0)

    def _follow(self) -> Velocity:
        """CRUISE's velocity: along the corridor's axis, steering towards its middle."""
        p = self.params
        if self._pose is None:
            return (p.cruise_speed, 0.0, 0.0)
        lines = self.wall_lines()
        axis = self._axis(lines)
        if axis is None:
            return (p.cruise_speed, 0.0, 0.0)
        if LEFT in lines and RIGHT in lines:
            self._half_width = 0.5 * (lines[LEFT].d + lines[RIGHT].d)
            offset = 0.5 * (lines[LEFT].d - lines[RIGHT].d)
        elif LEFT in lines:
            offset = lines[LEFT].d - self._half_width
        else:
            offset = self._half_width - lines[RIGHT].d
        corr = max(
            -p.follow_max_correction_rad, min(p.follow_max_correction_rad, p.follow_gain * offset)
        )
        err = wrap_angle(axis + corr - self._pose[2])
        omega = max(-p.turn_rate, min(p.turn_rate, p.heading_gain * err))
        return (p.cruise_speed, 0.0, omega)

    def _axis(self, lines: dict[int, WallLine]) -> float | None:
        """The corridor's direction [rad] along the heading, from the side walls in use."""
        if not lines:
            return None
        u = sum(line.u for line in lines.values())
        return math.atan2(float(u[1]), float(u[0]))

    def _recent(self, side: int) -> bool:
        return self._walls[side].last_s >= self.distance_m - SIDE_RECENT_M

    def _forget_walls(self) -> None:
        self._walls, self._lines = {LEFT: WallTrace(), RIGHT: WallTrace()}, None

    def _swap_walls(self) -> None:
        self._walls = {LEFT: self._walls[RIGHT], RIGHT: self._walls[LEFT]}
        self._lines = None

    def _is_done(self) -> bool:
        p = self.params
        if self._position is None or self._start is None or self.course is not None:
            return False
        lap = abs(self._net_rotation) >= LAP_ROTATION_RAD
        if not (lap or self._turned_around) or self._excursion < p.done_excursion_m:
            return False
        d = math.dist(self._position, self._start)
        if d > p.done_radius_m:
            self._closest = math.inf
            return False
        if d < self._closest:  # still closing in on the start
            self._closest = d
            return False
        return d > self._closest + DONE_PASSED_M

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


class WallTrace:
    """One side's wall-base points [s, x, y] in arrival order (s: the distance travelled
    [m] when each came), kept in one numpy buffer, and the line fitted to them."""

    def __init__(self, capacity: int = 512) -> None:
        self._a = np.empty((capacity, 3))
        self._lo = self._hi = 0
        self._fit: tuple[int, int, tuple[np.ndarray, np.ndarray] | None] | None = None

    @property
    def last_s(self) -> float:
        """Travel [m] at the newest point (-inf without one)."""
        return float(self._a[self._hi - 1, 0]) if self._hi > self._lo else -math.inf

    def add(self, s: float, x: float, y: float, s_min: float) -> None:
        """Append a point; points older than ``s_min`` [m of travel] are dropped."""
        self._prune(s_min)
        if self._hi == len(self._a):
            n = self._hi - self._lo
            if n == len(self._a):  # full of recent points: keep the newer half
                self._lo += n // 2
                n -= n // 2
            self._a[:n] = self._a[self._lo : self._hi]
            self._lo, self._hi = 0, n
        self._a[self._hi] = (s, x, y)
        self._hi += 1

    def line(self, s_min: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(unit direction, centroid) of the points since ``s_min``, or None
        (:func:`fit_wall_line`); refitted once REFIT_POINTS new points came."""
        self._prune(s_min)
        if self._hi == self._lo:
            self._fit = None
        elif self._fit is None or self._hi - self._fit[1] >= REFIT_POINTS:
            self._fit = (self._lo, self._hi, fit_wall_line(self._a[self._lo : self._hi, 1:]))
        return self._fit[2] if self._fit else None

    def _prune(self, s_min: float) -> None:
        self._lo += int(np.searchsorted(self._a[self._lo : self._hi, 0], s_min))


def fit_wall_line(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """A robust straight line through ``pts`` (n, 2) [m], in arrival order along the wall:
    (unit direction, centroid of the inliers).

    First a median line, which a minority of stray points (a person's legs, an open door's
    leaf, a recess) cannot tilt: its angle is the median of the (axial) angles of the
    chords p[i] -> p[i + n/2] (a = (ref + median(wrap_angle(2 phi_i - ref))) / 2, ref the
    circular mean of the doubled chord angles 2 phi_i), its offset the median of the points'
    offsets across it. Then the total least squares line (principal axis of the 2x2
    covariance, angle 0.5 atan2(2 s_xy, s_xx - s_yy)) through the points within
    WALL_OUTLIER_M of it. None with fewer than WALL_MIN_POINTS points, an extent under
    WALL_MIN_EXTENT_M, or fewer than half of the points on the line.
    """
    n = len(pts)
    if n < WALL_MIN_POINTS:
        return None
    h = n // 2
    chords = pts[h : 2 * h] - pts[:h]
    twice = 2.0 * np.arctan2(chords[:, 1], chords[:, 0])  # doubled: a line has no sense
    ref = math.atan2(float(np.sin(twice).sum()), float(np.cos(twice).sum()))
    a = 0.5 * (ref + _median(wrap_angle(twice - ref)))
    normal = np.array([-math.sin(a), math.cos(a)])
    across = pts @ normal
    keep = np.abs(across - _median(across)) <= WALL_OUTLIER_M
    if 2 * int(keep.sum()) < n:
        return None
    return _total_least_squares(pts[keep])


def _median(a: np.ndarray) -> float:
    return float(column_median(a[:, None])[0])


def _total_least_squares(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    if len(pts) < WALL_MIN_POINTS:
        return None
    c = pts.sum(axis=0) / len(pts)
    q = pts - c
    sxx, syy, sxy = float(q[:, 0] @ q[:, 0]), float(q[:, 1] @ q[:, 1]), float(q[:, 0] @ q[:, 1])
    a = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    u = np.array([math.cos(a), math.sin(a)])
    along = q @ u
    if float(along.max() - along.min()) < WALL_MIN_EXTENT_M:
        return None
    return u, c

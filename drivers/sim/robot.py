"""A simulated Robotino in a :class:`drivers.sim.world.World`: true motion and its sensors.

True motion: the commanded body velocity (vx, vy [m/s], omega [rad/s], robot frame) is
clipped to the robot's limits (|v| <= 0.8 m/s, |omega| <= 180 deg/s) and approached with
at most 0.4 m/s^2 linear and 0.4 / rb rad/s^2 angular acceleration (the same rim
acceleration). The pose integrates at the mid-point heading. The chassis (a cylinder of
radius CHASSIS_RADIUS_M) cannot enter a solid: a step that would overlap one is not taken
and the velocity drops to zero, and the bumper reads pressed while the chassis touches.
Like the real controller, a command older than COMMAND_TIMEOUT_S stops the robot.

Error profile (:mod:`drivers.sim.error_profile`): under ``seed`` the robot moves exactly as
commanded and its laser sits where the mount says. Under ``realistic`` the odometry scales
the body velocity it measures, the true pose also moves by the slip the wheels do not see
(the odometry integrates the wheel velocity only), the laser sits on the misaligned mount
and the floor tilts the robot (the laser's beams are cast with that roll, pitch and
height).

Sensors: wheel odometry (:mod:`drivers.sim.odometry`), 9 IR distance sensors, the bumper,
power management, the URG-04LX laser (:mod:`drivers.sim.laser`) and, when the world has
projector rooms, the NorthStar 2 (:mod:`drivers.sim.northstar_model`).

Thread safety: none. A real-time backend (the protocol emulators) must serialise calls
to :meth:`SimRobot.step`, :meth:`SimRobot.set_velocity` and the sensor methods with one
lock of its own; the lockstep simulation calls them from one thread.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import DriveLayout, layout
from drivers.sim.error_profile import ErrorProfile, draw_profile
from drivers.sim.laser import ScanSample, UrgLaser, push_broom_mount
from drivers.sim.northstar_model import NorthStarMeasurement
from drivers.sim.northstar_sensor import make_northstar
from drivers.sim.odometry import WheelOdometry
from drivers.sim.world import World

MAX_SPEED = 0.8  # [m/s]
MAX_OMEGA = math.pi  # [rad/s]
MAX_ACCEL = 0.4  # [m/s^2]
CHASSIS_RADIUS_M = 0.19
CHASSIS_Z = (0.02, 0.25)  # height band of the chassis and bumper [m]
COMMAND_TIMEOUT_S = 0.5
CLEARANCE_EXACT_M = CHASSIS_RADIUS_M + 0.40  # see SimRobot._clearance
CONTROL_DT = 0.01  # [s] the controller's cycle; step(dt) sub-steps at this rate

IR_COUNT = 9
IR_ANGLES = np.radians(40.0 * np.arange(IR_COUNT))  # sensor 1 forward, counter-clockwise
IR_HEIGHT_M = 0.06
IR_MIN_M, IR_MAX_M = 0.04, 0.30


class HeadingSensor(Protocol):
    """What the robot needs of a NorthStar model: a reading for a true world pose."""

    def measure(self, x: float, y: float, theta: float) -> NorthStarMeasurement: ...


def ir_sigma(r: np.ndarray) -> np.ndarray:
    """IR noise s.d. [m]: 3 mm plus 3 % of the distance."""
    return 0.003 + 0.03 * np.asarray(r, dtype=float)


class SimRobot:
    """The true state of a simulated Robotino and what its sensors report.

    ``world`` the world; ``seed`` seeds every random element (odometry radius errors and
    slip, laser, IR and NorthStar noise) through independent streams of one
    ``numpy.random.SeedSequence``; ``mount`` the laser mount (4x4 robot <- laser, default
    :func:`drivers.sim.laser.push_broom_mount`); ``model`` a :data:`drivers.omnidrive.PRESETS`
    name or a :class:`DriveLayout`; ``noise_free`` makes every sensor ideal (exact odometry,
    noiseless ranges, NorthStar without bias or noise); ``northstar`` any object with
    ``measure(x, y, theta)`` (default: built from the world's rooms); ``profile`` the error
    profile (a :data:`drivers.sim.error_profile.PROFILES` name, drawn for ``seed``, or an
    :class:`ErrorProfile`); it applies with ``noise_free`` too (ideal sensors on a robot
    that is still mis-calibrated). ``mount`` is the nominal mount; the laser's true mount is
    ``profile.true_mount(mount)``.
    """

    def __init__(
        self,
        world: World,
        seed: int = 0,
        mount: np.ndarray | None = None,
        model: str | DriveLayout = "robotino2",
        noise_free: bool = False,
        northstar: HeadingSensor | None = None,
        start: tuple[float, float, float] | None = None,
        profile: str | ErrorProfile = "seed",
    ) -> None:
        self.world = world
        self.profile = draw_profile(profile, seed) if isinstance(profile, str) else profile
        self.layout = layout(model) if isinstance(model, str) else model
        self.noise_free = noise_free
        streams = np.random.SeedSequence(seed).spawn(4)
        rng_odo, rng_laser, rng_ir, rng_ns = (np.random.default_rng(s) for s in streams)
        self.odometry_model = WheelOdometry(
            self.layout, rng_odo, noise_free, self.profile.odometry_scale
        )
        nominal = push_broom_mount() if mount is None else mount
        self.laser = UrgLaser(self.profile.true_mount(nominal), rng_laser, noise_free)
        self._rng_ir = rng_ir
        self.northstar_model = northstar
        if northstar is None and world.northstar:
            ns_seed = int(rng_ns.integers(2**31))
            self.northstar_model = make_northstar(world.northstar, ns_seed, noise_free)
        self.x, self.y, self.theta = start if start is not None else world.start
        self.v = np.zeros(3)  # true body velocity (vx, vy, omega)
        self.command = np.zeros(3)
        self.t = 0.0
        self._command_t = -math.inf
        self._blocked = False
        self._energy_j = 0.0
        self._history: deque[tuple[float, float, float, float]] = deque(maxlen=64)
        self._history.append((self.t, self.x, self.y, self.theta))
        self._unwrapped = self.theta
        self._clear = (self.x, self.y, -math.inf)

    # -- motion -----------------------------------------------------------------------------

    def set_velocity(self, vx: float, vy: float, omega: float) -> None:
        """Command a body velocity (robot frame); clipped to 0.8 m/s and 180 deg/s."""
        v = np.array([vx, vy, omega], dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"velocity command must be finite, got {v}")
        speed = math.hypot(v[0], v[1])
        if speed > MAX_SPEED:
            v[:2] *= MAX_SPEED / speed
        v[2] = min(max(v[2], -MAX_OMEGA), MAX_OMEGA)
        self.command = v
        self._command_t = self.t

    def step(self, dt: float) -> None:
        """Advance the true state and the odometry by ``dt`` [s] (sub-steps of 10 ms)."""
        if dt < 0 or not math.isfinite(dt):
            raise ValueError(f"step needs a finite dt >= 0, got {dt}")
        n = max(1, math.ceil(dt / CONTROL_DT - 1e-9))
        for _ in range(n):
            self._step(dt / n)

    def _step(self, dt: float) -> None:
        fresh = self.t - self._command_t <= COMMAND_TIMEOUT_S
        tx, ty, tw = (float(c) for c in self.command) if fresh else (0.0, 0.0, 0.0)
        vx, vy, om = (float(c) for c in self.v)
        dvx, dvy = tx - vx, ty - vy
        dv_norm = math.hypot(dvx, dvy)
        if dv_norm > MAX_ACCEL * dt:
            dvx, dvy = dvx * MAX_ACCEL * dt / dv_norm, dvy * MAX_ACCEL * dt / dv_norm
        alpha = MAX_ACCEL / self.layout.rb
        vx, vy, om = vx + dvx, vy + dvy, om + min(max(tw - om, -alpha * dt), alpha * dt)
        th_m = self.theta + om * dt / 2.0
        c, s = math.cos(th_m), math.sin(th_m)
        gx, gy = vx, vy  # ground velocity: the wheels' plus the slip they do not see
        if self.profile.slips:
            sx, sy = self.profile.slip_velocity(vx, om)
            gx, gy = vx + sx, vy + sy
        nx = self.x + (gx * c - gy * s) * dt
        ny = self.y + (gx * s + gy * c) * dt
        moved = self._clearance(nx, ny) >= CHASSIS_RADIUS_M
        self._blocked = not moved
        if not moved:
            vx = vy = om = 0.0
        else:
            self.x, self.y = nx, ny
            self._unwrapped += om * dt
            self.theta = wrap_angle(self._unwrapped)
        self.v = np.array([vx, vy, om])
        self.odometry_model.update((vx, vy, om), dt)
        self.t += dt
        self._energy_j += self._current(self.v) * 24.0 * dt
        self._history.append((self.t, self.x, self.y, self._unwrapped))

    def _clearance(self, x: float, y: float) -> float:
        """Horizontal distance [m] from (x, y) to the nearest solid in the chassis band.

        Exact when below CLEARANCE_EXACT_M; otherwise a lower bound d0 - |p - p0| from the
        last exact distance d0 at p0 (distance is 1-Lipschitz), which is all the contact
        test and the IR sensors need.
        """
        x0, y0, d0 = self._clear
        bound = d0 - math.hypot(x - x0, y - y0)
        if bound >= CLEARANCE_EXACT_M:
            return bound
        dist, _ = self.world.footprint_distance(np.array([[x, y]]), *CHASSIS_Z)
        self._clear = (x, y, float(dist[0]))
        return float(dist[0])

    def true_pose(self) -> tuple[float, float, float]:
        """(x, y, theta) [m, m, rad] of the robot in the world frame, now."""
        return self.x, self.y, self.theta

    def pose_at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True (x, y, theta) at ``times`` within the last 0.6 s, linearly interpolated."""
        h = np.array(self._history)
        times = np.clip(times, h[0, 0], h[-1, 0])
        return (
            np.interp(times, h[:, 0], h[:, 1]),
            np.interp(times, h[:, 0], h[:, 2]),
            np.interp(times, h[:, 0], h[:, 3]),
        )

    # -- sensors ----------------------------------------------------------------------------

    def odometry(self) -> tuple[float, float, float, float, float, float, int]:
        """(x, y, rot, vx, vy, omega, seq) as ``GET /data/odometry``: m, m, rad, m/s, rad/s."""
        return self.odometry_model.reading()

    def distances(self) -> list[float]:
        """The 9 IR distances [m] (sensor 1 forward, CCW 40 deg apart), clipped to 0.04-0.30."""
        if self._clearance(self.x, self.y) > CHASSIS_RADIUS_M + IR_MAX_M:
            return [IR_MAX_M] * IR_COUNT  # nothing within any sensor's range
        ang = self.theta + IR_ANGLES
        dirs = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(IR_COUNT)])
        origins = np.column_stack(
            [
                self.x + CHASSIS_RADIUS_M * dirs[:, 0],
                self.y + CHASSIS_RADIUS_M * dirs[:, 1],
                np.full(IR_COUNT, IR_HEIGHT_M),
            ]
        )
        r, _ = self.world.raycast(origins, dirs, max_range=IR_MAX_M + 0.05)
        if not self.noise_free:
            finite = np.isfinite(r)
            r[finite] += self._rng_ir.standard_normal(int(finite.sum())) * ir_sigma(r[finite])
        return [float(v) for v in np.clip(r, IR_MIN_M, IR_MAX_M)]

    def bumper(self) -> bool:
        """True while the chassis touches a solid (or a step into one was refused)."""
        return bool(self._blocked or self._clearance(self.x, self.y) <= CHASSIS_RADIUS_M + 0.002)

    @staticmethod
    def _current(v: np.ndarray) -> float:
        return 0.6 + 1.2 * math.hypot(v[0], v[1]) + 0.2 * abs(v[2])

    def power(self) -> dict:
        """Power management like ``GET /data/powermanagement``: voltage [V], current [A]."""
        charge_ah = 7.0  # two 12 V lead batteries of 7 Ah in series
        used = self._energy_j / 24.0 / 3600.0 / charge_ah
        voltage = 25.2 - 2.4 * used - 0.05 * self._current(self.v)
        return {
            "voltage": round(float(voltage), 3),
            "current": round(float(self._current(self.v)), 3),
            "batteryLow": bool(voltage < 22.0),
            "ext_power": False,
            "num_chargers": 0,
        }

    def scan(self) -> ScanSample:
        """The laser scan of the turn that ended now, with its truth (per-beam timing)."""
        return self.laser.scan(self.world, self.t, self.pose_at, self.profile.floor)

    def laser_scan(self) -> tuple[np.ndarray, int]:
        """(ranges_mm (682,) int for steps 44..725, codes < 20; timestamp [ms] of step 44)."""
        s = self.scan()
        return s.ranges_mm, round(s.t_first * 1000.0)

    def northstar(self) -> NorthStarMeasurement | None:
        """The NorthStar 2 reading at the true pose now, or None when the world has none."""
        if self.northstar_model is None:
            return None
        return self.northstar_model.measure(self.x, self.y, self.theta)

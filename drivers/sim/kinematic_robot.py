"""A minimal robot for the REST emulator: commanded velocity integrated in a fixed square room.

State (odometry frame = the room's frame, origin at the room's centre, the robot starting
there facing +x): pose (x, y, phi) and body velocity v = (vx, vy, omega) in the robot frame.
Each step of ``dt`` moves v toward the clamped target command u:

    u          = command with |(vx, vy)| <= max_speed and |omega| <= max_omega
    dv_lin     = clip-by-norm(u_lin - v_lin, max_accel * dt)                      [m/s]
    d_omega    = clip(u_omega - omega, +-(max_accel / rb) * dt)                    [rad/s]

(the angular limit is the rim acceleration ``max_accel`` of a pure rotation, rb from the
drive layout), then integrates the pose with the mid-step heading:

    x   += (vx cos(phi_m) - vy sin(phi_m)) dt,   y += (vx sin(phi_m) + vy cos(phi_m)) dt,
    phi += omega dt,                             phi_m = phi + omega dt / 2.

The odometry it reports is this exact pose (wrapped to (-pi, pi]) with ``seq`` counting
controller cycles of ``cycle_s``. The IR sensors sit on a circle of ``ir_radius_m`` at
headings phi + 40 deg (n - 1) and ray-cast against the room's four walls, clamped to the
0.04-0.30 m range (nothing within range reads 0.30; a sensor pushed through a wall reads
0.04). The laser (/data/scan0) is a
horizontal Hokuyo URG-04LX at the robot's centre. Walls do not stop the robot (no collision
model); the bumper is never pressed. Every ``set_velocity`` call is logged with its time.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import PRESETS, DriveLayout

#: IR sensor range [m] and headings [rad] relative to the robot's +x axis.
IR_MIN_M, IR_MAX_M = 0.04, 0.30
IR_HEADINGS = np.radians(40.0 * np.arange(9))

#: Hokuyo URG-04LX as read by the robot's laser daemon: steps 44..725, front step 384.
LASER_STEP = 2.0 * math.pi / 1024.0
LASER_FIRST, LASER_FRONT, LASER_LAST = 44, 384, 725
LASER_SCAN_TIME_S = 0.1
LASER_RANGE_MIN_M, LASER_RANGE_MAX_M = 0.02, 5.6

#: Integration step [s].
STEP_S = 0.005


def ray_to_square(
    px: float | np.ndarray, py: float | np.ndarray, angles: np.ndarray, half: float
) -> np.ndarray:
    """Distance [m] from (px, py) along ``angles`` [rad] to the walls ``|x| = half, |y| = half``.

    Arguments broadcast (one origin per ray or one for all). Each wall is a segment; a ray
    that meets none gives ``inf``. Works from inside or outside the square.
    """
    dx, dy = np.cos(angles), np.sin(angles)
    best = np.full(np.shape(angles), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for wall in (half, -half):
            t = (wall - px) / dx  # vertical walls x = +-half
            ok = (t > 0) & (np.abs(py + t * dy) <= half)
            best = np.where(ok & (t < best), t, best)
            t = (wall - py) / dy  # horizontal walls y = +-half
            ok = (t > 0) & (np.abs(px + t * dx) <= half)
            best = np.where(ok & (t < best), t, best)
    return best


class KinematicRobot:
    """A :class:`~drivers.sim.rest_emulator.RobotBackend` that integrates its commands.

    ``room_half_m`` is half the side of the square room centred on the start pose;
    ``layout`` gives rb for the angular acceleration limit; ``clock`` [s] is the time source
    (``time.monotonic``; tests may pass a fake one).
    """

    def __init__(
        self,
        *,
        room_half_m: float = 1.5,
        layout: DriveLayout = PRESETS["robotino3"],
        ir_radius_m: float = 0.2,
        max_speed: float = 0.8,
        max_omega: float = math.pi,
        max_accel: float = 0.4,
        cycle_s: float = 0.01,
        voltage: float = 24.0,
        clock: Callable[[], float] = time.monotonic,
        log_len: int = 100_000,
    ) -> None:
        if not (room_half_m > ir_radius_m > 0):
            raise ValueError("need room_half_m > ir_radius_m > 0")
        if not (max_speed > 0 and max_omega > 0 and max_accel > 0 and cycle_s > 0):
            raise ValueError("limits and cycle_s must be > 0")
        self.room_half_m = room_half_m
        self.layout = layout
        self.ir_radius_m = ir_radius_m
        self.max_speed = max_speed
        self.max_omega = max_omega
        self.max_accel = max_accel
        self.max_alpha = max_accel / layout.rb
        self.cycle_s = cycle_s
        self.voltage = voltage
        self._clock = clock
        self._lock = threading.Lock()
        self._t0 = self._t = clock()
        self._pose = [0.0, 0.0, 0.0]
        self._vel = [0.0, 0.0, 0.0]
        self._target = (0.0, 0.0, 0.0)
        self._log: collections.deque[tuple[float, float, float, float]] = collections.deque(
            maxlen=log_len
        )

    # ------------------------------------------------------------------ dynamics
    def _clamp(self, vx: float, vy: float, omega: float) -> tuple[float, float, float]:
        s = math.hypot(vx, vy)
        k = self.max_speed / s if s > self.max_speed else 1.0
        return vx * k, vy * k, max(-self.max_omega, min(self.max_omega, omega))

    def _advance(self) -> float:
        """Integrate up to now (caller holds the lock); returns now."""
        now = self._clock()
        x, y, phi = self._pose
        vx, vy, om = self._vel
        tx, ty, tom = self._target
        remaining = now - self._t
        while remaining > 1e-12:
            if (vx, vy, om) == (0.0, 0.0, 0.0) == (tx, ty, tom):
                break
            h = min(remaining, STEP_S)
            ex, ey = tx - vx, ty - vy
            e = math.hypot(ex, ey)
            lim = self.max_accel * h
            if e > lim:
                ex, ey = ex * lim / e, ey * lim / e
            nvx, nvy = vx + ex, vy + ey
            nom = om + max(-self.max_alpha * h, min(self.max_alpha * h, tom - om))
            # trapezoidal velocity over the step, mid-step heading
            avx, avy, aom = (vx + nvx) / 2, (vy + nvy) / 2, (om + nom) / 2
            pm = phi + aom * h / 2
            c, s = math.cos(pm), math.sin(pm)
            x += (avx * c - avy * s) * h
            y += (avx * s + avy * c) * h
            phi += aom * h
            vx, vy, om = nvx, nvy, nom
            remaining -= h
        self._pose = [x, y, wrap_angle(phi)]
        self._vel = [vx, vy, om]
        self._t = now
        return now

    # ------------------------------------------------------------------ RobotBackend
    def set_velocity(self, vx: float, vy: float, omega: float) -> None:
        """Target velocity vx, vy [m/s], omega [rad/s] (robot frame), clamped to the limits."""
        with self._lock:
            now = self._advance()
            self._target = self._clamp(float(vx), float(vy), float(omega))
            self._log.append((now, float(vx), float(vy), float(omega)))

    def odometry(self) -> tuple[float, float, float, float, float, float, int]:
        """(x, y, phi, vx, vy, omega, seq): m, rad (odometry frame); m/s, rad/s (robot frame)."""
        with self._lock:
            now = self._advance()
            x, y, phi = self._pose
            vx, vy, om = self._vel
            return x, y, phi, vx, vy, om, int((now - self._t0) / self.cycle_s)

    def distances(self) -> tuple[float, ...]:
        """The nine IR distances [m] to the room's walls, clamped to 0.04..0.30 m."""
        with self._lock:
            self._advance()
            x, y, phi = self._pose
        a = phi + IR_HEADINGS
        sx, sy = x + self.ir_radius_m * np.cos(a), y + self.ir_radius_m * np.sin(a)
        h = self.room_half_m
        inside = (np.abs(sx) <= h) & (np.abs(sy) <= h)
        d = np.where(inside, ray_to_square(sx, sy, a, h), 0.0)  # a sensor in the wall: minimum
        return tuple(float(v) for v in np.clip(d, IR_MIN_M, IR_MAX_M))

    def bumper(self) -> bool:
        """Never pressed: the kinematic robot has no collision model."""
        return False

    def power(self) -> dict[str, Any]:
        """A full battery: ``voltage`` [V], ``current`` [A], ``batteryLow``."""
        return {"voltage": self.voltage, "current": 1.0, "batteryLow": False}

    def scan0(self) -> dict[str, Any]:
        """A horizontal URG-04LX scan from the robot's centre (0 = beyond range)."""
        with self._lock:
            now = self._advance()
            x, y, phi = self._pose
        steps = np.arange(LASER_FIRST, LASER_LAST + 1)
        beam = (steps - LASER_FRONT) * LASER_STEP
        r = ray_to_square(x, y, phi + beam, self.room_half_m)
        r = np.where((r >= LASER_RANGE_MIN_M) & (r <= LASER_RANGE_MAX_M), r, 0.0)
        return {
            "seq": int((now - self._t0) / LASER_SCAN_TIME_S),
            "stamp": now,
            "angle_min": float(beam[0]),
            "angle_max": float(beam[-1]),
            "angle_increment": LASER_STEP,
            "time_increment": LASER_SCAN_TIME_S / 1024.0,
            "scan_time": LASER_SCAN_TIME_S,
            "range_min": LASER_RANGE_MIN_M,
            "range_max": LASER_RANGE_MAX_M,
            "ranges": r.tolist(),
            "intensities": [],
        }

    # ------------------------------------------------------------------ inspection
    def commands(self) -> list[tuple[float, float, float, float]]:
        """Every ``set_velocity`` call as (t [s, clock], vx, vy, omega), oldest first."""
        with self._lock:
            return list(self._log)

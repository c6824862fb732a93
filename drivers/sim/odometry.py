"""Wheel odometry of a simulated Robotino: what its controller integrates from the encoders.

Error sources (each seeded; all off with ``noise_free``):

1. **Radius mismatch** (systematic): wheel i's true radius is rw (1 + e_i), but the
   controller converts encoder angles with the nominal rw. For a straight drive forward
   the front wheels 1 and 3 turn at rim speeds -+(sqrt3/2) vx; with e_1 != e_3 the
   controller sees a rotation omega_odo = (sqrt3/2) vx (e_1 - e_3) / (3 rb) that is not
   there, so a straight drive curves in the odometry (the thesis's curved map), and an
   on-the-spot turn is scaled by about 1 - mean(e). e = E_SYSTEMATIC + jitter with
   jitter ~ N(0, RADIUS_JITTER^2) per wheel (each seed a different robot of the same make).
2. **Slip** (random): the wheel's rim moves (1 + s_i) times the ground distance under it,
   s_i an Ornstein-Uhlenbeck process with s.d. SLIP_SD and correlation time SLIP_TAU_S.
3. **Body-velocity scale** (systematic, profile ``realistic`` only, see
   :mod:`drivers.sim.error_profile`): the wheels see v_odo = diag(1 + k_x, 1 + k_y,
   1 + k_theta) v_true before 1. and 2. act; absent (None) under profile ``seed``.
4. **Encoder quantization**: the motor encoders count EDGES_PER_REV edges per motor turn
   (Robotino 2: 2000), the motor turns ``gear`` times per wheel turn; the controller sees
   whole edges only.

Per control cycle of dt [s] the controller converts edge counts to wheel speeds
w_i = dN_i 2 pi / (EDGES_PER_REV gear dt), body speeds v = J w (nominal
:class:`drivers.omnidrive.DriveLayout`), and integrates at the mid-point heading
phi_m = phi + omega dt / 2: x += (vx cos phi_m - vy sin phi_m) dt,
y += (vx sin phi_m + vy cos phi_m) dt, phi += omega dt. It reports
(x, y, rot, vx, vy, omega, seq) like ``GET /data/odometry``, in the frame where it started.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import DriveLayout

EDGES_PER_REV = 2000
#: Systematic wheel radius errors (relative) of the simulated robot model.
E_SYSTEMATIC = np.array([0.0010, -0.0005, -0.0005])
#: Per-robot (per-seed) spread of the radius errors (relative s.d.).
RADIUS_JITTER = 0.0001
SLIP_SD = 0.0015
SLIP_TAU_S = 0.3
NOISE_BLOCK = 1000


class WheelOdometry:
    """The controller's dead reckoning for a robot with geometry ``layout`` (see module)."""

    def __init__(
        self,
        layout: DriveLayout,
        rng: np.random.Generator,
        noise_free: bool = False,
        body_scale: tuple[float, float, float] | None = None,
    ):
        self.layout = layout
        self.body_scale = body_scale
        self.rng = rng
        self.noise_free = noise_free
        if noise_free:
            self.radius_error = np.zeros(3)
        else:
            self.radius_error = E_SYSTEMATIC + rng.standard_normal(3) * RADIUS_JITTER
        self.slip = [0.0, 0.0, 0.0]
        self._edge_pos = [0.0, 0.0, 0.0]  # continuous motor angle [edges]
        self._edges = [0, 0, 0]  # counted edges
        self.x = self.y = self.phi = 0.0
        self.v = (0.0, 0.0, 0.0)
        self.seq = 0
        self._edges_per_rad = EDGES_PER_REV * layout.gear / (2.0 * math.pi)
        # Plain-float copies of the matrices: one cycle works on three numbers.
        self._rim = layout.rim_matrix.tolist()
        self._body = layout.body_matrix.tolist()
        self._scale = [1.0 / (layout.rw * (1.0 + e)) for e in self.radius_error]
        self._noise: list[list[float]] = []  # slip noise, drawn NOISE_BLOCK cycles at a time
        self._noise_i = 0

    def update(self, v_true: tuple[float, float, float], dt: float) -> None:
        """Advance one control cycle: the body moved at ``v_true`` (vx, vy, omega) for dt."""
        vx, vy, om = (float(c) for c in v_true)
        if self.body_scale is not None:
            vx, vy, om = vx * self.body_scale[0], vy * self.body_scale[1], om * self.body_scale[2]
        if self.noise_free:
            wheel_rad = [
                (r[0] * vx + r[1] * vy + r[2] * om) * dt * k
                for r, k in zip(self._rim, self._scale, strict=True)
            ]
            w_meas = [w / dt for w in wheel_rad]
        else:
            a = math.exp(-dt / SLIP_TAU_S)
            kick = math.sqrt(1.0 - a * a) * SLIP_SD
            if self._noise_i >= len(self._noise):
                self._noise = self.rng.standard_normal((NOISE_BLOCK, 3)).tolist()
                self._noise_i = 0
            noise = self._noise[self._noise_i]
            self._noise_i += 1
            self.slip = [a * sl + kick * n for sl, n in zip(self.slip, noise, strict=True)]
            w_meas = []
            for i in range(3):
                r = self._rim[i]
                rim = r[0] * vx + r[1] * vy + r[2] * om  # ground speed under wheel i [m/s]
                self._edge_pos[i] += (
                    rim * (1.0 + self.slip[i]) * dt * self._scale[i] * (self._edges_per_rad)
                )
                edges = math.floor(self._edge_pos[i])
                w_meas.append((edges - self._edges[i]) / self._edges_per_rad / dt)
                self._edges[i] = edges
        j = self._body
        v = tuple(j[i][0] * w_meas[0] + j[i][1] * w_meas[1] + j[i][2] * w_meas[2] for i in range(3))
        phi_m = self.phi + v[2] * dt / 2.0
        c, s = math.cos(phi_m), math.sin(phi_m)
        self.x += (v[0] * c - v[1] * s) * dt
        self.y += (v[0] * s + v[1] * c) * dt
        phi = self.phi + v[2] * dt
        self.phi = wrap_angle(phi)
        self.v = v
        self.seq += 1

    def reading(self) -> tuple[float, float, float, float, float, float, int]:
        """(x, y, rot, vx, vy, omega, seq) as ``GET /data/odometry`` reports it."""
        return (
            self.x,
            self.y,
            self.phi,
            self.v[0],
            self.v[1],
            self.v[2],
            self.seq,
        )

"""Wheel odometry of a simulated Robotino: what its controller integrates from the encoders.

Error sources (each seeded; all off with ``noise_free``):

1. **Radius mismatch** (systematic): wheel i's true radius is rw (1 + e_i), but the
   controller converts encoder angles with the nominal rw. For a straight drive forward
   the front wheels 1 and 3 turn at rim speeds -+(sqrt3/2) vx; with e_1 != e_3 the
   controller sees a rotation omega_odo = (sqrt3/2) vx (e_1 - e_3) / (3 rb) that is not
   there, so a straight drive curves in the odometry (the seed's curved map), and an
   on-the-spot turn is scaled by about 1 - mean(e). e = E_SYSTEMATIC + jitter with
   jitter ~ N(0, RADIUS_JITTER^2) per wheel (each seed a different robot of the same make).
2. **Slip** (random): the wheel's rim moves (1 + s_i) times the ground distance under it,
   s_i an Ornstein-Uhlenbeck process with s.d. SLIP_SD and correlation time SLIP_TAU_S.
3. **Encoder quantization**: the motor encoders count EDGES_PER_REV edges per motor turn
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

from drivers.omnidrive import DriveLayout

EDGES_PER_REV = 2000
#: Systematic wheel radius errors (relative) of the simulated robot model.
E_SYSTEMATIC = np.array([0.0010, -0.0005, -0.0005])
#: Per-robot (per-seed) spread of the radius errors (relative s.d.).
RADIUS_JITTER = 0.0001
SLIP_SD = 0.0015
SLIP_TAU_S = 0.3


class WheelOdometry:
    """The controller's dead reckoning for a robot with geometry ``layout`` (see module)."""

    def __init__(self, layout: DriveLayout, rng: np.random.Generator, noise_free: bool = False):
        self.layout = layout
        self.rng = rng
        self.noise_free = noise_free
        if noise_free:
            self.radius_error = np.zeros(3)
        else:
            self.radius_error = E_SYSTEMATIC + rng.standard_normal(3) * RADIUS_JITTER
        self.slip = np.zeros(3)
        self._edge_pos = np.zeros(3)  # continuous motor angle in edges
        self._edges = np.zeros(3, dtype=np.int64)  # counted edges
        self.x = self.y = self.phi = 0.0
        self.v = np.zeros(3)
        self.seq = 0
        self._edges_per_rad = EDGES_PER_REV * layout.gear / (2.0 * math.pi)

    def update(self, v_true: np.ndarray, dt: float) -> None:
        """Advance one control cycle: the body moved at ``v_true`` (vx, vy, omega) for dt."""
        rim = self.layout.rim_matrix @ np.asarray(v_true, dtype=float)  # ground speed [m/s]
        if not self.noise_free:
            a = math.exp(-dt / SLIP_TAU_S)
            self.slip = a * self.slip + math.sqrt(1 - a * a) * SLIP_SD * self.rng.standard_normal(3)
        wheel_rad = rim * (1.0 + self.slip) * dt / (self.layout.rw * (1.0 + self.radius_error))
        if self.noise_free:
            w_meas = wheel_rad / dt
        else:
            self._edge_pos += wheel_rad * self._edges_per_rad
            edges = np.floor(self._edge_pos).astype(np.int64)
            w_meas = (edges - self._edges) / self._edges_per_rad / dt
            self._edges = edges
        v = self.layout.wheels_to_body(w_meas)
        phi_m = self.phi + v[2] * dt / 2.0
        c, s = math.cos(phi_m), math.sin(phi_m)
        self.x += (v[0] * c - v[1] * s) * dt
        self.y += (v[0] * s + v[1] * c) * dt
        self.phi = math.atan2(math.sin(self.phi + v[2] * dt), math.cos(self.phi + v[2] * dt))
        self.v = v
        self.seq += 1

    def reading(self) -> tuple[float, float, float, float, float, float, int]:
        """(x, y, rot, vx, vy, omega, seq) as ``GET /data/odometry`` reports it."""
        return (
            self.x,
            self.y,
            self.phi,
            float(self.v[0]),
            float(self.v[1]),
            float(self.v[2]),
            self.seq,
        )

"""Error profiles of the simulated Robotino: which errors a simulated robot has, per seed.

``seed`` is the calibration of the original system and nothing more: wheel radius errors of
about 0.1 % (:mod:`drivers.sim.odometry`), wheel slip, encoder quantization, laser range
noise (:mod:`drivers.sim.laser`), IR noise and the fitted NorthStar 2 model. Its numbers are
what they were before profiles existed, bit for bit for the same seed: the realistic
sources below are drawn from a random stream of their own and are absent under ``seed``.

``realistic`` = everything ``seed`` has, plus, drawn once per robot (per seed) from the
fifth child of ``numpy.random.SeedSequence(seed)`` (uniform draws, signs +-1 with equal
probability):

1. **Forward-distance scale** ``k_x``: |k_x| in [1, 3] %. The odometry reports (1 + k_x)
   times the true forward (robot x) distance: roller slip, wear and floor make a real
   omni-wheel base misjudge distance by percent.
2. **Lateral-distance scale** ``k_y``: |k_y| in [1, 3] %, the same for sideways (robot y)
   motion (the rollers carry more of it).
3. **Rotation scale** ``k_theta``: |k_theta| in [2, 5] %: the odometry reports
   (1 + k_theta) times the true rotation (effective wheel base differs from the nominal rb).
   The three scales act on the body velocity the wheels see, before the wheel model:
   v_odo = diag(1 + k_x, 1 + k_y, 1 + k_theta) v, so quantization and slip still apply.
4. **Lateral slip while turning** (unseen by the odometry, it moves the true pose only):
   while driving and turning the body skids outward at vy_slip = -c_turn vx omega
   (c_turn in [0.02, 0.06] s; 0.4 m/s at 0.3 rad/s: 2.4-7.2 mm/s), and turning on the spot
   moves the centre by c_spin in [0, 1] cm per radian turned along a per-robot direction
   (uniform angle) fixed in the robot frame: the robot turns about a point c_spin off its
   centre, so its centre moves along a chord of 2 c_spin |sin(turn / 2)|. The point lies on
   the same side of the travel whichever way the robot turns (vx, vy += c_spin |omega|
   along that direction), so a turn and its reverse do not undo each other: 25 deg there
   and back moves the centre by twice the chord (what rules out turning back square to a
   wall between the calibration's oblique legs, :mod:`server.core.calibration`).
5. **Laser mount misalignment**: the true mount is T_delta T_nominal with T_delta a rotation
   Rz(d_yaw) Ry(d_pitch) Rx(d_roll) about the robot's axes, each angle in [-2, 2] deg, and a
   translation of [-1, 1] cm per axis. The pipeline still projects with the nominal mount.
6. **Floor unevenness**: the floor height under the robot is
   h(p) = sum_k A_k sin(2 pi (u_k . p) / lambda_k + phi_k), k = 1..3, p the floor-plan
   position, u_k a uniform direction, lambda_k in [2, 6] m, phi_k uniform; the amplitudes
   are A_k = w_k tan(tilt_max) lambda_k / (2 pi) with weights w_k summing to 1 and
   tilt_max in [0.25, 0.5] deg, so |grad h| <= tan(tilt_max): the robot tilts by at most
   0.5 deg, changing over a few metres, and rises and falls by at most a few millimetres.
   The robot stands on the floor's tangent plane: pitch = -atan(grad h . forward),
   roll = atan(grad h . left), height h; the laser's beams are cast with that attitude.
   The ray caster's floor stays the plane z = floor_z (the millimetres of height are not
   modelled in the floor surface itself).

tests/test_error_profile.py checks over many seeds that every drawn quantity falls in its
documented range and that the measured odometry scale equals 1 + k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PROFILES = ("seed", "realistic")
#: Index of the profile's child in ``SeedSequence(seed).spawn``: after the four sensor streams.
PROFILE_STREAM = 4

FORWARD_SCALE_RANGE = (0.01, 0.03)
LATERAL_SCALE_RANGE = (0.01, 0.03)
ROTATION_SCALE_RANGE = (0.02, 0.05)
TURN_SLIP_RANGE_S = (0.02, 0.06)
SPIN_DRIFT_RANGE_M_PER_RAD = (0.0, 0.01)
MOUNT_ANGLE_MAX_DEG = 2.0
MOUNT_OFFSET_MAX_M = 0.01
FLOOR_TILT_RANGE_DEG = (0.25, 0.5)
FLOOR_WAVELENGTH_RANGE_M = (2.0, 6.0)
FLOOR_COMPONENTS = 3


class ProfileError(ValueError):
    """An unknown error profile was asked for."""


@dataclass(frozen=True)
class FloorUnevenness:
    """A floor height field h(p) = sum_k A_k sin(k_k . p + phi_k) (see the module docstring).

    ``wavevectors`` K pairs [rad/m] = 2 pi u_k / lambda_k, ``amplitudes`` K values [m],
    ``phases`` K values [rad] (tuples, so that two floors compare by value).
    """

    wavevectors: tuple[tuple[float, float], ...]
    amplitudes: tuple[float, ...]
    phases: tuple[float, ...]

    def height_and_gradient(
        self, x: np.ndarray, y: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h [m], dh/dx, dh/dy) at floor-plan points (x, y) [m] (arrays broadcast)."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        h = np.zeros(np.broadcast(x, y).shape)
        gx, gy = np.zeros_like(h), np.zeros_like(h)
        for (kx, ky), a, ph in zip(self.wavevectors, self.amplitudes, self.phases, strict=True):
            arg = kx * x + ky * y + ph
            h += a * np.sin(arg)
            c = a * np.cos(arg)
            gx += c * kx
            gy += c * ky
        return h, gx, gy

    def attitude(
        self, x: np.ndarray, y: np.ndarray, theta: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(roll, pitch [rad], height [m]) of a robot at (x, y) heading theta on this floor.

        R(world <- robot) = Rz(theta) Ry(pitch) Rx(roll): pitch = -atan(g . f) (nose up is a
        negative rotation about +y), roll = atan(g . l), g = grad h, f = (cos, sin) theta,
        l = (-sin, cos) theta.
        """
        h, gx, gy = self.height_and_gradient(x, y)
        c, s = np.cos(theta), np.sin(theta)
        pitch = -np.arctan(gx * c + gy * s)
        roll = np.arctan(-gx * s + gy * c)
        return roll, pitch, h

    @property
    def max_tilt_rad(self) -> float:
        """The bound on the tilt: atan(sum_k A_k |k_k|)."""
        k = np.linalg.norm(np.asarray(self.wavevectors), axis=1)
        return math.atan(float(np.sum(np.asarray(self.amplitudes) * k)))


@dataclass(frozen=True)
class ErrorProfile:
    """The realistic error sources of one simulated robot (all zero/None under ``seed``).

    Scales are relative (0.02 = 2 %); ``turn_slip_s`` [s]; ``spin_drift_m_per_rad`` [m/rad]
    along ``spin_drift_dir`` [rad] in the robot frame; ``mount_rpy`` [rad] and
    ``mount_offset`` [m] of T_delta; ``floor`` the unevenness (None: flat).
    """

    name: str = "seed"
    forward_scale: float = 0.0
    lateral_scale: float = 0.0
    rotation_scale: float = 0.0
    turn_slip_s: float = 0.0
    spin_drift_m_per_rad: float = 0.0
    spin_drift_dir: float = 0.0
    mount_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor: FloorUnevenness | None = None

    @property
    def odometry_scale(self) -> tuple[float, float, float] | None:
        """(1 + k_x, 1 + k_y, 1 + k_theta), or None when the odometry is unscaled."""
        if self.name == "seed":
            return None
        return (1.0 + self.forward_scale, 1.0 + self.lateral_scale, 1.0 + self.rotation_scale)

    @property
    def slips(self) -> bool:
        """Whether the true motion carries slip the odometry does not see."""
        return self.turn_slip_s != 0.0 or self.spin_drift_m_per_rad != 0.0

    def mount_delta(self) -> np.ndarray:
        """T_delta (4x4): the misalignment applied in the robot frame to the nominal mount."""
        r, p, y = self.mount_rpy
        cr, sr = math.cos(r), math.sin(r)
        cp, sp = math.cos(p), math.sin(p)
        cy, sy = math.cos(y), math.sin(y)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        m = np.eye(4)
        m[:3, :3] = rz @ ry @ rx
        m[:3, 3] = self.mount_offset
        return m

    def true_mount(self, nominal: np.ndarray) -> np.ndarray:
        """The mount the simulated laser really has: T_delta @ nominal (the same under seed)."""
        if self.name == "seed":
            return nominal
        return self.mount_delta() @ np.asarray(nominal, dtype=float)

    def slip_velocity(self, vx: float, omega: float) -> tuple[float, float]:
        """Extra true body velocity (vx, vy) [m/s] the wheels do not measure."""
        vy = -self.turn_slip_s * vx * omega
        spin = self.spin_drift_m_per_rad * abs(omega)
        return spin * math.cos(self.spin_drift_dir), vy + spin * math.sin(self.spin_drift_dir)

    def describe(self) -> dict:
        """The drawn values in readable units (percent, degrees, millimetres)."""
        return {
            "profile": self.name,
            "forward_scale_pct": round(100 * self.forward_scale, 3),
            "lateral_scale_pct": round(100 * self.lateral_scale, 3),
            "rotation_scale_pct": round(100 * self.rotation_scale, 3),
            "turn_slip_s": round(self.turn_slip_s, 4),
            "spin_drift_mm_per_rad": round(1000 * self.spin_drift_m_per_rad, 2),
            "mount_rpy_deg": [round(math.degrees(a), 3) for a in self.mount_rpy],
            "mount_offset_mm": [round(1000 * v, 2) for v in self.mount_offset],
            "floor_tilt_max_deg": (
                round(math.degrees(self.floor.max_tilt_rad), 3) if self.floor else 0.0
            ),
        }


def _signed(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi) * rng.choice((-1.0, 1.0)))


def draw_floor(rng: np.random.Generator) -> FloorUnevenness:
    """A random floor (module docstring, source 6)."""
    k = FLOOR_COMPONENTS
    tilt = math.tan(math.radians(rng.uniform(*FLOOR_TILT_RANGE_DEG)))
    lam = rng.uniform(*FLOOR_WAVELENGTH_RANGE_M, size=k)
    ang = rng.uniform(0.0, 2.0 * math.pi, size=k)
    w = rng.dirichlet(np.ones(k))
    wavevectors = np.column_stack([np.cos(ang), np.sin(ang)]) * (2.0 * math.pi / lam)[:, None]
    return FloorUnevenness(
        wavevectors=tuple((float(a), float(b)) for a, b in wavevectors),
        amplitudes=tuple(float(a) for a in w * tilt * lam / (2.0 * math.pi)),
        phases=tuple(float(a) for a in rng.uniform(0.0, 2.0 * math.pi, size=k)),
    )


def draw_profile(name: str, seed: int) -> ErrorProfile:
    """The error profile ``name`` (``seed`` or ``realistic``) of the robot with ``seed``."""
    if name not in PROFILES:
        raise ProfileError(f"unknown error profile {name!r}; choose one of {PROFILES}")
    if name == "seed":
        return ErrorProfile()
    stream = np.random.SeedSequence(seed).spawn(PROFILE_STREAM + 1)[PROFILE_STREAM]
    rng = np.random.default_rng(stream)
    amax = math.radians(MOUNT_ANGLE_MAX_DEG)
    return ErrorProfile(
        name=name,
        forward_scale=_signed(rng, *FORWARD_SCALE_RANGE),
        lateral_scale=_signed(rng, *LATERAL_SCALE_RANGE),
        rotation_scale=_signed(rng, *ROTATION_SCALE_RANGE),
        turn_slip_s=float(rng.uniform(*TURN_SLIP_RANGE_S)),
        spin_drift_m_per_rad=float(rng.uniform(*SPIN_DRIFT_RANGE_M_PER_RAD)),
        spin_drift_dir=float(rng.uniform(-math.pi, math.pi)),
        mount_rpy=tuple(float(a) for a in rng.uniform(-amax, amax, size=3)),  # type: ignore[arg-type]
        mount_offset=tuple(  # type: ignore[arg-type]
            float(v) for v in rng.uniform(-MOUNT_OFFSET_MAX_M, MOUNT_OFFSET_MAX_M, size=3)
        ),
        floor=draw_floor(rng),
    )

"""The Hokuyo URG-04LX as the simulator sees it: beam geometry, per-beam timing, noise, codes.

Device facts (docs/reference/hokuyo-scip2.md): 1024 steps per turn (0.3515625 deg), steps
44..725 measured (682 beams, front = step 384), one turn per 100 ms, ranges 20..5600 mm,
values 0..19 are error codes.

Beam geometry: step s has angle a_s = (s - 384) 2 pi / 1024 counter-clockwise from the
laser's x axis, direction d_L = (cos a_s, sin a_s, 0) in the laser frame. The mount
``T_RL`` (4x4, robot <- laser) places it on the robot; the default push-broom mount has the
laser x axis up and y to the left, so a scan is a vertical cross-section of the corridor.

Timing: a scan returned at time t_end covers the turn [t_end - 0.1, t_end]; step s is
measured at t_end - 0.1 + s * 0.1 / 1024, so the first beam (step 44) is at
t_end - 0.1 + 44 dt_beam and every beam is cast from the robot pose at its own time.

Attitude: on a flat floor the robot frame is the world frame rotated by theta about z.
With a :class:`drivers.sim.error_profile.FloorUnevenness` the robot at each beam time
stands tilted, R(world <- robot) = Rz(theta) Ry(pitch) Rx(roll), raised by the floor
height h: beam origin p + (0, 0, h) + R o_R, direction R d_R.

Noise (the datasheet's accuracy taken as a 2-sigma band): Gaussian with
sigma = 5 mm for true ranges up to 1 m and sigma = 0.5 % of the range beyond, rounded to
whole millimetres like the device. Error codes: CODE_NO_ECHO (0) when nothing is hit or a
reading falls under 20 mm, CODE_TOO_FAR (1) when the surface is beyond 5.6 m.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.sim.error_profile import FloorUnevenness
from drivers.sim.world import World

STEP_FIRST, STEP_LAST, STEP_FRONT, STEPS_PER_TURN = 44, 725, 384, 1024
STEPS = np.arange(STEP_FIRST, STEP_LAST + 1)
ANGLES = (STEPS - STEP_FRONT) * (2.0 * math.pi / STEPS_PER_TURN)
SCAN_TIME = 0.1  # [s] one turn
TIME_INCREMENT = SCAN_TIME / STEPS_PER_TURN  # [s] between consecutive steps
DMAX_M = 5.600  # [m] the URG-04LX's longest range (PP: DMAX 5600 mm)
CODE_NO_ECHO, CODE_TOO_FAR = 0, 1

#: Laser-frame beam directions (682, 3).
BEAM_DIRS = np.column_stack([np.cos(ANGLES), np.sin(ANGLES), np.zeros_like(ANGLES)])


def push_broom_mount(height_m: float = 0.40) -> np.ndarray:
    """The default push-broom mount (robot <- laser, 4x4): laser x = robot up, y = robot left.

    That is pitch = -pi/2 about the robot's y axis; the laser sits ``height_m`` above the
    robot origin. It equals ``server.core.params.LaserMount()``'s default (tested), so a
    simulated robot without a configured mount agrees with the default projection.
    """
    m = np.eye(4)
    m[:3, :3] = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
    m[2, 3] = height_m
    return m


def range_sigma(true_range_m: np.ndarray) -> np.ndarray:
    """Range noise s.d. [m]: 5 mm up to 1 m, 0.5 % of the range beyond."""
    r = np.asarray(true_range_m, dtype=float)
    return np.where(r <= 1.0, 0.005, 0.005 * r)


@dataclass(frozen=True)
class ScanSample:
    """One simulated scan with its truth.

    ``ranges_mm`` (682,) int: what the device reports (codes < 20); ``t_first`` [s]: time of
    step 44; ``beam_times`` (682,) [s]; ``true_range_m`` (682,) distance to the surface hit
    (inf for none); ``hit_points`` (682, 3) true world points (NaN for none); ``solid``
    (682,) index of the solid hit (World.raycast codes); ``origins`` (682, 3) the laser
    centre in the world at each beam time.
    """

    t_first: float
    ranges_mm: np.ndarray
    beam_times: np.ndarray
    true_range_m: np.ndarray
    hit_points: np.ndarray
    solid: np.ndarray
    origins: np.ndarray

    @property
    def ranges_m(self) -> np.ndarray:
        """Ranges [m] with NaN where the device reported an error code."""
        r = self.ranges_mm.astype(float) / 1000.0
        r[self.ranges_mm < 20] = np.nan
        return r


class UrgLaser:
    """Simulated URG-04LX on mount ``mount`` (4x4 robot <- laser); ``rng`` draws its noise."""

    def __init__(self, mount: np.ndarray, rng: np.random.Generator, noise_free: bool = False):
        mount = np.asarray(mount, dtype=float)
        if mount.shape != (4, 4):
            raise ValueError(f"laser mount must be a 4x4 matrix, got shape {mount.shape}")
        self.mount = mount
        self.rng = rng
        self.noise_free = noise_free
        # Beam directions and the laser centre in the robot frame.
        self._dirs_robot = BEAM_DIRS @ mount[:3, :3].T
        self._origin_robot = mount[:3, 3]

    def scan(
        self,
        world: World,
        t_end: float,
        pose_at: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]],
        floor: FloorUnevenness | None = None,
    ) -> ScanSample:
        """The scan whose turn ended at ``t_end``; ``pose_at(times)`` gives true x, y, theta;
        ``floor`` tilts the robot (None: flat floor)."""
        times = t_end - SCAN_TIME + STEPS * TIME_INCREMENT
        x, y, th = pose_at(times)
        if floor is not None:
            origins, dirs = self._tilted_rays(x, y, th, floor)
            return self._measure(world, times, origins, dirs)
        c, s = np.cos(th), np.sin(th)
        ox, oy, oz = self._origin_robot
        origins = np.empty((len(times), 3))
        origins[:, 0] = x + c * ox - s * oy
        origins[:, 1] = y + s * ox + c * oy
        origins[:, 2] = oz
        d = self._dirs_robot
        dirs = np.empty_like(d)
        dirs[:, 0] = c * d[:, 0] - s * d[:, 1]
        dirs[:, 1] = s * d[:, 0] + c * d[:, 1]
        dirs[:, 2] = d[:, 2]
        return self._measure(world, times, origins, dirs)

    def _tilted_rays(
        self, x: np.ndarray, y: np.ndarray, th: np.ndarray, floor: FloorUnevenness
    ) -> tuple[np.ndarray, np.ndarray]:
        """World-frame beam origins and directions of a robot tilted by the floor."""
        roll, pitch, h = floor.attitude(x, y, th)

        def to_world(v: np.ndarray) -> np.ndarray:
            cr, sr = np.cos(roll), np.sin(roll)
            cp, sp = np.cos(pitch), np.sin(pitch)
            c, s = np.cos(th), np.sin(th)
            a0 = v[..., 0]
            a1 = cr * v[..., 1] - sr * v[..., 2]  # Rx(roll)
            a2 = sr * v[..., 1] + cr * v[..., 2]
            b0 = cp * a0 + sp * a2  # Ry(pitch)
            b2 = -sp * a0 + cp * a2
            return np.column_stack([c * b0 - s * a1, s * b0 + c * a1, b2])  # Rz(theta)

        origins = to_world(np.broadcast_to(self._origin_robot, (len(x), 3)))
        origins[:, 0] += x
        origins[:, 1] += y
        origins[:, 2] += h
        return origins, to_world(self._dirs_robot)

    def _measure(
        self, world: World, times: np.ndarray, origins: np.ndarray, dirs: np.ndarray
    ) -> ScanSample:
        """Cast the beams, add the range noise and code the ranges like the device."""
        true_r, solid = world.raycast(origins, dirs, max_range=DMAX_M + 0.5)
        hit = np.isfinite(true_r)
        points = np.full((len(true_r), 3), np.nan)
        points[hit] = origins[hit] + true_r[hit, None] * dirs[hit]
        measured = true_r.copy()
        if not self.noise_free:
            measured[hit] += self.rng.standard_normal(int(hit.sum())) * range_sigma(true_r[hit])
        mm = np.full(len(true_r), CODE_NO_ECHO, dtype=np.int64)
        mm[hit] = np.rint(measured[hit] * 1000.0).astype(np.int64)
        mm[hit & (mm < 20)] = CODE_NO_ECHO
        mm[hit & ((true_r > DMAX_M) | (mm > DMAX_M * 1000))] = CODE_TOO_FAR
        return ScanSample(
            t_first=float(times[0]),
            ranges_mm=mm,
            beam_times=times,
            true_range_m=true_r,
            hit_points=points,
            solid=solid,
            origins=origins,
        )

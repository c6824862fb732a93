"""A simulated Robotino served over its real protocols, in real time (``sim-robot``).

One :class:`~drivers.sim.robot.SimRobot` in a world, advanced by a physics thread at
``PHYSICS_HZ`` against the wall clock, behind the three protocol emulators:

- the Robotino REST API on ``http://127.0.0.1:<port>`` (its 200 ms watchdog stops the
  robot when commands stop), also serving the laser as ``/data/scan0``;
- a SCIP 2.0 URG-04LX on a pseudo-terminal, scanning the world every 100 ms;
- a NorthStar 2 on a pseudo-terminal (when the world has projector rooms).

The real drivers connect to these exactly as to the devices. One lock serialises every
call into the simulated robot (it is not thread-safe by itself).
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import Any

import numpy as np

from drivers.sim.northstar_emulator import NorthStarEmulator
from drivers.sim.northstar_model import NorthStarMeasurement
from drivers.sim.rest_emulator import RestEmulator
from drivers.sim.robot import SimRobot
from drivers.sim.scip_emulator import ScipEmulator
from drivers.sim.world import load_world

PHYSICS_HZ = 100.0
#: URG-04LX scan geometry as /data/scan0 reports it (steps 44..725, 1024 per turn).
_STEP_RAD = 2.0 * math.pi / 1024
_FIRST, _LAST, _FRONT = 44, 725, 384


class _LockedRobot:
    """The RobotBackend the REST emulator needs, each call under the rig's lock."""

    def __init__(self, rig: SimRig) -> None:
        self._rig = rig

    def set_velocity(self, vx: float, vy: float, omega: float) -> None:
        with self._rig.lock:
            self._rig.robot.set_velocity(vx, vy, omega)

    def odometry(self) -> tuple[float, float, float, float, float, float, int]:
        with self._rig.lock:
            return self._rig.robot.odometry()

    def distances(self) -> tuple[float, ...]:
        with self._rig.lock:
            return tuple(self._rig.robot.distances())

    def bumper(self) -> bool:
        with self._rig.lock:
            return self._rig.robot.bumper()

    def power(self) -> dict[str, Any]:
        with self._rig.lock:
            return self._rig.robot.power()

    def scan0(self) -> dict[str, Any] | None:
        with self._rig.lock:
            sample = self._rig.robot.scan()
        ranges = sample.ranges_m
        self._rig.scan_seq += 1
        n = ranges.size
        return {
            "seq": self._rig.scan_seq,
            "stamp": sample.t_first,
            "angle_min": (_FIRST - _FRONT) * _STEP_RAD,
            "angle_max": (_LAST - _FRONT) * _STEP_RAD,
            "angle_increment": _STEP_RAD,
            "time_increment": 0.1 / 1024,
            "scan_time": 0.1,
            "range_min": 0.02,
            "range_max": 5.6,
            "ranges": np.nan_to_num(ranges, nan=0.0).round(4).tolist(),
            "intensities": [0.0] * n,
        }


class SimRig:
    """The simulated robot and its three emulators; ``start()`` and ``close()`` it."""

    def __init__(
        self,
        world: str = "fiee_corridor",
        seed: int = 1,
        mount: np.ndarray | None = None,
        laser_link: str | os.PathLike[str] | None = None,
        profile: str = "seed",
    ):
        """``laser_link``: a symlink path kept pointing at the laser's pseudo-terminal, so a
        driver can reopen it after ``rig.laser.unplug()`` / ``replug()``; ``profile`` the
        robot's error profile (:mod:`drivers.sim.error_profile`)."""
        self.world = load_world(world)
        self.robot = SimRobot(self.world, seed=seed, mount=mount, profile=profile)
        self.lock = threading.Lock()
        self.scan_seq = 0
        self.rest = RestEmulator(_LockedRobot(self))
        self.laser = ScipEmulator(scan_source=self._scan, link_path=laser_link)
        self.northstar = (
            NorthStarEmulator(measure=self._northstar) if self.robot.northstar_model else None
        )
        self._stop = threading.Event()
        self._physics = threading.Thread(target=self._run_physics, name="physics", daemon=True)

    def start(self) -> SimRig:
        """Start the physics thread and the REST server."""
        self.rest.start()
        self._physics.start()
        return self

    def info(self) -> dict[str, str | None]:
        """Where the emulated devices are: the REST URL and the two device paths."""
        return {
            "url": self.rest.url,
            "laser": str(self.laser.device_path),
            "northstar": str(self.northstar.device_path) if self.northstar else None,
            "world": self.world.name,
        }

    def true_pose(self) -> tuple[float, float, float]:
        """The robot's true pose (x, y, theta) in the world frame."""
        with self.lock:
            return self.robot.true_pose()

    def stop_rest(self) -> None:
        """The robot's REST server dies (its port closes), as after a crash of the robot's
        daemon; its own controller stops the motors, as the real robot's does."""
        self.rest.close()
        with self.lock:
            self.robot.set_velocity(0.0, 0.0, 0.0)

    def start_rest(self) -> None:
        """The REST server back on the same port (a fresh emulator: empty command log)."""
        self.rest = RestEmulator(_LockedRobot(self), port=self.rest.port).start()

    def close(self) -> None:
        """Stop the physics and every emulator."""
        self._stop.set()
        if self._physics.is_alive():
            self._physics.join(timeout=2.0)
        self.rest.close()
        self.laser.close()
        if self.northstar is not None:
            self.northstar.close()

    def _run_physics(self) -> None:
        period = 1.0 / PHYSICS_HZ
        last = time.monotonic()
        next_tick = last + period
        while not self._stop.is_set():
            self._stop.wait(max(0.0, next_tick - time.monotonic()))
            now = time.monotonic()
            with self.lock:
                self.robot.step(min(now - last, 0.1))
            last = now
            next_tick = max(next_tick + period, now)

    def _scan(self) -> tuple[np.ndarray, int]:
        with self.lock:
            return self.robot.laser_scan()

    def _northstar(self) -> NorthStarMeasurement | None:
        with self.lock:
            return self.robot.northstar()

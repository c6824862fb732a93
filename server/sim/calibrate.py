"""The calibration routine on a simulated robot (``calibrate`` and ``evaluate --calibrate``).

:func:`calibrate_simulated` starts the simulated robot of ``world`` / ``seed`` /
``profile`` at the world's start pose, lets :class:`server.core.calibration.CalibrationRoutine`
drive it (the routine sees only the odometry and the laser, as on the real robot) and
returns the estimate beside the truth it should have found: the robot's drawn error
profile (:mod:`drivers.sim.error_profile`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.sim.error_profile import ErrorProfile, draw_profile
from drivers.sim.world import World, load_world
from server.core.calibration import Calibration, CalibrationError, CalibrationRoutine
from server.core.params import Params
from server.sim.simulation import LockstepSimulation

#: Simulated time the routine may take [s] (it needs about 150 s).
ROUTINE_LIMIT_S = 300.0


@dataclass(frozen=True)
class SimulatedCalibration:
    """The routine's estimate, the robot's true errors and the simulated time it took [s]."""

    calibration: Calibration
    truth: ErrorProfile
    duration_s: float

    def errors(self) -> dict:
        """Estimate minus truth: scales in percent points, mount angles in degrees."""
        c, p = self.calibration, self.truth

        return {
            "forward_scale_pct": round(100 * (c.forward_scale - 1 - p.forward_scale), 3),
            "lateral_scale_pct": round(100 * (c.lateral_scale - 1 - p.lateral_scale), 3),
            "rotation_scale_pct": round(100 * (c.rotation_scale - 1 - p.rotation_scale), 3),
            "mount_rpy_deg": [
                round(math.degrees(e - t), 3)
                for e, t in zip(
                    (c.mount_roll, c.mount_pitch, c.mount_yaw), p.mount_rpy, strict=True
                )
            ],
        }


def calibrate_simulated(
    world: str | World,
    seed: int,
    profile: str = "seed",
    params: Params | None = None,
    noise_free: bool = False,
) -> SimulatedCalibration:
    """Run the routine on the simulated robot (module docstring); CalibrationError if the
    routine could not finish or its data give no calibration."""
    w = world if isinstance(world, World) else load_world(world)
    p = params or Params()
    routine = CalibrationRoutine(p.laser.mount.z)

    def consume(ev):
        return None if routine.done else routine.step(ev)

    sim = LockstepSimulation(
        w,
        "autonomous",
        seed,
        mount=p.laser.mount.matrix(),
        model=p.robot.layout(),
        noise_free=noise_free,
        duration_s=ROUTINE_LIMIT_S,
        profile=profile,
    )
    run = sim.run(consume, finished=lambda: routine.done)
    if not routine.done:
        raise CalibrationError(f"the routine did not finish within {ROUTINE_LIMIT_S} s")
    return SimulatedCalibration(routine.result(), draw_profile(profile, seed), run.duration_s)

"""The pipeline's inputs: frozen, time-stamped events.

Every source (live drivers, the simulator, a recording) turns what it senses into these
events, and :class:`server.core.pipeline.Pipeline` consumes nothing else. Time stamps ``t`` are
seconds on the source's clock (monotonic for live runs, simulated time for the simulator);
the pipeline never reads a clock of its own.

Frames and units: SI throughout (m, rad, s). The robot frame has x forward, y to the left,
z up; angles are counter-clockwise positive.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class OdometryReading:
    """The robot's own odometry as ``GET /data/odometry`` reports it.

    x, y [m] and phi [rad] in the odometry frame (its origin is wherever the robot's
    controller started); vx, vy [m/s] and omega [rad/s] in the robot frame; seq counts
    readings on the robot.
    """

    t: float
    x: float
    y: float
    phi: float
    vx: float
    vy: float
    omega: float
    seq: int


@dataclass(frozen=True)
class DriveCommand:
    """A velocity command sent to the robot: vx, vy [m/s] and omega [rad/s], robot frame."""

    t: float
    vx: float
    vy: float
    omega: float


@dataclass(frozen=True)
class IrReading:
    """The nine IR distances [m]: sensor 1 faces forward, then counter-clockwise, 40 deg apart.

    A sensor that sees nothing within its 0.04-0.30 m range reports its maximum.
    """

    t: float
    distances_m: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.distances_m) != 9:
            raise ValueError(f"IrReading needs 9 distances, got {len(self.distances_m)}")


@dataclass(frozen=True)
class BumperReading:
    """The bumper strip: ``pressed`` is true while the chassis touches something."""

    t: float
    pressed: bool


@dataclass(frozen=True)
class HeadingReading:
    """A NorthStar 2 pose: theta [rad], x, y [m] in the NorthStar frame (not the start frame).

    ``ok`` is false when the detector has no fix (too few or too weak spots); theta, x and y
    are then meaningless.
    """

    t: float
    theta: float
    x: float
    y: float
    spots_visible: int
    ok: bool


@dataclass(frozen=True, eq=False)
class LaserScan:
    """One laser scan in the laser's own frame.

    ``angles`` [rad] are beam angles in the scan plane, counter-clockwise from the laser's
    forward axis; ``ranges_m`` [m] has NaN where the device reported an error code.
    ``t`` is the time of the first beam; beam i was measured at ``t + i * time_increment``
    [s]; ``scan_time`` [s] is the time between two scans.
    """

    t: float
    angles: np.ndarray
    ranges_m: np.ndarray
    time_increment: float
    scan_time: float

    def __post_init__(self) -> None:
        if self.angles.shape != self.ranges_m.shape or self.angles.ndim != 1:
            raise ValueError(
                f"LaserScan angles {self.angles.shape} and ranges {self.ranges_m.shape} "
                "must be 1-D arrays of the same length"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, LaserScan):
            return NotImplemented
        return (
            self.t == other.t
            and self.time_increment == other.time_increment
            and self.scan_time == other.scan_time
            and np.array_equal(self.angles, other.angles)
            and np.array_equal(self.ranges_m, other.ranges_m, equal_nan=True)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class ParamChange:
    """A partial parameter update, as accepted by ``PATCH /api/params``.

    ``changes`` is a nested mapping of parameter names to new values, already validated by
    :class:`server.core.params.Params`.
    """

    t: float
    changes: dict[str, Any] = field(default_factory=dict)


Event = (
    OdometryReading
    | DriveCommand
    | IrReading
    | BumperReading
    | HeadingReading
    | LaserScan
    | ParamChange
)

EVENT_TYPES = (
    OdometryReading,
    DriveCommand,
    IrReading,
    BumperReading,
    HeadingReading,
    LaserScan,
    ParamChange,
)

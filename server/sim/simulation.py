"""Lockstep simulation: the simulated robot's events, as fast as the CPU allows, with truth.

A :class:`LockstepSimulation` steps a :class:`drivers.sim.robot.SimRobot` at the
controller's 10 ms cycle and emits the same events as the live drivers (server.core.events),
each stamped with the simulated time at which a live source would have it:

| event | rate | content |
|---|---|---|
| DriveCommand | 10 Hz | the command sent to the robot (route operator or pipeline) |
| OdometryReading | 20 Hz | the robot's odometry (x, y, rot, vx, vy, omega, seq) |
| IrReading, BumperReading | 10 Hz | the 9 IR distances [m], the bumper |
| HeadingReading | 10 Hz | the NorthStar 2 pose in its own frame (worlds with rooms) |
| LaserScan | 10 Hz | 682 beams, t = time of the first beam, per-beam time increment |

Events go to the consumer in the order the source has them; a LaserScan is delivered when
its turn has ended (100 ms after it began), so its ``t`` lies before the odometry readings
delivered just ahead of it, as with the live laser driver.

Routes: ``two-pass`` and ``loop`` are driven by a :class:`WaypointFollower` on the TRUE
pose (a careful operator) along the world's route (``loop`` driven ``laps`` times round:
:func:`lap_waypoints`); ``autonomous`` lets the consumer drive:
the DriveCommand the consumer returns is sent to the robot (and emitted, so the event log
is what a live recording would hold) and re-sent every 100 ms until it changes.

The truth kept beside the events (:class:`SimulationRun`): the true pose at every control
cycle and, for every LaserScan, each beam's true hit point and solid.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.angles import wrap_angle
from drivers.omnidrive import DriveLayout
from drivers.sim.error_profile import ErrorProfile
from drivers.sim.laser import ANGLES, SCAN_TIME, TIME_INCREMENT
from drivers.sim.robot import CONTROL_DT, SimRobot
from drivers.sim.route_follower import WaypointFollower
from drivers.sim.world import World, load_world
from server.core.events import (
    BumperReading,
    DriveCommand,
    Event,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
)

ROUTES = ("autonomous", "two-pass", "loop")
#: Duration of an ``autonomous`` run [s] unless given.
AUTONOMOUS_DURATION_S = 120.0
#: A route run ends this long after the operator stopped, or at its time limit [s].
SETTLE_S = 1.0
ROUTE_TIME_LIMIT_S = 900.0


class SimulationError(ValueError):
    """A simulation was asked for something the world or route cannot give."""


def lap_waypoints(
    waypoints: tuple[tuple[float, float], ...], lap_end: int, laps: int
) -> tuple[list[tuple[float, float]], list[int]]:
    """A loop route driven ``laps`` times: the start, waypoints 1..``lap_end`` once per lap
    (the lap ends at waypoint ``lap_end``, where the route's second pass begins), then the
    route's tail past it. Returns the waypoints and the index of each lap's end in them
    (``(j + 1) * lap_end`` for lap j)."""
    if laps < 1:
        raise SimulationError(f"laps must be >= 1, got {laps}")
    if not 1 <= lap_end < len(waypoints):
        raise SimulationError(f"a lap must end at a waypoint after the start, got {lap_end}")
    lap = list(waypoints[1 : lap_end + 1])
    out = [waypoints[0], *(lap * laps), *waypoints[lap_end + 1 :]]
    return out, [(j + 1) * lap_end for j in range(laps)]


@dataclass
class ScanTruth:
    """Truth of one emitted LaserScan: beam times (682,) [s], true hit points (682, 3) in
    the world frame (NaN for no hit), solid index per beam (World.raycast codes) and the
    true range [m] (inf for no hit)."""

    beam_times: np.ndarray
    hit_points: np.ndarray
    solid: np.ndarray
    true_range_m: np.ndarray


@dataclass
class SimulationRun:
    """What a lockstep run produced: the events in delivery order and the truth beside them.

    ``times`` (K,) [s] and ``poses`` (K, 3) (x, y, theta in the world frame) at every
    control cycle; ``scans`` one :class:`ScanTruth` per LaserScan, in emission order;
    ``second_pass_t`` [s] when the route's second pass began (None without one; after
    the last lap of a ``loop``); ``lap_t`` [s] when each lap of a ``loop`` ended;
    ``northstar`` (J, 5) the valid NorthStar readings as [t, x, y, theta, room] (the room
    whose frame each is in, which the HeadingReading does not carry);
    ``start`` the world start pose (the estimator's frame origin); ``profile`` the simulated
    robot's error profile (:class:`drivers.sim.error_profile.ErrorProfile`).
    """

    world: World
    route: str
    seed: int
    events: list[Event] = field(default_factory=list)
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    scans: list[ScanTruth] = field(default_factory=list)
    second_pass_t: float | None = None
    lap_t: list[float] = field(default_factory=list)
    duration_s: float = 0.0
    northstar: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    profile: ErrorProfile = field(default_factory=ErrorProfile)

    @property
    def start(self) -> tuple[float, float, float]:
        return self.world.start

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """True (x, y, theta) (N, 3) at times ``t`` [s], linearly interpolated."""
        t = np.asarray(t, dtype=float)
        th = np.unwrap(self.poses[:, 2])
        out = np.column_stack(
            [np.interp(t, self.times, self.poses[:, i]) for i in (0, 1)]
            + [np.interp(t, self.times, th)]
        )
        out[:, 2] = wrap_angle(out[:, 2])
        return out


Consumer = Callable[[Event], "DriveCommand | None"]


class LockstepSimulation:
    """One simulated run of ``route`` in ``world`` with every random element from ``seed``.

    ``mount`` is the laser mount (4x4 robot <- laser; pass ``params.laser.mount.matrix()``
    so simulation and projection agree), ``model`` the robot model, ``noise_free`` ideal
    sensors, ``cruise`` the operator's speed [m/s], ``duration_s`` a time limit [s]
    (default: an autonomous run lasts AUTONOMOUS_DURATION_S, a route ends once driven or at
    ROUTE_TIME_LIMIT_S), ``scan_every`` emits only every n-th laser turn (1: all, 10 Hz),
    ``profile`` the robot's error profile (``seed``, ``realistic`` or an ErrorProfile; see
    :mod:`drivers.sim.error_profile`), ``laps`` how many times a ``loop`` is driven round
    (:func:`lap_waypoints`; the time limit grows with it).
    """

    def __init__(
        self,
        world: World | str | Path,
        route: str,
        seed: int,
        mount: np.ndarray | None = None,
        model: str | DriveLayout = "robotino2",
        noise_free: bool = False,
        cruise: float = 0.4,
        duration_s: float | None = None,
        scan_every: int = 1,
        profile: str | ErrorProfile = "seed",
        laps: int = 1,
    ) -> None:
        self.world = world if isinstance(world, World) else load_world(world)
        if route not in ROUTES:
            raise SimulationError(f"unknown route {route!r}; choose one of {ROUTES}")
        if laps != 1 and route != "loop":
            raise SimulationError(f"only the loop route has laps, got {laps} for {route!r}")
        self.follower: WaypointFollower | None = None
        self.second_pass_from: int | None = None
        self.lap_ends: list[int] = []
        if route != "autonomous":
            if route not in self.world.routes:
                raise SimulationError(
                    f"world {self.world.name!r} has no route {route!r}; "
                    f"it has {sorted(self.world.routes)} and 'autonomous'"
                )
            r = self.world.routes[route]
            waypoints = list(r.waypoints)
            self.second_pass_from = r.second_pass_from
            if route == "loop" and r.second_pass_from is not None:
                waypoints, self.lap_ends = lap_waypoints(r.waypoints, r.second_pass_from, laps)
                self.second_pass_from = self.lap_ends[-1]
            elif laps != 1:
                raise SimulationError(f"the loop of {self.world.name!r} has no lap end")
            self.follower = WaypointFollower(waypoints, cruise=cruise)
        if scan_every < 1:
            raise SimulationError(f"scan_every must be >= 1, got {scan_every}")
        self.route, self.seed, self.scan_every = route, seed, scan_every
        self.robot = SimRobot(
            self.world, seed, mount=mount, model=model, noise_free=noise_free, profile=profile
        )
        self.duration_s = (
            duration_s
            if duration_s is not None
            else (AUTONOMOUS_DURATION_S if route == "autonomous" else ROUTE_TIME_LIMIT_S * laps)
        )

    def run(
        self, consumer: Consumer | None = None, finished: Callable[[], bool] | None = None
    ) -> SimulationRun:
        """Run to the end, delivering every event to ``consumer`` (e.g. ``pipeline.step``);
        an autonomous run also ends SETTLE_S after ``finished()`` turned true (e.g. the
        navigator said it is done)."""
        robot = self.robot
        out = SimulationRun(self.world, self.route, self.seed, profile=robot.profile)
        times, poses = [robot.t], [robot.true_pose()]
        command = (0.0, 0.0, 0.0)
        stop_at: float | None = None
        replies: list[DriveCommand] = []
        ns: list[tuple[float, float, float, float, int]] = []

        def emit(ev: Event) -> None:
            out.events.append(ev)
            if consumer is None:
                return
            reply = consumer(ev)
            if self.follower is None and isinstance(reply, DriveCommand):
                replies.append(reply)

        def send_replies(t: float) -> None:
            # The session's rule: a changed command is sent and fed back as an event.
            nonlocal command
            while replies:
                r = replies.pop(0)
                v = (r.vx, r.vy, r.omega)
                if v != command:
                    command = v
                    robot.set_velocity(*v)
                    emit(DriveCommand(t, *robot.command))

        k = 0
        n_max = math.ceil(self.duration_s / CONTROL_DT)
        while k < n_max:
            t = robot.t
            if k % 10 == 0:
                if self.follower is not None:
                    command = self.follower.command(*robot.true_pose())
                    leg = self.follower.leg
                    if len(out.lap_t) < len(self.lap_ends) and leg >= self.lap_ends[len(out.lap_t)]:
                        out.lap_t.append(t)
                    if (
                        out.second_pass_t is None
                        and self.second_pass_from is not None
                        and leg >= self.second_pass_from
                    ):
                        out.second_pass_t = t
                    if self.follower.done and stop_at is None:
                        stop_at = t + SETTLE_S
                    robot.set_velocity(*command)
                    emit(DriveCommand(t, *robot.command))
                else:
                    robot.set_velocity(*command)  # re-sent within the robot's timeout
            robot.step(CONTROL_DT)
            k += 1
            t = robot.t
            times.append(t)
            poses.append(robot.true_pose())
            if k % 5 == 0:
                emit(OdometryReading(t, *robot.odometry()))
            if k % 10 == 5:
                emit(IrReading(t, tuple(robot.distances())))
                emit(BumperReading(t, robot.bumper()))
            if k % 10 == 7 and robot.northstar_model is not None:
                m = robot.northstar()
                if m.ok:
                    ns.append((t, m.x, m.y, m.theta, m.room))
                emit(HeadingReading(t, m.theta, m.x, m.y, m.spots_visible, m.ok))
            if k % (10 * self.scan_every) == 0 and t >= SCAN_TIME - 1e-9:
                s = robot.scan()
                out.scans.append(
                    ScanTruth(
                        s.beam_times,
                        s.hit_points.astype(np.float32),
                        s.solid.astype(np.int32),
                        s.true_range_m.astype(np.float32),
                    )
                )
                emit(LaserScan(s.t_first, ANGLES.copy(), s.ranges_m, TIME_INCREMENT, SCAN_TIME))
            send_replies(t)
            if finished is not None and stop_at is None and finished():
                stop_at = t + SETTLE_S
            if stop_at is not None and t >= stop_at - 1e-9:
                break
        out.times = np.array(times)
        out.poses = np.array(poses, dtype=float)
        out.duration_s = float(robot.t)
        out.northstar = np.array(ns, dtype=float).reshape(-1, 5)
        return out

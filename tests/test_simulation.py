"""Lockstep simulation: event stream, truth, determinism, routes and the odometry calibration."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from drivers.sim.laser import TIME_INCREMENT
from drivers.sim.world import HIT_NONE, load_world
from server.core.events import (
    BumperReading,
    DriveCommand,
    HeadingReading,
    IrReading,
    LaserScan,
    OdometryReading,
)
from server.core.mapping.projection import BeamGeometry, robot_to_world, scan_in_robot_frame
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.evaluate import map_truth
from server.sim.metrics import start_to_world, two_pass_lateral_offset
from server.sim.simulation import LockstepSimulation, SimulationError, lap_waypoints

MOUNT = Params().laser.mount.matrix()


def short_run(seed: int, seconds: float = 6.0, noise_free: bool = False):
    sim = LockstepSimulation(
        "fiee_corridor", "two-pass", seed, mount=MOUNT, noise_free=noise_free, duration_s=seconds
    )
    return sim.run()


def test_event_rates_and_laser_scan_fields() -> None:
    run = short_run(1, 10.0)
    n = Counter(type(e) for e in run.events)
    assert n[OdometryReading] == 200 and n[DriveCommand] == 100
    assert n[IrReading] == n[BumperReading] == n[HeadingReading] == 100
    assert n[LaserScan] == len(run.scans) == 100
    scans = [e for e in run.events if isinstance(e, LaserScan)]
    for ev, truth in zip(scans, run.scans, strict=True):
        assert ev.angles.shape == ev.ranges_m.shape == (682,)
        assert ev.time_increment == TIME_INCREMENT and ev.scan_time == 0.1
        assert ev.t == truth.beam_times[0]
    odo = [e for e in run.events if isinstance(e, OdometryReading)]
    assert [e.seq for e in odo] == list(range(5, 1001, 5))
    assert np.all(np.diff([e.t for e in odo]) == pytest.approx(0.05))


def test_same_seed_same_events() -> None:
    a, b, c = short_run(7), short_run(7), short_run(8)
    assert a.events == b.events
    np.testing.assert_array_equal(a.poses, b.poses)
    assert a.events != c.events


def test_noise_free_scans_project_onto_their_true_hit_points() -> None:
    # The simulation's laser mount and the pipeline's projection agree (params.laser.mount).
    run = short_run(2, 4.0, noise_free=True)
    scans = [e for e in run.events if isinstance(e, LaserScan)]
    for ev, truth in list(zip(scans, run.scans, strict=True))[5::7]:
        rf = scan_in_robot_frame(ev, BeamGeometry.of(ev.angles, MOUNT), 0.02, 5.6)
        xyz = robot_to_world(rf.points, run.pose_at(rf.times))  # as the pipeline does
        np.testing.assert_allclose(xyz, truth.hit_points[rf.beams], atol=2e-3)
        assert np.all(truth.solid[rf.beams] != HIT_NONE)


def test_two_pass_route_goes_down_the_corridor_and_back() -> None:
    run = LockstepSimulation("fiee_corridor", "two-pass", 3, mount=MOUNT, scan_every=10).run()
    assert run.poses[:, 0].max() == pytest.approx(18.5, abs=0.03)
    assert np.abs(run.poses[:, 1]).max() < 0.02  # the operator keeps to the centre line
    # back past the start, a turn by the start wall, and 1 m forward again
    assert run.poses[:, 0].min() == pytest.approx(-0.6, abs=0.03)
    assert run.poses[-1, :2] == pytest.approx([0.4, 0.0], abs=0.03)
    assert abs(run.poses[-1, 2]) < 0.02
    t_turn = run.second_pass_t
    assert run.pose_at(np.array([t_turn]))[0, 0] == pytest.approx(18.5, abs=0.03)
    assert 95.0 < run.duration_s < 125.0


def test_unknown_route_or_world_is_refused() -> None:
    with pytest.raises(SimulationError, match="no route"):
        LockstepSimulation("fiee_corridor", "loop", 1)
    with pytest.raises(SimulationError, match="unknown route"):
        LockstepSimulation("fiee_corridor", "zigzag", 1)


def test_autonomous_route_is_driven_by_the_pipelines_navigator() -> None:
    pipeline = Pipeline(Params())
    pipeline.navigator.start_autonomous(0.0)
    sim = LockstepSimulation("fiee_corridor", "autonomous", 1, mount=MOUNT, duration_s=20.0)
    run = sim.run(pipeline.step)
    assert run.poses[-1, 0] > 2.0  # it drove forward at the navigator's cruise speed
    commands = [e for e in run.events if isinstance(e, DriveCommand)]
    assert commands and commands[0].vx > 0.0  # changed commands are fed back as events
    assert not any(e.pressed for e in run.events if isinstance(e, BumperReading))


def test_raw_odometry_map_has_the_seeds_two_pass_offset() -> None:
    """Calibration: a map from raw odometry alone shifts 0.15-0.40 m between the passes."""
    world = load_world("fiee_corridor")
    params = Params().updated({"ekf": {"mode": "odometry"}, "smoother": {"enabled": False}})
    offsets = []
    for seed in range(1, 11):
        sim = LockstepSimulation(world, "two-pass", seed, mount=MOUNT, scan_every=5)
        run = sim.run()
        pipeline = Pipeline(params)
        for ev in run.events:
            pipeline.step(ev)
        pipeline.flush()
        t, beam = pipeline.map.field("t"), pipeline.map.field("beam")
        points = start_to_world(run.start, pipeline.map.points().astype(float))
        solid, _ = map_truth(run, t, beam)
        offsets.append(two_pass_lateral_offset(world, points, solid, t, run.second_pass_t))
    assert all(0.15 <= o <= 0.40 for o in offsets), offsets
    assert not math.isclose(min(offsets), max(offsets))


def test_loop_route_laps_the_block_and_closes_on_its_first_leg() -> None:
    run = LockstepSimulation("loop_200m2", "loop", 1, mount=MOUNT, scan_every=10).run()
    assert not any(e.pressed for e in run.events if isinstance(e, BumperReading))
    assert run.poses[-1, :2] == pytest.approx([12.0, 1.2], abs=0.03)
    for corner in ([24.8, 1.2], [24.8, 19.3], [1.2, 19.3], [1.2, 1.2]):
        assert np.min(np.linalg.norm(run.poses[:, :2] - corner, axis=1)) < 0.03
    assert run.pose_at(np.array([run.second_pass_t]))[0, :2] == pytest.approx([1.2, 1.2], abs=0.05)
    assert 200.0 < run.duration_s < 300.0


def test_lap_waypoints_repeat_the_lap_and_keep_the_tail() -> None:
    route = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0), (-1.0, 0.0), (0.5, 0.0))
    waypoints, ends = lap_waypoints(route, 4, 3)
    lap = list(route[1:5])
    assert waypoints == [route[0], *lap, *lap, *lap, route[5]]
    assert ends == [4, 8, 12]
    assert [waypoints[k] for k in ends] == [route[4]] * 3
    assert lap_waypoints(route, 4, 1) == (list(route), [4])
    with pytest.raises(SimulationError, match="laps"):
        lap_waypoints(route, 4, 0)


def test_a_loop_driven_twice_ends_each_lap_at_the_lap_end() -> None:
    run = LockstepSimulation("loop_200m2", "loop", 1, mount=MOUNT, scan_every=10, laps=2).run()
    assert len(run.lap_t) == 2 and run.second_pass_t == run.lap_t[-1]
    for t in run.lap_t:  # both at the corner where the overlap past the start begins
        assert run.pose_at(np.array([t]))[0, :2] == pytest.approx([1.2, 1.2], abs=0.05)
    assert run.poses[-1, :2] == pytest.approx([12.0, 1.2], abs=0.03)
    assert 400.0 < run.duration_s < 600.0
    assert 200.0 < run.lap_t[1] - run.lap_t[0] < 300.0  # one more lap between them
    with pytest.raises(SimulationError, match="only the loop"):
        LockstepSimulation("fiee_corridor", "two-pass", 1, laps=2)

"""The calibration routine: on simulated robots it finds the odometry's scale factors and
the laser mount's misalignment; the command writes them into a config, keeping the rest.
Checked on a world and seed the routine was not developed on (loop_200m2, seed 5)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivers.angles import wrap_angle
from drivers.sim.error_profile import draw_profile
from drivers.sim.laser import ANGLES
from drivers.sim.world import World, world_from_json
from drivers.sim.world_builder import Builder
from server.app.cli.calibrate import ONE_WALL, write_calibration
from server.app.cli.main import main as cli_main
from server.app.config import load_config
from server.core.calibration import (
    CALIBRATED_DISTANCE_SCALE_STD,
    CALIBRATED_TURN_SCALE_STD,
    FORWARD_SE_MAX,
    MOVE_ON_M,
    OBLIQUE_RAD,
    CalibrationError,
    _beam_angle,
    _floor_slope,
    _forward_scale,
    _mean_se,
    _normal_offset,
    _one_angle,
    _Stop,
)
from server.core.kinematics import OdometryCorrection, motion
from server.core.params import Params
from server.sim.calibrate import calibrate_simulated


def test_calibrate_command_finds_the_robot_errors_and_writes_them(tmp_path, capsys) -> None:
    cfg = tmp_path / "robot.toml"
    cfg.write_text('# my robot\n[devices]\nlaser = "rest"  # the robot\'s own scan\n')
    argv = ["calibrate", "--world", "loop_200m2", "--seed", "5", "--profile", "realistic"]
    assert cli_main([*argv, "--config", str(cfg), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    truth = draw_profile("realistic", 5)
    est = out["estimate"]
    # the forward scale is the hardest (it needs the yaw first): within 1.2 points, and
    # always closer than no calibration
    err = abs(est["forward_scale_pct"] - 100 * truth.forward_scale)
    assert err < 1.2 and err < abs(100 * truth.forward_scale)
    assert 0 < est["forward_scale_se_pct"] < 100 * FORWARD_SE_MAX  # reported, and accepted
    assert est["lateral_scale_pct"] == pytest.approx(100 * truth.lateral_scale, abs=0.5)
    assert est["rotation_scale_pct"] == pytest.approx(100 * truth.rotation_scale, abs=0.2)
    for e, t in zip(est["mount_delta_rpy_deg"], truth.mount_rpy, strict=True):
        assert e == pytest.approx(math.degrees(t), abs=0.6)
    text = cfg.read_text()
    assert "# my robot" in text and "the robot's own scan" in text  # the rest is kept
    config = load_config(cfg)
    assert config.devices.laser == "rest"
    scale = config.params.robot.odometry_scale
    assert scale.forward == pytest.approx(1 + est["forward_scale_pct"] / 100, abs=1e-5)
    # the turn scale is known now: slam's s_turn prior is the calibration's, not 3 %
    assert config.params.slam.turn_scale_std == CALIBRATED_TURN_SCALE_STD
    # and so is the forward scale: the smoother's s_dist prior is 0.2 %, not 1 %
    assert config.params.smoother.distance_scale_std == CALIBRATED_DISTANCE_SCALE_STD
    # the written mount is the push-broom turned by the estimated misalignment
    mount = config.params.laser.mount.rotation()
    nominal = Params().laser.mount.rotation()
    r, p, y = truth.mount_rpy
    delta = mount @ nominal.T
    assert math.degrees(math.asin(delta[1, 0])) == pytest.approx(math.degrees(y), abs=0.6)
    assert math.degrees(-math.asin(delta[2, 0])) == pytest.approx(math.degrees(p), abs=0.6)
    assert math.degrees(math.atan2(delta[2, 1], delta[2, 2])) == pytest.approx(
        math.degrees(r), abs=0.6
    )


def test_written_config_is_checked_and_left_alone_when_invalid(tmp_path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[params.ekf]\nmode = 'slam'  # keep me\n")
    write_calibration(cfg, {"robot": {"odometry_scale": {"forward": 1.02}}})
    assert "keep me" in cfg.read_text()
    assert load_config(cfg).params.robot.odometry_scale.forward == 1.02
    before = cfg.read_text()
    with pytest.raises(ValueError):
        write_calibration(cfg, {"robot": {"odometry_scale": {"forward": 3.0}}})  # out of range
    assert cfg.read_text() == before


def test_no_wall_in_reach_is_a_clear_error() -> None:
    """An open hall, or one whose nearest wall is beyond the 4 m the routine relies on
    (the laser still sees it, to 5.6 m), is refused with the reason."""
    empty = World(name="hall", floor_z=0.0, ceiling_z=3.0, solids=[], start=(0.0, 0.0, 0.0))
    with pytest.raises(CalibrationError, match=r"no wall within 4\.0 m"):
        calibrate_simulated(empty, 1, "seed")
    b = Builder(ceiling=3.0)
    b.wall_x(4.5, +1, -8.0, 8.0)
    with pytest.raises(CalibrationError, match=r"no wall within 4\.0 m"):
        calibrate_simulated(_world(b, "far_wall"), 1, "realistic")


def test_odometry_correction_recovers_the_true_path() -> None:
    """Odometry that reports s times the true motion, corrected with s, is the true path."""
    scale = (1.021, 0.973, 1.042)
    drive = Params().robot.layout()
    rng = np.random.default_rng(3)
    true = np.zeros(3)
    odo = np.zeros(3)
    corr = OdometryCorrection()
    assert corr.correct(tuple(odo), scale) == tuple(odo)
    for _ in range(400):
        v = rng.uniform([-0.3, -0.2, -0.8], [0.5, 0.2, 0.8])
        wheels = drive.body_to_wheels(v)
        true = motion(true, wheels, 0.05, drive)
        odo = motion(odo, drive.body_to_wheels(v * np.array(scale)), 0.05, drive)
        got = corr.correct(tuple(float(c) for c in odo), scale)
    assert np.hypot(got[0] - true[0], got[1] - true[1]) < 1e-6
    assert abs(wrap_angle(got[2] - true[2])) < 1e-9
    # unit scales pass the raw pose through untouched
    assert OdometryCorrection().correct((1.0, 2.0, 0.5), (1.0, 1.0, 1.0)) == (1.0, 2.0, 0.5)


def _corridor(width: float, cabinet: tuple[float, float] | None = None) -> World:
    """A plain corridor ``width`` wide [m] and 14 m long, the robot at its middle facing
    along it; ``cabinet`` (x of its middle, depth) [m]: a cabinet 1.2 m wide and 1.5 m high
    against the left wall."""
    b = Builder(ceiling=2.8)
    b.wall_x(width / 2, +1, -7.0, 7.0)
    b.wall_x(-width / 2, -1, -7.0, 7.0)
    if cabinet is not None:
        x, depth = cabinet
        b.box("cabinet", (x, width / 2 - depth / 2, 0.75), (1.2, depth, 1.5))
    return _world(b, "plain_corridor")


def _world(b: Builder, name: str) -> World:
    """The world of the builder's solids, the robot at the origin facing +x."""
    return world_from_json(_world_json(b, name))


def _world_json(b: Builder, name: str) -> dict:
    """The JSON of :func:`_world` (what ``--world FILE`` reads)."""
    return {
        "name": name,
        "floor_z": 0.0,
        "ceiling_z": b.ceiling,
        "start": {"x": 0.0, "y": 0.0, "theta_deg": 0.0},
        "solids": b.solids,
        "northstar": [],
        "landmarks": {"walls": [], "corners": []},
        "routes": {},
    }


def _one_wall(distance: float) -> Builder:
    """A plain wall 14 m long ``distance`` [m] to the robot's left, nothing else in reach."""
    b = Builder(ceiling=2.8)
    b.wall_x(distance, +1, -7.0, 7.0)
    return b


def test_both_walls_measure_the_laser_s_offset_and_heading_whatever_it_turned() -> None:
    """In a corridor W wide, L = d / cos(alpha) and R = (W - d) / cos(alpha): n gives the
    offset 2 d - W and the beam angle comes back, at any heading."""
    w = 2.6
    for d, alpha in [(1.3, 0.0), (0.9, math.radians(25.0)), (1.7, math.radians(-24.0))]:
        stop = _Stop(d / math.cos(alpha), np.zeros(3), (w - d) / math.cos(alpha))
        assert _normal_offset(stop, w) == pytest.approx(2 * d - w, abs=1e-12)
        assert _beam_angle(stop, w, math.copysign(1.0, alpha)) == pytest.approx(alpha, abs=1e-9)


def test_in_a_corridor_the_forward_scale_and_yaw_do_not_take_the_odometry_s_curvature() -> None:
    """The routine holds the odometric heading, so the odometry's curvature (the simulated
    wheels' radius mismatch) and slip turn the robot a few mrad a leg. With one wall that
    read as a forward scale some 0.6 % low and a mount yaw off by up to 1.7 deg on these
    seeds; with both walls of a corridor the heading is measured. Seeds the routine was
    not developed on."""
    for seed in range(24, 29):
        cal = calibrate_simulated(_corridor(2.6), seed, "realistic")
        err = cal.errors()
        assert abs(err["forward_scale_pct"]) < 0.4, seed
        assert abs(err["mount_rpy_deg"][2]) < 0.15, seed
        assert cal.calibration.both_walls and cal.calibration.describe()["heading_from_both_walls"]


def test_beside_one_wall_the_curvature_reads_as_a_low_forward_scale_and_the_command_says_so(
    tmp_path, capsys
) -> None:
    """Beside a single wall the heading while driving is not measured: the odometry's
    curvature (the routine holds the odometric heading, the robot truly turns about 0.13 deg
    a leg) moves the oblique stops' ranges like a forward scale 1 - kappa L. Measured on
    these seeds, a wall 1.3 m away: -0.58 to -0.80 % (in the 2.6 m corridor above, within
    0.19 %). The estimate says it used one wall, and the command tells the operator."""
    world = _one_wall(1.3)
    for seed in range(24, 29):
        cal = calibrate_simulated(_world(world, "one_wall"), seed, "realistic")
        assert not cal.calibration.both_walls, seed
        assert -1.0 < cal.errors()["forward_scale_pct"] < -0.3, seed
    path = tmp_path / "one_wall.json"
    path.write_text(json.dumps(_world_json(world, "one_wall")))
    argv = ["calibrate", "--world", str(path), "--seed", "24", "--profile", "realistic"]
    assert cli_main(argv) == 0
    assert ONE_WALL in capsys.readouterr().out
    assert cli_main([*argv, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["estimate"]["heading_from_both_walls"] is False


def _section_scan(left: float, right: float, slope: float, height: float = 0.4, seed: int = 0):
    """The nominal scan (angles, ranges) of a corridor section: walls at y = left and
    y = -right, the floor the line z = slope * y (laser at z = height), ceiling 2.6 m, 5 mm
    range noise."""
    a = ANGLES
    sin, cos = np.sin(a), np.cos(a)
    with np.errstate(divide="ignore"):
        hits = [
            np.where(sin > 0, left / sin, np.inf),
            np.where(sin < 0, -right / sin, np.inf),
            -height / (cos - slope * sin),  # floor: height + r cos a = slope r sin a
            (2.6 - height) / cos,
        ]
    r = np.min([np.where(h > 0, h, np.inf) for h in hits], axis=0)
    return a, r + np.random.default_rng(seed).normal(0.0, 0.005, r.size)


def test_the_floor_s_tilt_is_found_beside_a_wall_too_near_for_its_floor_to_show() -> None:
    """0.6 m from the right wall the beams meet that wall before the floor (they reach the
    floor only beyond 0.69 m): the floor is the left side's alone, ended by the wall's foot.
    The foot used to tilt the first fit and the trim then kept too few points: no tilt, and
    the stop refused (random:1002, 1003, 1004, 1017 at one stop each). Ten scans of a stop
    give the slope within its standard error; a corridor too narrow to show any floor gives
    none (the stop is then refused)."""
    for left, right in [(1.25, 0.6), (0.66, 1.4), (1.05, 0.79), (1.3, 1.3)]:
        for slope in (-0.03, 0.0, 0.025):
            scans = [_section_scan(left, right, slope, seed=k) for k in range(10)]
            rows = np.stack([r for _, r in scans])
            got, se = _floor_slope(ANGLES, rows, 0.4)
            assert 0 < se < 0.001, (left, right)
            assert got == pytest.approx(slope, abs=max(0.0015, 4 * se)), (left, right, slope)
    _, hidden = _section_scan(0.6, 0.65, 0.0)
    assert all(math.isnan(v) for v in _floor_slope(ANGLES, hidden, 0.4))


def test_a_corridor_1_9_m_wide_calibrates_though_a_stop_beside_a_wall_hides_its_floor() -> None:
    """Started in the middle of a 1.9 m corridor, the sideways and oblique stops come within
    0.69 m of a wall, where the floor beside it is out of the beams' reach: the tilt is
    fitted to the other side's floor (it used to be refused at such a stop, or to take the
    foot of the wall for floor: forward scale 0.9 % off, sideways 1.7 %)."""
    for seed in (24, 25):
        err = calibrate_simulated(_corridor(1.9), seed, "realistic").errors()
        assert abs(err["forward_scale_pct"]) < 0.4, seed
        assert abs(err["lateral_scale_pct"]) < 0.5, seed


def test_the_routine_faces_the_wall_not_the_nearer_front_of_a_cabinet() -> None:
    """A cabinet 0.45 m deep beside the start spot is nearer than the corridor's walls, and
    its edge was the spin's smallest L: the routine faced it, and the legs ran off it (a
    door or recess, refused; random:1017's spot). The wall is the near face whose plane the
    spin sees over +-55 deg."""
    est = calibrate_simulated(_corridor(2.2, (-1.0, 0.45)), 24, "realistic").calibration
    assert est.wall_distance_m == pytest.approx(1.1, abs=0.03)


def test_the_routine_drives_along_the_wall_away_from_a_cabinet_the_legs_would_meet() -> None:
    """With the cabinet beside the start spot the stops' beams meet its front or the wall
    behind it (and a stop beside it sees no floor on that side): the corridor's second wall
    was lost at those stops and the heading taken as held, forward scale up to 0.7 % and
    mount yaw up to 1.25 deg off on these seeds. The spin shows where the walls leave their
    planes; the routine first drives along the wall to a stretch where every stop is clear
    of it."""
    for seed in (25, 26):
        err = calibrate_simulated(_corridor(2.2, (-1.0, 0.45)), seed, "realistic").errors()
        assert abs(err["forward_scale_pct"]) < 0.35, seed
        assert abs(err["mount_rpy_deg"][2]) < 0.3, seed


def _twin_doors(half_length: float = 7.0) -> Builder:
    """A corridor 2.18 m wide and ``2 half_length`` long with a closed door in each wall,
    1.1-2.1 m ahead of the robot on the left and as far behind on the right; with a
    ``half_length`` under 3 m, end walls that close it."""
    b = Builder(ceiling=2.8)
    b.wall_x(1.08, +1, -half_length, half_length, doors=(1.6,))
    b.wall_x(-1.10, -1, -half_length, half_length, doors=(-1.6,))
    if half_length < 3.0:
        b.wall_y(half_length, +1, -1.1, 1.08)
        b.wall_y(-half_length, -1, -1.1, 1.08)
    return b


def test_a_door_in_each_wall_where_the_far_stops_look_is_not_taken_for_a_wider_angle() -> None:
    """Between the doors of :func:`_twin_doors`, the corridor closed 2.6 m either way: the
    spin sees both doors within the stops' reach, no shift clears them and there is no
    room to drive on, so the routine stays. The turn to -25 deg meets the left door at its
    forward leg's far stop and the right one at its backward leg's: L + R grew there by
    the door's depth as a larger beam angle would, n moved alike both ways so the legs
    looked symmetric: forward scale 1.4-1.8 % low and mount yaw 0.4-0.5 deg off on these
    seeds. A stop whose beam angle is off the turned one leaves that angle to the one-wall
    measure, which the door breaks: the angle is left out."""
    world = _world(_twin_doors(2.6), "twin_doors_closed")
    for seed in (24, 25, 26):
        err = calibrate_simulated(world, seed, "realistic").errors()
        assert abs(err["forward_scale_pct"]) < 0.8, seed
        assert abs(err["mount_rpy_deg"][2]) < 0.35, seed


def test_where_no_shift_clears_both_walls_the_routine_drives_on_and_looks_again(
    tmp_path, capsys
) -> None:
    """The same doors in a long corridor: no shift within 2 m clears them, so the routine
    drives on 3 m along the wall, spins again and starts there (staying between the doors,
    as above: forward scale -0.55 to +0.27 %, yaw up to 0.27 deg off on these seeds)."""
    world = _world(_twin_doors(), "twin_doors")
    for seed in (24, 25, 26):
        cal = calibrate_simulated(world, seed, "realistic")
        assert cal.calibration.moved_on_m == MOVE_ON_M, seed
        assert cal.calibration.describe()["moved_on_m"] == MOVE_ON_M
        err = cal.errors()
        assert abs(err["forward_scale_pct"]) < 0.4, seed
        assert abs(err["mount_rpy_deg"][2]) < 0.1, seed
    path = tmp_path / "twin_doors.json"
    path.write_text(json.dumps(_world_json(_twin_doors(), "twin_doors")))
    assert (
        cli_main(["calibrate", "--world", str(path), "--seed", "24", "--profile", "realistic"]) == 0
    )
    assert "the robot drove 3.0 m along the wall" in capsys.readouterr().out


def test_the_forward_scale_s_standard_error_is_the_legs_scatter_and_one_leg_has_none() -> None:
    """Each oblique leg gives its own s_x = |dx| |sin(theta_1 + Delta)| / |m|; the reported
    standard error is their std / sqrt(n) (the routine refuses on it, not on a count of
    legs), and a single leg does not determine it."""
    theta1, delta = 0.01, OBLIQUE_RAD
    own = np.array([1.021, 1.017, 1.025, 1.019])
    legs = [(0.7 * math.sin(theta1 + delta) / s, 0.7, delta) for s in own]
    assert _mean_se(theta1, legs) == pytest.approx(own.std(ddof=1) / 2, rel=1e-9)
    assert _mean_se(theta1, legs[:1]) == math.inf


def _parallel_legs(theta1: float, s_x: float, step_m: tuple[float, float] = (0.0, 0.0)) -> list:
    """The parallel legs (dL, odometric dx, dy) for the heading-to-wall angle ``theta1``:
    forward 0.7 m and back, then backward and back (dL = -D_x sin(theta1)); ``step_m``
    moves the L seen at the forward and at the backward pair's far stop (a cabinet's edge
    or a door frame there): it enters both legs of its pair."""
    legs = []
    for dx, step in zip((0.7, -0.7), step_m, strict=True):
        dl = -dx / s_x * math.sin(theta1) + step
        legs += [(dl, dx, 0.0), (-dl, -dx, 0.0)]
    return legs


def _oblique_legs(theta1: float, s_x: float, delta: float) -> list:
    """Four oblique legs (m, odometric dx, Delta) at one angle: m = -D_x sin(theta1 + Delta)."""
    return [(-dx / s_x * math.sin(theta1 + delta), dx, delta) for dx in (0.7, -0.7, -0.7, 0.7)]


def test_with_one_oblique_angle_a_stretch_of_wall_that_is_not_plain_shows_in_the_error() -> None:
    """With the oblique legs at one angle only, the heading to the wall comes from the
    parallel legs. A there-and-back pair drives over one stretch of wall twice, so a
    surface 2.4 cm proud at its far end moves both of its legs alike: their scatter saw
    nothing, and the forward scale came out 3.6 % off with a standard error of 0.3 %
    (development random:1113). The forward and the backward pair, two stretches of wall,
    are the samples: the error claimed covers the error made; with one pair the heading
    cannot be checked and the routine refuses."""
    theta1, s_x, delta = math.radians(0.95), 1.0233, -OBLIQUE_RAD
    oblique = _oblique_legs(theta1, s_x, delta)
    got = _one_angle(_parallel_legs(theta1, s_x), oblique)
    assert got[0] == pytest.approx(theta1, abs=1e-8)
    assert got[1] == pytest.approx(s_x, rel=1e-7)
    assert got[2] < 1e-6  # plain both ways, noise-free: nothing to doubt
    for step in (0.024, -0.012, 0.006):
        t1, s, se = _one_angle(_parallel_legs(theta1, s_x, (0.0, step)), oblique)
        assert abs(s - s_x) > 0.004  # the step's pull on the heading is real ...
        assert abs(s - s_x) <= 2.2 * se  # ... and within the error claimed
        assert s == pytest.approx(_forward_scale(t1, oblique), rel=1e-12)
    with pytest.raises(CalibrationError, match="one stretch of wall only"):
        _one_angle(_parallel_legs(theta1, s_x)[2:], oblique)


def test_the_routine_refuses_a_spot_where_its_heading_to_the_wall_cannot_be_checked() -> None:
    """One oblique angle meets a door or recess, and one parallel pair's far end too: on
    development random:1113's start the one plain pair put the heading 2 deg off (the
    forward scale 3.6 % off, the smoothed maps 0.85 m off), and the routine learnt to say
    so instead (1113 now drives on to a second spot and calibrates there, 0.49 % off).
    random:1133 is such a spot at its second spot too."""
    with pytest.raises(CalibrationError, match="one stretch of wall only"):
        calibrate_simulated("random:1133", 1133, "realistic")

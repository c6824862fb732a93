"""The factor-graph smoother: odometry calibration, walls, loop closure, headings, sources."""

from __future__ import annotations

import itertools
import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import K, L, X

from drivers.omnidrive import PRESETS
from server.core.estimation.smoother import (
    Keyframe,
    Smoother,
    SmootherError,
    _odometry_error,
    compose,
    inverse,
)
from server.core.estimation.smoother_sources import (
    HeadingSource,
    WallLineSource,
    _heading_error,
    _points_error,
    _same_line_error,
    _scale_error,
    _square_error,
    _Walls,
    make_smoother,
)
from server.core.kinematics import wrap_angle
from server.core.params import FilterParams, SlamParams, SmootherParams
from server.sim.synthetic_corridor import drifting_increments, drive, observations

DRIVE = PRESETS["robotino2"]
SPEED = 0.4  # [m/s], so that the 0.02 m steps of drive() are 0.05 s apart
CORRIDOR = np.array(
    [[-1.0, 1.0, 21.0, 1.0], [-1.0, -1.0, 21.0, -1.0], [21.0, -1.0, 21.0, 1.0]],
)
TWO_PASS = [("forward", 20.0), ("turn", math.pi), ("forward", 20.0)]


def _loop_walls() -> np.ndarray:
    outer = [(-1, -1), (15, -1), (15, 11), (-1, 11)]
    inner = [(1, 1), (13, 1), (13, 9), (1, 9)]
    return np.array(
        [[*ring[i], *ring[(i + 1) % 4]] for ring in (outer, inner) for i in range(4)], dtype=float
    )


def _odometry(poses: np.ndarray, **drift) -> np.ndarray:
    """Dead reckoning of drifting increments (robot frame, mid-point heading)."""
    out = [np.zeros(3)]
    for dx, dy, dth in drifting_increments(poses, **drift):
        x, y, th = out[-1]
        m = th + 0.5 * dth
        c, s = math.cos(m), math.sin(m)
        out.append(np.array([x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(th + dth)]))
    return np.array(out)


def _times(poses: np.ndarray) -> np.ndarray:
    """One time per pose: 0.02 m or 0.03 rad steps at SPEED, 0.05 s each."""
    return np.arange(len(poses)) * 0.05


def _smooth(poses, walls, smoother=None, walls_on=True, heading=None, **drift):
    """Feed odometry and wall-base points of a synthetic run; returns the smoother, times."""
    sm = smoother or make_smoother(SmootherParams(), FilterParams(), DRIVE)
    odo = _odometry(poses, **drift)
    obs = observations(poses, walls)
    t = _times(poses)
    for k in range(len(poses)):
        sm.add_odometry(float(t[k]), tuple(odo[k]))
        if walls_on:
            for p, side in zip(*obs[k], strict=True):
                sm.observe("walls", float(t[k]), (p, int(side)))
        if heading is not None:
            sm.observe("heading", float(t[k]), float(heading[k]))
    sm.flush()
    return sm, t


def _lateral_and_heading(sm: Smoother, t: np.ndarray, poses: np.ndarray) -> tuple[float, float]:
    est = sm.poses_at(t)
    lat = np.abs(est[:, 1] - poses[:, 1])
    head = np.abs(wrap_angle(est[:, 2] - poses[:, 2]))
    return float(lat.max()), float(head.max())


def test_one_pose_composes_to_the_bits_of_the_array_path_and_to_gtsam():
    rng = np.random.default_rng(11)
    a = rng.uniform(-30.0, 30.0, (2000, 3))
    b = rng.uniform(-30.0, 30.0, (2000, 3))
    a[:, 2] = rng.uniform(-4.0, 4.0, 2000)  # headings beyond +-pi, wrapped on the way
    b[:, 2] = rng.uniform(-4.0, 4.0, 2000)
    rows, inv = compose(a, b), inverse(a)
    for i in range(len(a)):  # the scalar path, one pose at a time: the same bits
        assert compose(a[i], b[i]).tobytes() == rows[i].tobytes()
        assert inverse(a[i]).tobytes() == inv[i].tobytes()
    for i in range(0, len(a), 97):  # and the group's operations (gtsam's Pose2)
        pa, pb = gtsam.Pose2(*a[i]), gtsam.Pose2(*b[i])
        ab, ai = pa.compose(pb), pa.inverse()
        assert compose(a[i], b[i]) == pytest.approx([ab.x(), ab.y(), ab.theta()], abs=1e-9)
        assert inverse(a[i])[:2] == pytest.approx([ai.x(), ai.y()], abs=1e-9)
        assert wrap_angle(inverse(a[i])[2] - ai.theta()) == pytest.approx(0.0, abs=1e-12)


def _point_error(q: np.ndarray):
    """One wall point's plain error ``w . n(alpha) - rho`` and its Jacobians (the module
    docstring's formulas), the reference :func:`_points_error` is checked against."""
    qx, qy = float(q[0]), float(q[1])

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> np.ndarray:
        pose, (rho, a) = v.atPose2(this.keys()[0]), v.atPoint2(this.keys()[1])
        c, s = math.cos(pose.theta()), math.sin(pose.theta())
        wx, wy = pose.x() + c * qx - s * qy, pose.y() + s * qx + c * qy
        if H is not None:
            cr, sr = math.cos(a - pose.theta()), math.sin(a - pose.theta())
            H[0] = np.array([[cr, sr, sr * qx - cr * qy]])
            H[1] = np.array([[-1.0, -wx * math.sin(a) + wy * math.cos(a)]])
        return np.array([wx * math.cos(a) + wy * math.sin(a) - rho])

    return error


def test_one_factor_of_a_walls_points_is_the_points_own_robust_factors():
    # per point behind gtsam's own Cauchy, or all of them in one factor: the same error
    # (what Levenberg-Marquardt compares) and the same linear system (what iSAM2 solves)
    rng = np.random.default_rng(5)
    sigma, k = 0.01, 2.0
    cauchy = gtsam.noiseModel.Robust.Create(
        gtsam.noiseModel.mEstimator.Cauchy.Create(k), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    )
    for n in (1, 2, 7, 30):
        v = gtsam.Values()
        pose = rng.normal(size=3)
        rho, a = rng.uniform(0.5, 3.0), rng.uniform(-math.pi, math.pi)
        v.insert(X(0), gtsam.Pose2(*pose))
        v.insert(L(0), np.array([rho, a]))
        # points on the line, then off it by 0 to 30 s.d. (a recess, a person)
        along = rng.uniform(-3.0, 3.0, n)
        world = rho * np.array([math.cos(a), math.sin(a)]) + np.outer(
            along, [-math.sin(a), math.cos(a)]
        )
        world += np.outer(rng.uniform(-30.0, 30.0, n) * sigma, [math.cos(a), math.sin(a)])
        q = compose(inverse(pose), np.column_stack([world, np.zeros(n)]))[:, :2]
        each = gtsam.NonlinearFactorGraph()
        for qi in q:
            each.add(gtsam.CustomFactor(cauchy, [X(0), L(0)], _point_error(qi)))
        one = gtsam.NonlinearFactorGraph()
        one.add(
            gtsam.CustomFactor(
                gtsam.noiseModel.Unit.Create(n), [X(0), L(0)], _points_error(q, sigma, k)
            )
        )
        assert one.error(v) == pytest.approx(each.error(v), rel=1e-12)
        (h1, g1), (h2, g2) = each.linearize(v).hessian(), one.linearize(v).hessian()
        np.testing.assert_allclose(h2, h1, rtol=1e-12, atol=1e-9 * np.abs(h1).max())
        np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-9 * np.abs(g1).max())


def test_factor_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(3)
    dims = {X(0): 3, X(1): 3, K(0): 3, L(0): 2, L(1): 2}
    for _ in range(3):
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose2(*rng.normal(size=3)))
        v.insert(X(1), gtsam.Pose2(*rng.normal(size=3)))
        v.insert(K(0), rng.normal(scale=0.02, size=3))
        v.insert(L(0), rng.normal(size=2))
        v.insert(L(1), rng.normal(size=2))
        cases = (
            (_odometry_error(rng.normal(size=3), 0.3), [X(0), X(1), K(0)], 3),
            (_point_error(rng.normal(size=2)), [X(0), L(0)], 1),
            (_heading_error(0.2), [X(1)], 1),
            (_scale_error(0.02), [K(0)], 1),
            (_same_line_error, [L(0), L(1)], 2),
            (_square_error(math.pi / 2), [L(0), L(1)], 1),
        )
        for f, keys, m in cases:
            fac = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, f)
            analytic = fac.linearize(v).jacobian()[0]
            e0 = f(fac, v, None)
            cols = []
            for key in keys:
                for i in range(dims[key]):
                    dv = gtsam.VectorValues()
                    for kk in keys:
                        vec = np.zeros(dims[kk])
                        if kk == key:
                            vec[i] = 1e-7
                        dv.insert(kk, vec)
                    cols.append((f(fac, v.retract(dv), None) - e0) / 1e-7)
            assert np.column_stack(cols) == pytest.approx(analytic, abs=1e-5)


def test_two_pass_corridor_walls_take_out_the_odometry_drift_and_calibrate_it():
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    odo = _odometry(poses)
    assert np.abs(odo[:, 1] - poses[:, 1]).max() > 0.4  # the seed's kind of drift
    sm, t = _smooth(poses, CORRIDOR)
    lat, head = _lateral_and_heading(sm, t, poses)
    # what remains is the heading random walk of the first metres (0.5 mrad per 2 cm step,
    # some 3 mrad over the first metre), which turns the first walls and everything after
    # them: 2-3 mrad over 20 m
    assert lat < 0.05
    assert head < math.radians(0.5)
    walls = sm.sources["walls"]
    assert isinstance(walls, WallLineSource)
    est = walls.walls(sm)
    side = est[est[:, 4] > 100]  # the two long walls (the end wall is seen while turning)
    assert sorted(side[:, 0] * np.sin(side[:, 1])) == pytest.approx([-1.0, 1.0], abs=0.01)
    assert len(side) == 2  # the return pass re-observed them, it did not start new ones
    kappa, turn, _ = sm.calibration
    assert kappa == pytest.approx(-0.001, abs=0.0005)  # heading_bias_per_m, undone
    # turns over-counted 0.5 %: one half turn shows it, roughly
    assert turn == pytest.approx(1 / 1.005 - 1, abs=0.003)
    assert sm.stats.late == 0


def _optimum_gap(sm: Smoother) -> tuple[float, float]:
    """The error of the smoother's graph at its estimate, and at the Levenberg-Marquardt
    optimum reached from there."""
    graph = sm.isam.getFactorsUnsafe()
    est = sm.isam.calculateEstimate()
    return graph.error(est), graph.error(gtsam.LevenbergMarquardtOptimizer(graph, est).optimize())


def test_a_run_ends_at_the_graph_s_optimum_not_where_isam2_stopped():
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    sm, _ = _smooth(poses, CORRIDOR)
    # iSAM2 alone stops some 8 % above the optimum here (its Cauchy weights are those of
    # the linearization point it last moved far enough from): the end of the run solves
    # the whole graph
    assert sm.stats.batch_solves == 1
    at, best = _optimum_gap(sm)
    assert at == pytest.approx(best, rel=1e-4)


def test_a_batch_solve_every_few_metres_keeps_the_live_estimate_at_the_optimum():
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    sm = make_smoother(SmootherParams(batch_interval_m=4.0), FilterParams(), DRIVE)
    odo = _odometry(poses)
    obs = observations(poses, CORRIDOR)
    t = _times(poses)
    gaps = []
    for k in range(len(poses)):
        solves = sm.stats.batch_solves
        sm.add_odometry(float(t[k]), tuple(odo[k]))
        for p, side in zip(*obs[k], strict=True):
            sm.observe("walls", float(t[k]), (p, int(side)))
        if sm.stats.batch_solves > solves and k > len(poses) // 2:
            gaps.append(_optimum_gap(sm))
    # 40 m driven: a solve after every 4 m, at 4, 8, ..., 36 m (the turn on the spot adds
    # no distance; the last keyframe comes just short of 40 m)
    assert sm.stats.batch_solves == 9
    assert gaps
    for at, best in gaps:  # mid-run, right after a solve: at the optimum of the graph so far
        assert at == pytest.approx(best, rel=1e-4)


def test_isam2_relinearizes_as_the_parameters_say_also_once_rebuilt():
    params = SmootherParams(relinearize_skip=3, relinearize_threshold=0.05)
    sm = make_smoother(params, FilterParams(), DRIVE)
    assert sm.isam.params().relinearizeSkip == 3
    sm, _ = _smooth(drive((0.0, 0.0, 0.0), [("forward", 3.0)]), CORRIDOR, smoother=sm)
    assert sm.stats.batch_solves == 1  # iSAM2 was rebuilt at the optimum
    assert sm.isam.params().relinearizeSkip == 3
    assert SmootherParams().relinearize_skip == 10  # gtsam's default


def test_a_loop_closes_where_odometry_does_not():
    legs = []
    for length in (14.0, 10.0, 14.0, 10.0):
        legs += [("forward", length), ("turn", math.pi / 2)]
    poses = drive((0.0, 0.0, 0.0), [*legs, ("forward", 6.0)])
    lap = len(drive((0.0, 0.0, 0.0), legs)) - 1  # back at the start pose
    odo = _odometry(poses)
    assert np.hypot(*(odo[lap, :2] - poses[lap, :2])) > 0.4
    sm, t = _smooth(poses, _loop_walls())
    est = sm.poses_at(t)
    assert np.hypot(*(est[lap, :2] - poses[lap, :2])) < 0.05
    # the start's walls, seen again, pull the whole lap: no pose of it is far off (along
    # the track the 1 % length scale remains where side walls cannot see it)
    assert np.abs(est[:, :2] - poses[:, :2]).max() < 0.25
    assert sm.stats.loop_closures >= 1
    assert sm.sources["walls"].n_walls <= 12  # 8 walls (a few short ones at the corners)


def _smooth_walls_seen_between_turns(
    params: SmootherParams, poses: np.ndarray, odo: np.ndarray, walls: np.ndarray
) -> tuple[Smoother, np.ndarray]:
    """A smoother fed odometry ``odo`` along ``poses`` and the points of ``walls`` each
    pose sees, except while turning on the spot; and the poses' times."""
    obs = observations(poses, walls)
    t = _times(poses)
    turning = np.r_[False, np.abs(np.diff(poses[:, 2])) > 1e-9]
    sm = make_smoother(params, FilterParams(), DRIVE)
    for k in range(len(poses)):
        sm.add_odometry(float(t[k]), tuple(odo[k]))
        if not turning[k]:
            for p, side in zip(*obs[k], strict=True):
                sm.observe("walls", float(t[k]), (p, int(side)))
    sm.flush()
    return sm, t


def test_a_loop_closes_when_the_lap_drifted_past_the_association_gates():
    # no wall is seen while turning, so only the odometry carries the heading round the
    # corners, 1.5 % over-counted: 5 deg and 0.8 m off when the start's walls come back,
    # beyond the segment gates (assoc_offset_m); the wall they start is the old one
    legs = []
    for length in (14.0, 10.0, 14.0, 10.0):
        legs += [("forward", length), ("turn", math.pi / 2)]
    poses = drive((0.0, 0.0, 0.0), [*legs, ("forward", 6.0)])
    lap = len(drive((0.0, 0.0, 0.0), legs)) - 1
    odo = _odometry(poses, turn_scale=1.015)
    sm, t = _smooth_walls_seen_between_turns(SmootherParams(), poses, odo, _loop_walls())
    assert np.hypot(*(odo[lap, :2] - poses[lap, :2])) > 1.0
    assert sm.stats.loop_closures >= 1
    est = sm.poses_at(t)
    assert np.hypot(*(est[lap, :2] - poses[lap, :2])) < 0.15  # 0.77 m without the tie
    assert np.abs(wrap_angle(est[:, 2] - poses[:, 2])).max() < math.radians(1.5)  # 5 deg
    _, turn, _ = sm.calibration
    assert turn == pytest.approx(1 / 1.015 - 1, abs=0.004)  # learnt from the closed loop


def test_a_lap_s_wall_is_tied_to_the_wall_it_comes_back_to_not_to_a_door_recess():
    # The robot starts half-way along the south corridor, beside a door 0.13 m deep in the
    # outer wall (x -0.25..0.5), so the first pass sees the door, then the wall from x 0.5.
    # The lap comes back along the outer wall from behind the start (x < -0.25, unseen
    # before): the door is the first old line within loop_gap_m of it, but half a metre of
    # recess is no anchor for a loop.
    walls = _loop_walls() - [7.0, 0.0, 7.0, 0.0]
    outer = np.flatnonzero((walls[:, 1] == -1.0) & (walls[:, 3] == -1.0))
    pieces = [[-8.0, -1.0, -0.25, -1.0], [-0.25, -1.13, 0.5, -1.13], [0.5, -1.0, 8.0, -1.0]]
    walls = np.vstack([np.delete(walls, outer, axis=0), pieces])
    legs = [("forward", 7.0)]
    for length in (10.0, 14.0, 10.0):
        legs += [("turn", math.pi / 2), ("forward", length)]
    legs += [("turn", math.pi / 2), ("forward", 7.0)]
    poses = drive((0.0, 0.0, 0.0), [*legs, ("forward", 4.0)])
    sm, _ = _smooth(poses, walls)
    src = sm.sources["walls"]
    est, twin = src.walls(sm), src._walls.twin
    ties = {j: i for j, i in enumerate(twin) if i >= 0}
    outer_side = [i for i in ties.values() if est[i, 0] * math.sin(est[i, 1]) < 0]
    assert len(outer_side) == 1
    i = outer_side[0]
    assert est[i, 0] * math.sin(est[i, 1]) == pytest.approx(-1.0, abs=0.01)  # not -1.13
    assert est[i, 3] - est[i, 2] > 7.0  # the wall from x 0.5 to 8


def test_a_wall_seen_again_directly_still_counts_as_unseen_when_the_lap_s_wall_began():
    # The start's wall, last seen 5 m into the run, the lap's new wall begun at 20 m; at
    # 30 m the start's wall is met again directly (development random:1012: the new wall,
    # tilted by the lap's drift, had not passed the tie's gates yet). It went unseen from
    # 5 to 30 m, so the new wall may still be tied to it; a wall begun after 30 m may not.
    w = _Walls(seen_at_m=[5.0], gap_m=[(-math.inf, -math.inf)])
    assert w.unseen_before(0, 20.0, 10.0)
    assert not w.unseen_before(0, 12.0, 10.0)  # only 7 m unseen when it began
    w.gap_m[0], w.seen_at_m[0] = (5.0, 30.0), 31.0  # what _observed keeps
    assert w.unseen_before(0, 20.0, 10.0)
    assert not w.unseen_before(0, 35.0, 10.0)
    assert not w.unseen_before(0, 12.0, 10.0)


def test_points_of_a_recess_do_not_pull_the_wall():
    # a 0.13 m deep, 1 m wide door recess every 3 m in the left wall
    left = []
    for x0 in np.arange(-1.0, 21.0, 3.0):
        left += [[x0, 1.0, x0 + 2.0, 1.0], [x0 + 2.0, 1.13, x0 + 3.0, 1.13]]
    walls = np.vstack([np.array(left), CORRIDOR[1:]])
    poses = drive((0.0, 0.0, 0.0), [("forward", 20.0)])
    sm, t = _smooth(poses, walls)
    est = sm.sources["walls"].walls(sm)
    left = est[np.argmax(est[:, 4] * (est[:, 0] * np.sin(est[:, 1]) > 0))]
    # the recess points (a fifth of the wall's) are dozens of s.d. off: the wall stays put
    assert left[0] * math.sin(left[1]) == pytest.approx(1.0, abs=0.005)
    lat, _ = _lateral_and_heading(sm, t, poses)
    assert lat < 0.05


def test_a_wall_begun_on_a_door_recess_is_not_fused_with_the_wall_beside_it():
    # The left wall begins with a door 0.13 m deep (x -1..1) and runs on; the right wall
    # ends after 3 m (a hall opens), so past it only the left wall holds the heading.
    # Fused with the door's line (within assoc_offset_m), the wall's points tilted it by
    # 3 degrees and the poses with it (0.8 m off at the far end).
    walls = np.array([[-1.0, 1.13, 1.0, 1.13], [1.0, 1.0, 21.0, 1.0], [-1.0, -1.0, 3.0, -1.0]])
    poses = drive((0.0, 0.0, 0.0), [("forward", 20.0)])
    sm, t = _smooth(poses, walls)
    est = sm.sources["walls"].walls(sm)
    main = est[np.argmax(est[:, 4])]
    assert main[0] * math.sin(main[1]) == pytest.approx(1.0, abs=0.005)
    assert main[3] - main[2] > 18.0
    door = est[np.argmin(np.abs(est[:, 0] * np.sin(est[:, 1]) - 1.13))]
    assert door[0] * math.sin(door[1]) == pytest.approx(1.13, abs=0.01)
    lat, head = _lateral_and_heading(sm, t, poses)
    assert lat < 0.06  # 0.033 m without the door (the corridor's direction gauge)
    assert head < math.radians(0.6)


def _bend(turn: float, square_sigma_deg: float) -> tuple[Smoother, np.ndarray, np.ndarray]:
    """14 m, a turn of ``turn`` [rad] (left), 10 m along a 2 m wide corridor; the odometry
    over-counts turns by 2 % (no heading random walk) and no wall is seen while turning."""
    poses = drive((0.0, 0.0, 0.0), [("forward", 14.0), ("turn", turn), ("forward", 10.0)])
    d = np.array([math.cos(turn), math.sin(turn)])
    n = np.array([-d[1], d[0]])
    corner = np.array([14.0, 0.0])
    second = [[*(corner + s * n - 1.5 * d), *(corner + s * n + 11 * d)] for s in (1.0, -1.0)]
    walls = np.array([[-1.0, 1.0, 13.0, 1.0], [-1.0, -1.0, 15.0, -1.0], *second])
    odo = _odometry(poses, turn_scale=1.02, heading_noise=0.0)
    params = SmootherParams(square_sigma_deg=square_sigma_deg)
    sm, t = _smooth_walls_seen_between_turns(params, poses, odo, walls)
    return sm, t, poses


def _wall_ties(sm: Smoother) -> int:
    """Factors between two walls in the smoother's graph."""
    graph = sm.isam.getFactorsUnsafe()
    return sum(
        1
        for i in range(graph.size())
        if graph.at(i) is not None
        and len(keys := graph.at(i).keys()) == 2
        and all(gtsam.Symbol(key).chr() == ord("l") for key in keys)
    )


def test_walls_at_right_angles_carry_the_heading_round_a_corner():
    # the corner's 90 deg turn is 1.8 deg too much in the odometry, and nothing of the
    # second corridor was seen before: only the first walls' direction can tell
    for sigma, most in ((0.0, None), (0.3, 0.3)):
        sm, t, poses = _bend(math.pi / 2, sigma)
        head = np.abs(wrap_angle(sm.poses_at(t)[:, 2] - poses[:, 2]))
        second = poses[:, 1] > 2.0
        if most is None:
            assert head[second].min() > math.radians(1.0)
            assert _wall_ties(sm) == 0
        else:
            assert head[second].max() < math.radians(most)
            assert _wall_ties(sm) >= 3  # the other side and the second corridor's walls


def test_a_wall_off_the_right_angles_is_left_free():
    # a 30 deg bend: the second corridor's walls are 30 deg off, beyond square_gate_deg
    tied, t, _ = _bend(math.pi / 6, 0.3)
    assert _wall_ties(tied) == 1  # the first corridor's other wall only
    free, _, _ = _bend(math.pi / 6, 0.0)
    assert _wall_ties(free) == 0
    # the second corridor's walls keep their 30 deg: the poses are those of no tie
    assert np.abs(wrap_angle(tied.poses_at(t)[:, 2] - free.poses_at(t)[:, 2])).max() < 1e-3
    walls = tied.sources["walls"].walls(tied)
    assert np.degrees(walls[2:, 1]) == pytest.approx([120.0, -60.0], abs=0.5)


def test_headings_bound_the_drift_where_no_wall_is_seen():
    poses = drive((0.0, 0.0, 0.0), [("forward", 20.0)])
    rng = np.random.default_rng(5)
    heading = poses[:, 2] + rng.normal(0.0, math.radians(5.0), len(poses))
    drift = {"heading_bias_per_m": 0.004}
    odo = _odometry(poses, **drift)
    # a NorthStar without the bias field: trusted more than the default's 30 deg per metre
    sm = make_smoother(SmootherParams(heading_sigma_deg=5.0), FilterParams(), DRIVE)
    sm, t = _smooth(poses, CORRIDOR, smoother=sm, walls_on=False, heading=heading, **drift)
    est = sm.poses_at(t)
    err_odo = np.abs(wrap_angle(odo[:, 2] - poses[:, 2]))[-1]
    err = np.abs(wrap_angle(est[:, 2] - poses[:, 2]))[-1]
    assert err_odo > math.radians(2.5)
    assert err < 0.5 * err_odo
    assert sm.stats.factors["heading"] > 50


class _PositionFixes:
    """A test source: absolute (x, y) fixes [m] as priors on the keyframe's position."""

    name = "fixes"

    def __init__(self) -> None:
        self.fixes: dict[int, list[np.ndarray]] = {}

    def add(self, k: int, relative: np.ndarray, t: float, measurement) -> None:
        # the fix at t, moved back to the keyframe by the odometry motion since it (the
        # test's route runs along +x at heading 0, so the motion is the world's too)
        self.fixes.setdefault(k, []).append(np.asarray(measurement) - relative[:2])

    def close(self, frame: Keyframe, smoother, graph, values) -> None:
        for xy in self.fixes.pop(frame.k, []):
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 1e3]))
            graph.add(gtsam.PriorFactorPose2(frame.key, gtsam.Pose2(*xy, 0.0), noise))


def test_a_new_source_plugs_in_as_factors_without_touching_the_rest():
    params, ekf = SmootherParams(), FilterParams()
    sm = Smoother(params, ekf, DRIVE, [HeadingSource(params, ekf)])
    fixes = sm.add_source(_PositionFixes())
    with pytest.raises(SmootherError, match="already registered"):
        sm.add_source(_PositionFixes())
    with pytest.raises(SmootherError, match="no smoother source named 'walls'"):
        sm.observe("walls", 0.0, None)
    assert sm.observe("fixes", 0.0, (0.0, 0.0)) is False  # before the first keyframe
    assert sm.stats.early == 1
    poses = drive((0.0, 0.0, 0.0), [("forward", 10.0)])
    odo = _odometry(poses, length_scale=1.05)  # the odometry over-counts distance by 5 %
    t = _times(poses)
    for k in range(len(poses)):
        sm.add_odometry(float(t[k]), tuple(odo[k]))
        if k % 50 == 0:
            assert sm.observe("fixes", float(t[k]), tuple(poses[k, :2]))
    sm.flush()
    assert not fixes.fixes  # every keyframe closed
    assert sm.stats.factors["fixes"] == len(range(0, len(poses), 50))
    est = sm.poses_at(t)
    assert abs(odo[-1, 0] - poses[-1, 0]) > 0.4
    assert np.abs(est[:, 0] - poses[:, 0]).max() < 0.05
    # a measurement of a closed keyframe is refused and counted
    assert sm.observe("fixes", float(t[0]), (0.0, 0.0)) is False
    assert sm.stats.late == 1


def test_bad_input_is_refused():
    sm = make_smoother(SmootherParams(), FilterParams(), DRIVE)
    with pytest.raises(SmootherError, match="finite"):
        sm.add_odometry(0.0, (math.nan, 0.0, 0.0))
    with pytest.raises(SmootherError, match="no keyframe"):
        sm.poses_at(np.array([0.0]))
    sm.add_odometry(0.0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="side code"):
        sm.observe("walls", 0.0, ((0.0, 1.0), 0))
    point = ((0.0, 1.0), 1)
    with pytest.raises(SmootherError, match="'wall'"):  # named before any is handed on
        sm.observe_all(0.0, {"walls": point, "wall": point})
    assert sm.observe_all(0.0, {"walls": point, "edges": (*point, (0.0, 0.0, 0.0))})
    assert not sm.observe_all(-1.0, {"walls": point, "edges": (*point, (0.0, 0.0, 0.0))})
    assert sm.stats.early == 2  # each measurement before the first keyframe counts
    sm.add_odometry(0.0, (1.0, 0.0, 0.0))  # not after the last reading: ignored
    assert len(sm.odometry) == 1
    assert sm.poses_at(np.array([0.0, 5.0])) == pytest.approx(np.zeros((2, 3)), abs=1e-9)


def test_a_northstar_room_visit_rescales_the_whole_run():
    # the odometry over-counts distance by 3 %: the walls of a corridor cannot see it, but a
    # NorthStar room over the first 8 m measures the true distance (its linear map A,
    # an offset and decimetre noise, in a frame rotated by 0.6 rad)
    poses = drive((0.0, 0.0, 0.0), [("forward", 20.0)])
    odo = _odometry(poses, length_scale=1.03)
    t = _times(poses)
    a = np.array(SlamParams().northstar_xy_map).reshape(2, 2)
    c, s = math.cos(0.6), math.sin(0.6)
    room = poses[:, :2] @ np.array([[c, -s], [s, c]])  # R(-0.6) applied to each row
    rng = np.random.default_rng(2)
    ns = room @ a.T + np.array([0.3, -0.1]) + rng.normal(0.0, 0.1, room.shape)
    obs = observations(poses, CORRIDOR)
    results = {}
    for source_on in (False, True):
        sm = make_smoother(
            SmootherParams(distance_scale_std=0.03),
            FilterParams(),
            DRIVE,
            SlamParams(distance_scale_std=0.03),
        )
        driven = 0.0
        for k in range(len(poses)):
            sm.add_odometry(float(t[k]), tuple(odo[k]))
            if k:
                driven += float(np.hypot(*(odo[k, :2] - odo[k - 1, :2])))
            for p, side in zip(*obs[k], strict=True):
                sm.observe("walls", float(t[k]), (p, int(side)))
            if source_on:
                xy = tuple(ns[k]) if poses[k, 0] <= 8.0 else None
                sm.observe("northstar_xy", float(t[k]), (xy, tuple(odo[k, :2]), driven))
        sm.flush()
        results[source_on] = (sm.calibration[2], abs(sm.poses_at(t[-1:])[0, 0] - poses[-1, 0]))
    assert results[False][1] > 0.5  # the stretch stays: 3 % of 20 m
    scale, err = results[True]
    assert scale == pytest.approx(1.0 / 1.03 - 1.0, abs=0.004)
    assert err < 0.1


class _IllPosed:
    """A test source: at keyframe ``at`` a new (x, y) variable of which only x is measured,
    so the linear system has no unique solution there (gtsam raises)."""

    name = "ill_posed"

    def __init__(self, at: int) -> None:
        self.at = at

    def add(self, k: int, relative: np.ndarray, t: float, measurement) -> None:
        pass

    def close(self, frame: Keyframe, smoother, graph, values) -> None:
        if frame.k != self.at:
            return

        def error(this, v, H):
            if H is not None:
                H[0] = np.array([[1.0, 0.0]])
            return np.array([v.atPoint2(this.keys()[0])[0] - 1.0])

        values.insert(L(900), np.zeros(2))
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 0.1), [L(900)], error))


def test_an_update_gtsam_refuses_drops_its_source_factors_and_the_run_goes_on():
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    walls = CORRIDOR
    plain, t = _smooth(poses, walls)
    params, ekf = SmootherParams(), FilterParams()
    sm = make_smoother(params, ekf, DRIVE)
    sm.add_source(_IllPosed(at=5))
    sm, _ = _smooth(poses, walls, smoother=sm)
    assert sm.stats.failed_updates == 1
    # that update's factors went (the bad one and the keyframe's wall points), no more
    assert 1 < sm.stats.dropped_factors < 0.02 * sm.stats.factors["walls"]
    assert "Indeterminant" in sm.stats.last_failure or "Indeterminate" in sm.stats.last_failure
    # every keyframe, odometry factor and wall stood: the run is the same as without the
    # refused factor, and the walls still take out the lateral drift
    assert sm.n_keyframes == plain.n_keyframes
    diff = sm.poses_at(t) - plain.poses_at(t)
    diff[:, 2] = wrap_angle(diff[:, 2])
    assert np.abs(diff).max() < 2e-3
    assert _lateral_and_heading(sm, t, poses)[0] < 0.05
    assert sm.calibration == pytest.approx(plain.calibration, abs=1e-4)
    assert sm.stats.factorization == "CHOLESKY"  # its rebuild stood: nothing else changed


def test_a_long_way_of_odometry_and_headings_alone_switches_to_qr_and_the_run_goes_on():
    """140 m straight at 1 m/s with no wall and no NorthStar position (a hall the laser
    does not span): only the calibration variable's prior is left of its information, and
    Cholesky refuses the update at keyframe 405 and then the rebuild of what stood (which
    raised out of the pipeline before); QR rebuilds it and the smoother keeps it."""
    sm = make_smoother(SmootherParams(), FilterParams(), DRIVE, SlamParams())
    times = np.arange(1400) * 0.1
    for t in times:
        sm.add_odometry(float(t), (float(t), 0.0, 0.0))
        sm.observe("heading", float(t), 0.0)
    sm.flush()
    assert sm.stats.failed_updates == 1 and sm.stats.factorization == "QR"
    assert sm.n_keyframes == 467  # a keyframe every 0.3 m (0.25 m reached at 0.1 m steps)
    # the run went on to its end, true to the noise-free input
    poses = sm.poses_at(times)
    assert np.abs(poses[:, 0] - times).max() < 1e-6
    assert np.abs(poses[:, 1:]).max() < 1e-6
    assert sm.stats.batch_solves == 0  # nothing to lower: the estimate is already exact


def _odometry_covariances(sm: Smoother) -> list[np.ndarray]:
    """The covariance of every odometry factor (three keys: two poses and the
    calibration), in the order of the keyframes."""
    graph = sm.isam.getFactorsUnsafe()
    out = []
    for i in range(graph.size()):
        if graph.exists(i) and len(graph.at(i).keys()) == 3:
            r = graph.at(i).noiseModel().R()
            out.append(np.linalg.inv(r.T @ r))
    return out


def test_slip_in_turns_widens_the_translation_of_turning_keyframes_only():
    """Each odometry factor's translation variance grows by (turn_slip_m_per_rad x the
    turn between its keyframes)^2; a keyframe driven straight keeps the wheel noise."""
    poses = drive((0.0, 0.0, 0.0), [("forward", 1.0), ("turn", math.pi / 2), ("forward", 1.0)])
    t = np.arange(len(poses)) * 0.05
    covs = {}
    for c in (0.0, 0.02):
        sm = make_smoother(SmootherParams(turn_slip_m_per_rad=c), FilterParams(), DRIVE)
        for k in range(len(poses)):
            sm.add_odometry(float(t[k]), tuple(poses[k]))
        sm.flush()
        covs[c] = _odometry_covariances(sm)
    assert len(covs[0.0]) == len(covs[0.02]) == sm.n_keyframes - 1
    kf_t = sm.corrections().array[:, 0]
    steps = np.abs(wrap_angle(np.diff(poses[:, 2])))
    turned = [steps[(t[1:] > a) & (t[1:] <= b)].sum() for a, b in itertools.pairwise(kf_t)]
    assert sum(x > 0 for x in turned) >= 6  # 90 degrees in keyframes of at most 15
    for plain, slip, turn in zip(covs[0.0], covs[0.02], turned, strict=True):
        extra = slip - plain
        np.testing.assert_allclose(
            extra, np.diag([(0.02 * turn) ** 2] * 2 + [0.0]), rtol=1e-6, atol=1e-12
        )

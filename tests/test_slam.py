"""EKF-SLAM with wall lines: drift correction, loop, covariance health, interface parity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.omnidrive import PRESETS
from server.core.estimation.ekf import PoseEKF
from server.core.estimation.slam import (
    _FEW_WALLS,
    S_FWD,
    WALL_OFFSET,
    SlamError,
    WallSlamEKF,
    relative_to,
)
from server.core.landmarks.detection import detect
from server.core.landmarks.wall_base import LEFT, RIGHT, WallBaseSequences
from server.core.params import FilterParams, LandmarkParams, SlamParams
from server.sim.landmark_eval import evaluate_landmarks
from server.sim.synthetic_corridor import drifting_increments, drive, observations

DRIVE = PRESETS["robotino2"]
DT = 0.1
#: A straight corridor 2 m wide, 22 m long, closed at both ends.
CORRIDOR = np.array(
    [
        [-1.0, 1.0, 21.0, 1.0],
        [-1.0, -1.0, 21.0, -1.0],
        [21.0, -1.0, 21.0, 1.0],
        [-1.0, -1.0, -1.0, 1.0],
    ]
)
TWO_PASS = [("forward", 20.0), ("turn", math.pi), ("forward", 20.0)]
#: The NorthStar's distances in use (off by default: README).
SCALE_ON = SlamParams(distance_scale_std=0.03)


def _loop_walls() -> np.ndarray:
    outer = [(-1, -1), (15, -1), (15, 11), (-1, 11)]
    inner = [(1, 1), (13, 1), (13, 9), (1, 9)]
    return np.array(
        [[*ring[i], *ring[(i + 1) % 4]] for ring in (outer, inner) for i in range(4)], dtype=float
    )


def _run(poses, walls, use_walls=True, slam=None, params=None, **drift):
    """Dead-reckon drifting odometry (``drift``: :func:`drifting_increments` arguments)
    through the filter; returns estimates (N x 3), filter."""
    ekf = WallSlamEKF(params or FilterParams(mode="slam"), DRIVE, slam=slam)
    obs = observations(poses, walls)
    est = [ekf.state]
    for k, inc in enumerate(drifting_increments(poses, **drift), start=1):
        ekf.predict(DRIVE.body_to_wheels(inc / DT), DT)
        if use_walls and len(obs[k][1]):
            ekf.observe_wall_base(*obs[k])
        est.append(ekf.state)
    return np.array(est), ekf


def _placed(poses: np.ndarray, obs: list[tuple[np.ndarray, np.ndarray]]) -> WallBaseSequences:
    """Robot-frame wall-base points (:func:`observations`) moved into the world with the
    estimated ``poses`` (one per scan, 10 Hz), as landmark input."""
    seq = WallBaseSequences()
    for code in (LEFT, RIGHT):
        rows = []
        for k, ((x, y, th), (pts, sides)) in enumerate(zip(poses, obs, strict=True)):
            c, s = math.cos(th), math.sin(th)
            for px, py in pts[sides == code]:
                wx, wy = x + c * px - s * py, y + s * px + c * py
                rows.append((wx, wy, 0.0, math.hypot(px, py), k, k * DT))
        seq.append_points(code, np.array(rows).reshape(-1, 6))
    seq.n_scans = len(poses)
    return seq


def _assert_healthy(ekf: WallSlamEKF) -> None:
    P = ekf.full_covariance
    assert P.shape == (WALL_OFFSET + 2 * ekf.n_walls,) * 2
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-12


def test_two_pass_corridor_slam_removes_the_lateral_drift():
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    odo, _ = _run(poses, CORRIDOR, use_walls=False)
    est, ekf = _run(poses, CORRIDOR)
    lat_odo = np.abs(odo[:, 1] - poses[:, 1])
    lat_slam = np.abs(est[:, 1] - poses[:, 1])
    assert lat_odo.max() > 0.4  # the thesis's kind of drift: 0.5 m at the end of the return
    assert lat_slam.max() < 0.03
    back = poses[:, 2] > 3.0  # the return pass: same wall, other side of the robot
    assert lat_slam[back].max() < 0.03
    heading_err = np.abs(np.angle(np.exp(1j * (est[:, 2] - poses[:, 2]))))
    assert heading_err.max() < 0.02
    # one wall per physical wall: the return pass re-observed the first pass's walls
    assert ekf.n_walls == 3
    side_walls = sorted(w.rho * math.sin(w.alpha) for w in ekf.walls()[:2])
    assert side_walls == pytest.approx([-1.0, 1.0], abs=0.02)
    _assert_healthy(ekf)


def test_loop_closes_where_odometry_does_not():
    legs = []
    for length in (14.0, 10.0, 14.0, 10.0):
        legs += [("forward", length), ("turn", math.pi / 2)]
    poses = drive((0.0, 0.0, 0.0), [*legs, ("forward", 6.0)])
    walls = _loop_walls()
    odo, _ = _run(poses, walls, use_walls=False)
    est, ekf = _run(poses, walls)
    lap = len(drive((0.0, 0.0, 0.0), legs)) - 1  # back at the start pose
    err_odo = np.hypot(*(odo[lap, :2] - poses[lap, :2]))
    err_slam = np.hypot(*(est[lap, :2] - poses[lap, :2]))
    assert err_odo > 0.4
    assert err_slam < 0.15
    assert np.abs(est[lap:, 1] - poses[lap:, 1]).max() < 0.05  # lateral, on the second lap
    assert ekf.n_walls == 8  # every corridor wall once, none duplicated at the corners
    _assert_healthy(ekf)
    # the landmarks as the pipeline finds them: wall-base points placed with the SLAM poses
    lm = detect(_placed(est, observations(poses, walls)), LandmarkParams())
    corners = np.array([(-1, -1), (15, -1), (15, 11), (-1, 11), (1, 1), (13, 1), (13, 9), (1, 9)])
    ev = evaluate_landmarks(lm, walls, corners)
    assert ev["false_corners"] == 0 and ev["missed_corners"] <= 1
    assert ev["wall_angle_error_deg_max"] < 0.5
    # along-track error (the 1 % length scale) is what remains: side walls cannot see it
    assert ev["corner_error_max_m"] < 0.25


def test_walls_that_grow_into_the_first_corridor_s_walls_are_fused_with_them():
    # the robot starts half-way along the south corridor, so the first walls begin there;
    # after the lap the last corner's walls start 6-7 m before them (beyond the
    # re-observation gap) and grow along the corridor into them
    walls = _loop_walls() - [7.0, 0.0, 7.0, 0.0]
    legs = [("forward", 7.0)]
    for length in (10.0, 14.0, 10.0):
        legs += [("turn", math.pi / 2), ("forward", length)]
    legs += [("turn", math.pi / 2), ("forward", 7.0)]
    lap = len(drive((0.0, 0.0, 0.0), legs)) - 1  # back at the start pose
    poses = drive((0.0, 0.0, 0.0), [*legs, ("forward", 4.0)])
    est, ekf = _run(poses, walls)
    assert ekf.n_walls == 8  # every corridor wall once (the old filter kept 10: two twice)
    assert ekf.observation_stats.walls_reobserved == 0  # no line started near a known wall
    assert ekf.observation_stats.walls_merged == 2  # both side walls, as they grew
    south = sorted(
        (w for w in ekf.walls() if abs(math.sin(w.alpha)) > 0.99 and abs(w.rho) < 1.5),
        key=lambda w: w.rho * math.sin(w.alpha),
    )
    # one line each along the whole corridor: the outer wall (y = -1) from x = -8 to 8,
    # the block's face (y = 1) from -6 to 6
    for w, half in zip(south, (8.0, 6.0), strict=True):
        assert sorted([w.start[0], w.end[0]]) == pytest.approx([-half, half], abs=0.15)
    assert np.hypot(*(est[lap, :2] - poses[lap, :2])) < 0.035  # the old filter's: 0.046 m
    _assert_healthy(ekf)


def test_the_heading_drift_before_the_first_wall_is_learnt_and_taken_out_of_the_walls():
    # 5 mrad per metre (the simulated robot's wheel-radius curvature): by the time the first
    # walls span 1 m the heading is ~5 mrad off, and the walls inherit that angle. Walls
    # alone cannot see it (only theta - alpha is observable); the drift state kappa can:
    # the walls measure the drift rate later, and kappa's correlation with the early
    # heading carries the correction back into the walls' angles.
    poses = drive((0.0, 0.0, 0.0), [("forward", 20.0)])
    drift = {"heading_bias_per_m": 0.005, "heading_noise": 0.0001, "length_scale": 1.0}
    results = {}
    for std in (0.0, SlamParams().drift_std, 0.006):
        est, ekf = _run(poses, CORRIDOR, slam=SlamParams(drift_std=std), **drift)
        side = [w for w in ekf.walls() if abs(math.sin(w.alpha)) > 0.9]
        assert len(side) == 2
        angle_err = max(abs(math.cos(w.alpha)) for w in side)  # true walls: alpha = +-90 deg
        results[std] = (angle_err, np.abs(est[:, 1] - poses[:, 1]).max(), ekf)
        _assert_healthy(ekf)
    err0, lat0, ekf0 = results[0.0]
    assert err0 > 0.003  # without kappa the early drift stays baked into the walls
    assert ekf0.full_state[3] == 0.0
    err, lat, ekf = results[SlamParams().drift_std]
    assert err < 0.8 * err0 and lat < 0.85 * lat0
    assert ekf.full_state[3] < -0.0005  # kappa [rad/m] corrects the odometry's +5 mrad/m
    err, lat, ekf = results[0.006]  # a wider prior: kappa learnt faster, more taken out
    assert err < 0.45 * err0 and lat < 0.5 * lat0
    assert ekf.full_state[3] < -0.002


def test_a_wall_seen_again_past_a_door_is_fused_not_duplicated():
    walls = np.array(
        [
            [-1.0, 1.0, 6.0, 1.0],
            [7.5, 1.0, 16.0, 1.0],  # a 1.5 m opening on the left
            [-1.0, -1.0, 16.0, -1.0],
        ]
    )
    poses = drive((0.0, 0.0, 0.0), [("forward", 14.0)])
    odo, _ = _run(poses, walls, use_walls=False)
    est, ekf = _run(poses, walls)
    assert ekf.observation_stats.walls_reobserved == 1
    assert ekf.n_walls == 2
    assert np.abs(odo[:, 1] - poses[:, 1]).max() > 0.045
    assert np.abs(est[:, 1] - poses[:, 1]).max() < 0.03
    _assert_healthy(ekf)
    # with a zero re-observation gap the far piece stays a wall of its own
    _, ekf2 = _run(poses, walls, slam=SlamParams(reobserve_gap_m=0.0))
    assert ekf2.n_walls == 3 and ekf2.observation_stats.walls_reobserved == 0


def test_prediction_and_heading_match_the_pose_ekf_without_walls():
    params = FilterParams(mode="slam")
    ref = PoseEKF(params, DRIVE)
    exact = SlamParams(
        heading_r_scale=1.0, drift_std=0.0, turn_scale_std=0.0, distance_scale_std=0.0, q_scale=1.0
    )
    slam = WallSlamEKF(params, DRIVE, slam=exact)
    rng = np.random.default_rng(7)
    for k in range(200):
        wheels = rng.normal(0.0, 3.0, 3)
        ref.predict(wheels, DT)
        slam.predict(wheels, DT)
        if k % 10 == 0:
            theta = ref.state[2] + rng.normal(0.0, 0.05)
            assert ref.correct_heading(theta) == slam.correct_heading(theta)
    assert slam.state == pytest.approx(ref.state, abs=1e-9)
    assert slam.covariance == pytest.approx(ref.covariance, abs=1e-12)
    # the gate: a heading 90 deg off is rejected and counted
    assert not slam.correct_heading(slam.state[2] + math.pi / 2)
    assert slam.heading_stats.rejected == ref.heading_stats.rejected + 1
    assert not slam.correct_heading(float("nan"))


def test_slam_motion_noise_is_the_pose_ekfs_scaled_by_q_scale():
    params = FilterParams(mode="slam")
    zero = (0.0, 0.0, 0.0)
    ref = PoseEKF(params, DRIVE, initial_std=zero)
    slam = WallSlamEKF(
        params,
        DRIVE,
        initial_std=zero,
        slam=SlamParams(drift_std=0.0, turn_scale_std=0.0, distance_scale_std=0.0),
    )
    wheels = DRIVE.body_to_wheels(np.array([0.2, 0.0, 0.1]))
    for _ in range(50):
        ref.predict(wheels, DT)
        slam.predict(wheels, DT)
    assert slam.state == pytest.approx(ref.state, abs=1e-12)
    assert slam.covariance == pytest.approx(SlamParams().q_scale * ref.covariance, rel=1e-9)


def test_kappa_bends_the_prediction_by_kappa_per_metre_driven():
    ekf = WallSlamEKF(FilterParams(mode="slam"), DRIVE, initial=(0.0, 0.0, 0.0))
    ekf._s[3] = 0.01  # a known drift of 10 mrad per metre
    wheels = DRIVE.body_to_wheels(np.array([0.2, 0.0, 0.0]))
    for _ in range(50):  # 1 m straight ahead in odometry
        ekf.predict(wheels, DT)
    assert ekf.state[2] == pytest.approx(0.01, rel=1e-9)
    assert ekf.state[1] == pytest.approx(0.005, rel=1e-3)  # the arc's sideways offset


def test_heading_corrections_keep_walls_correlated_and_psd():
    poses = drive((0.0, 0.0, 0.0), [("forward", 6.0)])
    ekf = WallSlamEKF(FilterParams(mode="slam"), DRIVE)
    obs = observations(poses, CORRIDOR)
    for k, inc in enumerate(drifting_increments(poses), start=1):
        ekf.predict(DRIVE.body_to_wheels(inc / DT), DT)
        ekf.observe_wall_base(*obs[k])
        if k % 5 == 0:
            ekf.correct_heading(poses[k, 2] + 0.01)
    assert ekf.n_walls == 2
    _assert_healthy(ekf)
    P = ekf.full_covariance
    assert np.abs(P[:3, 3:]).max() > 0.0  # walls and pose stay correlated


def test_bad_observations_raise_or_are_skipped():
    ekf = WallSlamEKF(FilterParams(mode="slam"), DRIVE)
    with pytest.raises(SlamError):
        ekf.observe_wall_base(np.zeros((2, 2)), np.array([LEFT]))
    with pytest.raises(SlamError):
        ekf.observe_wall_base(np.zeros((1, 2)), np.array([0]))
    assert ekf.observe_wall_base(np.array([[np.nan, 1.0]]), np.array([LEFT])) == 0
    assert ekf.observe_wall_base(np.array([[0.0, -1.0]]), np.array([RIGHT])) == 0
    assert ekf.observation_stats.buffered == 1


def test_short_obstacles_do_not_become_walls():
    walls = np.vstack(
        [CORRIDOR, [[8.0, 0.6, 8.6, 0.6], [8.0, 0.6, 8.0, 1.0], [8.6, 0.6, 8.6, 1.0]]]
    )
    poses = drive((0.0, 0.0, 0.0), [("forward", 16.0)])  # a 0.6 m box against the left wall
    est, ekf = _run(poses, walls)
    assert ekf.n_walls == 2
    assert np.abs(est[:, 1] - poses[:, 1]).max() < 0.03


def test_lagged_observations_are_moved_into_the_current_robot_frame():
    pose_then = np.array([[1.0, 2.0, 0.3]])
    now = np.array([1.5, 2.1, 0.9])
    p = np.array([[0.2, 1.1]])
    world = pose_then[0, :2] + np.array(
        [math.cos(0.3) * 0.2 - math.sin(0.3) * 1.1, math.sin(0.3) * 0.2 + math.cos(0.3) * 1.1]
    )
    q = relative_to(p, pose_then, now)[0]
    back = now[:2] + np.array(
        [math.cos(0.9) * q[0] - math.sin(0.9) * q[1], math.sin(0.9) * q[0] + math.cos(0.9) * q[1]]
    )
    assert back == pytest.approx(world, abs=1e-12)
    # a filter that gets its points one step late, with the poses they were seen from,
    # tracks like one that gets them in time (here: through a 90 deg turn, 0.03 rad per step)
    poses = drive((0.0, 0.0, 0.0), [("forward", 4.0), ("turn", math.pi / 2), ("forward", 3.0)])
    obs = observations(poses, _loop_walls())
    incs = drifting_increments(poses)
    errs = []
    for lag in (0, 1):
        ekf = WallSlamEKF(FilterParams(mode="slam"), DRIVE)
        est = [ekf.state]
        for k, inc in enumerate(incs, start=1):
            ekf.predict(DRIVE.body_to_wheels(inc / DT), DT)
            pts, sides = obs[k - lag]
            if len(sides):
                seen_from = np.repeat(est[k - lag][None], len(sides), axis=0) if lag else None
                ekf.observe_wall_base(pts, sides, seen_from)
            est.append(ekf.state)
        errs.append(np.hypot(*(np.array(est)[:, :2] - poses[:, :2]).T).max())
    assert errs[0] < 0.06
    assert errs[1] == pytest.approx(errs[0], abs=0.01)
    with pytest.raises(SlamError):
        ekf.observe_wall_base(np.zeros((1, 2)), np.array([LEFT]), np.zeros((2, 3)))


def test_a_cabinet_front_beside_the_wall_just_seen_stays_a_wall_of_its_own():
    # a 1.6 m cabinet, 0.45 m deep, against the left wall: its front is long enough to start
    # a wall, and within the loose loop-closure offset of the wall seen just before it
    walls = np.vstack(
        [CORRIDOR, [[8.0, 0.55, 9.6, 0.55], [8.0, 0.55, 8.0, 1.0], [9.6, 0.55, 9.6, 1.0]]]
    )
    poses = drive((0.0, 0.0, 0.0), [("forward", 16.0)])
    est, ekf = _run(poses, walls)
    fronts = [w for w in ekf.walls() if abs(w.rho * math.sin(w.alpha) - 0.55) < 0.05]
    assert len(fronts) == 1  # the front was not forced onto the wall behind it
    assert ekf.n_walls == 3  # left (fused again past the cabinet), right, the front
    assert ekf.observation_stats.walls_reobserved == 1
    assert np.abs(est[:, 1] - poses[:, 1]).max() < 0.025
    assert np.abs(est[:, 2] - poses[:, 2]).max() < 0.015  # the odometry's own: 0.013 rad
    _assert_healthy(ekf)
    # with the covariance-free test allowed for walls seen just now, the front is forced
    # onto the wall behind it, and the robot turns by the angle between the two short fits
    est2, ekf2 = _run(poses, walls, slam=SlamParams(reobserve_after_m=0.0))
    assert ekf2.n_walls == 2
    assert np.abs(est2[:, 2] - poses[:, 2]).max() > 0.04


def test_a_turn_scale_error_is_learnt_from_the_walls_not_baked_into_them():
    # the odometry over-counts turns by 4 % (a true turn is 1/1.04 of the odometry's):
    # the 180 deg turn at the corridor's end is 7.2 deg off in odometry
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    est, ekf = _run(poses, CORRIDOR, turn_scale=1.04)
    heading_err = np.abs(np.angle(np.exp(1j * (est[:, 2] - poses[:, 2]))))
    assert heading_err.max() < 0.015
    assert ekf.full_state[4] == pytest.approx(1 / 1.04 - 1, abs=0.005)  # s_turn
    assert ekf.n_walls == 3
    _assert_healthy(ekf)
    # a filter that trusts its turns (no s_turn) is sure of the wrong heading after the turn
    est0, _ = _run(poses, CORRIDOR, turn_scale=1.04, slam=SlamParams(turn_scale_std=0.0))
    assert np.abs(np.angle(np.exp(1j * (est0[:, 2] - poses[:, 2])))).max() > 0.03


def test_a_measured_distance_scale_moves_the_pose_back_along_the_track():
    # the odometry over-counts distance by 3 %: after 20 m down the corridor the estimate is
    # 0.6 m too far, and the walls (parallel to the travel) cannot see it
    poses = drive((0.0, 0.0, 0.0), TWO_PASS[:1])
    est, ekf = _run(poses, CORRIDOR, length_scale=1.03, slam=SCALE_ON)
    assert est[-1, 0] - poses[-1, 0] == pytest.approx(0.6, abs=0.05)
    assert ekf.full_state[S_FWD] == 0.0  # a consider state for the walls
    # a NorthStar visit measured true / estimated distance = 1 / 1.03 (s.d. 0.3 %)
    assert ekf.correct_distance_scale(1.0 / 1.03, 0.003**2)
    assert ekf.full_state[S_FWD] == pytest.approx(1.0 / 1.03 - 1.0, abs=0.004)
    assert abs(ekf.state[0] - poses[-1, 0]) < 0.1
    assert abs(ekf.state[1] - est[-1, 1]) < 0.01  # the walls' side is left as it was
    _assert_healthy(ekf)
    # a ratio far outside the scale's prior is refused (gate_chi2)
    assert not ekf.correct_distance_scale(1.5, 0.003**2)
    assert not ekf.correct_distance_scale(math.nan, 0.003**2)
    # without s_fwd the same measurement moves nothing
    _, ekf0 = _run(poses, CORRIDOR, length_scale=1.03, slam=SlamParams(distance_scale_std=0.0))
    before = ekf0.state.copy()
    ekf0.correct_distance_scale(1.0 / 1.03, 0.003**2)
    assert ekf0.state == pytest.approx(before, abs=1e-9)


def test_the_forward_scale_sleeps_until_a_distance_is_measured():
    # without a NorthStar distance the filter is the one without s_fwd, bit for bit: its
    # along-track variance would let oblique wall points near corners pull the pose
    poses = drive((0.0, 0.0, 0.0), TWO_PASS)
    est, ekf = _run(poses, CORRIDOR, length_scale=1.03, slam=SCALE_ON)
    est0, ekf0 = _run(poses, CORRIDOR, length_scale=1.03, slam=SlamParams(distance_scale_std=0.0))
    assert np.array_equal(est, est0)
    assert not ekf.distance_scale_active
    P, P0 = ekf.full_covariance, ekf0.full_covariance
    assert np.array_equal(P, P0)
    assert P[S_FWD, S_FWD] == 0.0
    # the first measurement wakes it with the covariance it would have had: the pose (back
    # at the start after 20 m out and 20 m back) has little to correct, s_fwd is learnt
    assert ekf.correct_distance_scale(1.0 / 1.03, 0.003**2)
    assert ekf.distance_scale_active
    assert ekf.full_state[S_FWD] == pytest.approx(1.0 / 1.03 - 1.0, abs=0.004)
    assert abs(ekf.state[0] - poses[-1, 0]) < 0.05
    _assert_healthy(ekf)


def _association_over_all_walls(ekf: WallSlamEKF, px: float, py: float):
    """The module docstring's data association of a robot-frame point as numpy arrays over
    all M walls at once (S_j by ``einsum``): (j, h_j, S_j, H_j, t_j) or None. The walls'
    sines and cosines come from ``math`` (numpy's may round otherwise on some CPUs)."""
    s, P, sp = ekf.full_state, ekf.full_covariance, ekf.slam
    m = ekf.n_walls
    if m == 0:
        return None
    x, y, th = s[:3].tolist()
    c, sn = math.cos(th), math.sin(th)
    wx, wy = x + c * px - sn * py, y + sn * px + c * py
    rho, alpha = s[WALL_OFFSET::2], s[WALL_OFFSET + 1 :: 2]
    ca = np.array([math.cos(a) for a in alpha])
    sa = np.array([math.sin(a) for a in alpha])
    h = wx * ca + wy * sa - rho
    t = -wx * sa + wy * ca
    dth = (-sn * px - c * py) * ca + (c * px - sn * py) * sa
    jac = np.column_stack([ca, sa, dth, np.full(m, -1.0), t])
    idx = np.empty((m, 5), dtype=int)  # the Jacobian's state entries: x, y, theta, rho_j, alpha_j
    idx[:, :3] = (0, 1, 2)
    idx[:, 3] = WALL_OFFSET + 2 * np.arange(m)
    idx[:, 4] = idx[:, 3] + 1
    S = np.einsum("mi,mij,mj->m", jac, P[idx[:, :, None], idx[:, None, :]], jac)
    S += sp.point_sigma_m**2
    d2 = h * h / S
    beam = math.atan2(py, px) + th
    ok = (d2 <= sp.gate_chi2) & (
        np.abs(np.cos(beam - alpha)) >= math.cos(math.radians(sp.max_incidence_deg))
    )
    ext = ekf._extent
    margin = sp.extent_margin_m
    ok &= (t >= ext[:, 0] - margin) & (t <= ext[:, 1] + margin)
    j = int(np.where(ok, d2, np.inf).argmin())
    if not ok[j]:
        return None
    return j, float(h[j]), float(S[j]), tuple(jac[j].tolist()), float(t[j])


def test_the_wall_by_wall_association_is_the_equation_over_all_walls_bit_for_bit():
    # a corridor of 1.5 m panels at alternating distances and slight angles: a wall per
    # panel, more than the few that are tested without numpy's pre-selection by extent
    panels = []
    for k in range(30):
        for side in (1.0, -1.0):
            d = (1.0 if k % 2 else 1.4) * side
            panels.append([1.5 * k, d, 1.5 * k + 1.5, d + 0.03 * ((7 * k) % 5 - 2)])
    walls = np.vstack([np.array(panels), [[45.0, -1.5, 45.0, 1.5]]])
    poses = drive((0.0, 0.0, 0.0), [("forward", 43.0), ("turn", math.pi), ("forward", 10.0)])
    obs = observations(poses, walls)
    ekf = WallSlamEKF(FilterParams(mode="slam"), DRIVE)
    matched = unmatched = many = 0
    for k, inc in enumerate(drifting_increments(poses), start=1):
        ekf.predict(DRIVE.body_to_wheels(inc / DT), DT)
        pts, sides = obs[k]
        if not len(sides):
            continue
        for px, py in pts.tolist()[:1]:  # the first point, against the state before the scan
            want = _association_over_all_walls(ekf, px, py)
            assert ekf._associate(px, py) == want
            matched += want is not None
            unmatched += want is None
            many += ekf.n_walls > _FEW_WALLS
        ekf.observe_wall_base(pts, sides)
    assert ekf.n_walls > _FEW_WALLS
    assert matched > 1000 and unmatched > 100 and many > 100

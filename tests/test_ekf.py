"""The pose EKF: its equations, both correction modes, the gate and covariance health."""

import math

import numpy as np
import pytest

from drivers.omnidrive import PRESETS
from server.core.estimation.ekf import PoseEKF
from server.core.estimation.heading import NorthStarAlignment
from server.core.kinematics import jacobians, motion
from server.core.params import FilterParams

D = PRESETS["robotino2"]


def test_prediction_follows_the_model_and_its_covariance_equation():
    p = FilterParams(q_wheel=(0.1, 0.2, 0.3), q_wheel_rel=0.01)
    ekf = PoseEKF(p, D, initial=(1.0, 2.0, 0.3), initial_std=(0.1, 0.2, 0.05))
    u = D.body_to_wheels([0.3, 0.1, 0.4])
    P0 = ekf.covariance
    ekf.predict(u, 0.1)
    s0 = np.array([1.0, 2.0, 0.3])
    np.testing.assert_allclose(ekf.state, motion(s0, u, 0.1, D), atol=1e-12)
    a_x, a_u = jacobians(s0, u, 0.1, D)
    q = np.diag(np.array([0.1, 0.2, 0.3]) + 0.01 * u**2)
    np.testing.assert_allclose(ekf.covariance, a_x @ P0 @ a_x.T + a_u @ q @ a_u.T, atol=1e-15)


def test_heading_correction_is_the_kalman_update_with_wrapped_residual():
    p = FilterParams(r_theta=0.01, heading_gate=100.0)
    ekf = PoseEKF(p, D, initial=(0.0, 0.0, math.pi - 0.01), initial_std=(0.1, 0.1, 0.1))
    P = ekf.covariance
    z = -math.pi + 0.03  # 0.04 rad ahead across the +-pi seam, not 2 pi - 0.04 behind
    assert ekf.correct_heading(z)
    k = P[:, 2] / (P[2, 2] + 0.01)
    expected = np.array([0.0, 0.0, math.pi - 0.01]) + k * 0.04
    expected[2] = math.atan2(math.sin(expected[2]), math.cos(expected[2]))
    np.testing.assert_allclose(ekf.state, expected, atol=1e-12)
    assert ekf.covariance[2, 2] == pytest.approx(P[2, 2] * 0.01 / (P[2, 2] + 0.01))


def test_thesis_correction_with_h_identity():
    p = FilterParams(mode="thesis", r_x=0.04, r_y=0.09, r_theta=0.01, heading_gate=100.0)
    ekf = PoseEKF(p, D, initial=(1.0, 1.0, 0.0), initial_std=(0.2, 0.3, 0.1))
    P = ekf.covariance
    R = np.diag([0.04, 0.09, 0.01])
    z = np.array([1.2, 0.7, 0.05])
    assert ekf.correct_pose(*z)
    K = P @ np.linalg.inv(P + R)
    np.testing.assert_allclose(ekf.state, np.array([1.0, 1.0, 0.0]) + K @ (z - [1.0, 1.0, 0.0]))
    # without a heading: only x and y are corrected
    before = ekf.state
    assert not ekf.correct_pose(2.0, 2.0, None)
    assert ekf.state[0] > before[0] and ekf.state[1] > before[1]


def test_gate_rejects_and_counts_outliers():
    ekf = PoseEKF(FilterParams(r_theta=math.radians(5) ** 2, heading_gate=3.0), D)
    assert not ekf.correct_heading(math.radians(60))
    assert ekf.heading_stats.rejected == 1
    assert ekf.state[2] == 0.0
    assert ekf.correct_heading(math.radians(4))
    assert ekf.heading_stats.accepted == 1
    assert not ekf.correct_heading(float("nan"))


def test_heading_converges_with_northstar_while_odometry_drifts():
    rng = np.random.default_rng(3)
    ekf = PoseEKF(FilterParams(), D)
    true_theta = 0.0
    for _ in range(600):
        u = D.body_to_wheels([0.2, 0.0, 0.02])  # the odometry says it turns 0.02 rad/s ...
        ekf.predict(u, 0.1)
        true_theta += 0.0  # ... but the robot drives straight
        ekf.correct_heading(true_theta + rng.normal(0, math.radians(9)))
    drift = 600 * 0.1 * 0.02  # 1.2 rad of uncorrected heading error
    assert abs(ekf.state[2]) < 0.25 * drift


def test_covariance_stays_symmetric_positive_definite_over_1e5_random_steps():
    rng = np.random.default_rng(11)
    ekf = PoseEKF(FilterParams(), D)
    for i in range(100_000):
        if i % 1000 == 0:
            ekf.set_params(
                FilterParams(
                    mode=rng.choice(["thesis", "increment"]),
                    q_wheel=tuple(10 ** rng.uniform(-6, 1, 3)),
                    r_x=10 ** rng.uniform(-6, 1),
                    r_y=10 ** rng.uniform(-6, 1),
                    r_theta=10 ** rng.uniform(-6, 0),
                    heading_gate=rng.uniform(0.5, 10),
                )
            )
        ekf.predict(rng.uniform(-30, 30, 3), rng.uniform(0.001, 0.3))
        r = rng.random()
        if r < 0.3:
            ekf.correct_heading(rng.uniform(-4, 4))
        elif r < 0.4:
            ekf.correct_pose(*rng.uniform(-100, 100, 2), rng.uniform(-4, 4))
        if i % 97 == 0:
            P = ekf.covariance
            assert np.array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() > 0, f"P not positive definite at step {i}"
    assert np.all(np.isfinite(ekf.state))


def test_northstar_alignment_finds_the_frame_offset():
    al = NorthStarAlignment(n=4)
    off = math.radians(100)
    for k in range(4):
        est = (0.1 * k, 0.0, 0.0)
        c, s = math.cos(off), math.sin(off)
        # the NorthStar frame is rotated by +off and shifted by (3, -1)
        ns = (c * est[0] - s * est[1] + 3.0, s * est[0] + c * est[1] - 1.0, off)
        al.observe(ns, est, 0.0)
    assert al.ready and al.offset == pytest.approx(off)
    x, y, th = al.pose(*ns)
    assert (x, y, th) == pytest.approx((0.3, 0.0, 0.0), abs=1e-9)

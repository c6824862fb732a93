"""The omnidrive model against the official formulas, finite differences and geometry."""

import math

import numpy as np
import pytest

from drivers.angles import _FEW, wrap_angle
from drivers.omnidrive import PRESETS, DriveLayout, layout
from server.core.kinematics import body_increment, jacobians, motion, odometry_to_start_frame

RNG = np.random.default_rng(7)


def official_rpm(vx: float, vy: float, om: float, d: DriveLayout) -> np.ndarray:
    """The official motor-speed formulas (REC OmniDriveModel, docs/reference/robotino-rest-api.md
    Kinematics), verbatim."""
    k = 60.0 * d.gear / (2.0 * math.pi * d.rw)
    m1 = (-(math.sqrt(3) / 2) * vx + 0.5 * vy + d.rb * om) * k
    m2 = (-vy + d.rb * om) * k
    m3 = ((math.sqrt(3) / 2) * vx + 0.5 * vy + d.rb * om) * k
    return np.array([m1, m2, m3])


def official_inverse(m: np.ndarray, d: DriveLayout) -> np.ndarray:
    k = 60.0 * d.gear / (2.0 * math.pi * d.rw)
    m1, m2, m3 = m
    return np.array(
        [
            (m3 - m1) / (math.sqrt(3) * k),
            (m1 + m3 - 2 * m2) / (3 * k),
            (m1 + m2 + m3) / (3 * k * d.rb),
        ]
    )


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_motor_speeds_match_official_formulas(name):
    d = layout(name)
    for _ in range(200):
        v = RNG.uniform([-0.8, -0.8, -math.pi], [0.8, 0.8, math.pi])
        np.testing.assert_allclose(d.body_to_rpm(v), official_rpm(*v, d), rtol=0, atol=1e-9)
        m = RNG.uniform(-3000, 3000, 3)
        np.testing.assert_allclose(d.rpm_to_body(m), official_inverse(m, d), rtol=0, atol=1e-9)


def test_presets_and_custom():
    assert (PRESETS["robotino2"].rb, PRESETS["robotino2"].rw, PRESETS["robotino2"].gear) == (
        0.132,
        0.040,
        16.0,
    )
    assert (PRESETS["robotino3"].rb, PRESETS["robotino3"].rw, PRESETS["robotino3"].gear) == (
        0.175,
        0.060,
        32.0,
    )
    custom = DriveLayout(rb=0.2, rw=0.05, gear=20)
    v = np.array([0.3, -0.1, 0.5])
    np.testing.assert_allclose(custom.wheels_to_body(custom.body_to_wheels(v)), v, atol=1e-12)
    with pytest.raises(ValueError):
        DriveLayout(rb=0.0, rw=0.04, gear=16)
    with pytest.raises(ValueError, match="unknown robot model"):
        layout("robotino9")


def test_round_trips():
    d = PRESETS["robotino2"]
    v = RNG.uniform(-1, 1, (100, 3))
    np.testing.assert_allclose(d.wheels_to_body(d.body_to_wheels(v)), v, atol=1e-12)
    np.testing.assert_allclose(d.rpm_to_body(d.body_to_rpm(v)), v, atol=1e-12)


def test_pure_rotation_turns_all_wheels_equally_and_ccw_is_positive():
    d = PRESETS["robotino2"]
    w = d.body_to_wheels([0.0, 0.0, 1.0])
    np.testing.assert_allclose(w, np.full(3, d.rb / d.rw))
    pose = motion(np.zeros(3), w, 0.5, d)
    np.testing.assert_allclose(pose, [0.0, 0.0, 0.5], atol=1e-12)  # CCW: theta grows


def test_pure_translation_follows_heading():
    d = PRESETS["robotino3"]
    w = d.body_to_wheels([0.4, 0.0, 0.0])
    assert w[1] == pytest.approx(0.0, abs=1e-12)  # the rear wheel is across x: it idles
    pose = motion(np.array([1.0, 2.0, math.pi / 2]), w, 2.0, d)
    np.testing.assert_allclose(pose, [1.0, 2.8, math.pi / 2], atol=1e-12)
    sideways = motion(np.zeros(3), d.body_to_wheels([0.0, 0.2, 0.0]), 1.0, d)
    np.testing.assert_allclose(sideways, [0.0, 0.2, 0.0], atol=1e-12)


def test_jacobians_equal_finite_differences():
    d = PRESETS["robotino2"]
    eps = 1e-6
    for _ in range(50):
        s = RNG.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        u = RNG.uniform(-20, 20, 3)
        dt = RNG.uniform(0.01, 0.3)
        a_x, a_u = jacobians(s, u, dt, d)
        num_x = np.column_stack(
            [
                (motion(s + eps * e, u, dt, d) - motion(s - eps * e, u, dt, d)) / (2 * eps)
                for e in np.eye(3)
            ]
        )
        num_u = np.column_stack(
            [
                (motion(s, u + eps * e, dt, d) - motion(s, u - eps * e, dt, d)) / (2 * eps)
                for e in np.eye(3)
            ]
        )
        np.testing.assert_allclose(a_x, num_x, atol=1e-7)
        np.testing.assert_allclose(a_u, num_u, atol=1e-7)


def test_body_increment_inverts_motion():
    d = PRESETS["robotino2"]
    for _ in range(100):
        s = RNG.uniform([-5, -5, -math.pi], [5, 5, math.pi])
        v = RNG.uniform([-0.8, -0.8, -3], [0.8, 0.8, 3])
        dt = 0.1
        nxt = motion(s, d.body_to_wheels(v), dt, d)
        inc = np.array(body_increment(tuple(s), tuple(nxt)))
        np.testing.assert_allclose(inc / dt, v, atol=1e-9)


def test_start_frame_and_wrap():
    origin = (2.0, 1.0, math.pi / 2)
    assert odometry_to_start_frame(origin, origin) == pytest.approx((0.0, 0.0, 0.0))
    # one metre along the robot's initial heading (world +y in the odometry frame)
    assert odometry_to_start_frame(origin, (2.0, 2.0, math.pi / 2)) == pytest.approx(
        (1.0, 0.0, 0.0)
    )
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(wrap_angle(np.array([0.1, 2 * math.pi + 0.1])), [0.1, 0.1])


def test_a_few_angles_wrap_one_by_one_to_the_bits_of_the_array_path():
    pi = math.pi
    edges = [pi, -pi, 0.0, -0.0, 3 * pi, -3 * pi, 1e-300, -1e-17, 1e300, -1e300, 5e-324]
    edges += [math.nextafter(v, d) for v in (pi, -pi) for d in (-4.0, 4.0)]
    rng = np.random.default_rng(11)
    angles = np.concatenate(
        [edges, rng.uniform(-7, 7, 3000), rng.uniform(-1e4, 1e4, 3000), rng.normal(0, 1e-9, 3000)]
    )
    many = wrap_angle(angles)  # more than _FEW: numpy's mod
    assert angles.size > _FEW
    few = np.concatenate([wrap_angle(part) for part in np.array_split(angles, angles.size // 4)])
    assert few.tobytes() == many.tobytes()
    assert few[0] == pi and few[1] == pi  # -pi -> pi on both paths
    grid = wrap_angle(angles[:6].reshape(2, 3))  # shape kept
    assert grid.shape == (2, 3) and grid.tobytes() == many[:6].tobytes()

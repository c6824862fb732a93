"""Every transition of the reactive navigator."""

import math

import pytest

from server.core.navigation import Navigator, NavState
from server.core.params import NavigationParams

FREE = (0.30,) * 9


def ir(front=0.30, left=0.30, right=0.30):
    d = list(FREE)
    d[0], d[1], d[8] = front, left, right
    return tuple(d)


def nav(**kw):
    n = Navigator(NavigationParams(**kw))
    n.on_ir(0.0, FREE)
    n.on_odometry(0.0)
    return n


def test_idle_sends_zero():
    n = nav()
    assert n.state is NavState.IDLE
    assert n.command(0.0) == (0.0, 0.0, 0.0)


def test_cruise_avoid_cruise_with_hysteresis():
    n = nav(cruise_speed=0.25, turn_rate=1.0, ir_threshold_m=0.30, ir_hysteresis_m=0.02)
    n.start_autonomous(0.0)
    assert n.command(0.0) == (0.25, 0.0, 0.0)
    for i, sensor in enumerate(("front", "left", "right")):
        t = 0.1 * (i + 1)
        n.on_ir(t, ir(**{sensor: 0.2}))
        n.on_odometry(t)
        assert n.command(t) == (0.0, 0.0, 1.0), sensor  # CCW rotation on the spot
        assert n.state is NavState.AVOID
        n.on_ir(t, ir(front=0.31))  # above threshold, inside the hysteresis: keep turning
        assert n.command(t) == (0.0, 0.0, 1.0)
        n.on_ir(t, ir(front=0.32, left=0.32, right=0.32))
        assert n.command(t) == (0.25, 0.0, 0.0)
        assert n.state is NavState.CRUISE
    # a side sensor (sensor 3, +80 deg) does not trigger avoidance
    d = list(FREE)
    d[2] = 0.05
    n.on_ir(0.5, tuple(d))
    assert n.command(0.5) == (0.25, 0.0, 0.0)


def test_course_and_clamping():
    n = nav(max_speed=0.5, max_omega=1.0)
    n.start_autonomous(0.0, course=(0.6, 0.8, 5.0))
    vx, vy, om = n.command(0.0)
    assert math.hypot(vx, vy) == pytest.approx(0.5)
    assert (vx / vy) == pytest.approx(0.75)
    assert om == 1.0


def test_manual_dead_man():
    n = nav(manual_timeout_s=0.5)
    assert not n.drive(0.0, 0.1, 0, 0)  # not in manual mode
    n.start_manual(0.0)
    assert n.command(0.0) == (0.0, 0.0, 0.0)
    assert n.drive(0.1, 0.2, -0.1, 0.3)
    assert n.command(0.5) == (0.2, -0.1, 0.3)
    assert n.command(0.61) == (0.0, 0.0, 0.0)  # not refreshed for 0.51 s
    n.drive(0.7, 5.0, 0.0, -9.0)
    assert n.command(0.7) == (0.8, 0.0, -math.pi)


def test_bumper_estops_manual_driving_until_reset():
    n = nav()
    n.start_manual(0.0)
    n.drive(0.0, 0.3, 0, 0)
    n.on_bumper(True)
    assert n.state is NavState.ESTOP
    assert n.command(0.1) == (0.0, 0.0, 0.0)
    n.start_autonomous(0.1)  # refused while e-stopped
    n.start_manual(0.1)
    assert n.state is NavState.ESTOP
    assert not n.reset_estop()  # still pressed
    n.on_bumper(False)
    assert n.reset_estop()
    assert n.state is NavState.IDLE


def test_bumper_in_cruise():
    n = nav()
    n.start_autonomous(0.0)
    n.on_bumper(True)
    assert n.command(0.0) == (0.0, 0.0, 0.0)
    assert n.state is NavState.ESTOP
    n.stop()
    assert n.state is NavState.ESTOP  # stop does not clear an e-stop


@pytest.mark.parametrize("fresh", ["ir", "odometry"])
def test_stale_data_faults(fresh):
    n = nav(stale_timeout_s=1.0)
    n.start_autonomous(0.0)
    if fresh == "ir":
        n.on_ir(1.5, FREE)
    else:
        n.on_odometry(1.5)
    assert n.command(1.5) == (0.0, 0.0, 0.0)
    assert n.state is NavState.FAULT
    assert ("odometry" if fresh == "ir" else "IR") in n.fault_reason
    n.on_ir(2.0, FREE)
    n.on_odometry(2.0)
    n.start_autonomous(2.0)  # the operator restarts once data flows again
    assert n.command(2.0) == (0.2, 0.0, 0.0)


def test_stale_data_in_manual_mode_faults():
    n = nav(stale_timeout_s=0.5)
    n.start_manual(0.0)
    n.drive(0.6, 0.2, 0, 0)
    assert n.command(0.6) == (0.0, 0.0, 0.0)
    assert n.state is NavState.FAULT


def test_stop_returns_to_idle():
    n = nav()
    n.start_autonomous(0.0)
    n.stop()
    assert n.state is NavState.IDLE
    assert n.command(0.1) == (0.0, 0.0, 0.0)

"""Every transition of the navigator: the thesis's avoid rule, corridor following, corners,
dead ends, backing off, done; driven by a small kinematic loop (the lockstep simulator's
full runs are in tests/test_evaluate.py); and its state in /api/status and the viewer."""

import math
import time

import numpy as np
import pytest
import requests

from server.app.api.app import create_app
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.navigation import LEFT, RIGHT, Navigator, NavState, fit_wall_line
from server.core.params import NavigationParams
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream
from web.controls import status_text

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
    # a sensor reading up to 0.8 m, so that the hysteresis above 0.30 m can be seen
    n = nav(
        cruise_speed=0.25, turn_rate=1.0, ir_threshold_m=0.30, ir_hysteresis_m=0.02, ir_max_m=0.8
    )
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


# -- the thesis's rule at the sensors' maximum --------------------------------------------------
def test_avoid_ends_when_the_front_sensors_read_their_maximum():
    """The Robotino's IR sensors read at most 0.30 m: the thesis's exit at 0.32 m never came
    (the robot spun for good at the end of fiee_corridor)."""
    n = nav()
    n.start_autonomous(0.0)
    n.on_ir(0.1, ir(front=0.21))
    assert n.command(0.1) == (0.0, 0.0, 0.8)
    assert n.state is NavState.AVOID
    n.on_ir(0.2, FREE)  # every sensor at its maximum: nothing within 0.30 m
    n.on_odometry(0.2)
    assert n.command(0.2) == (0.2, 0.0, 0.0)
    assert n.state is NavState.CRUISE
    assert [(tr.source, tr.target) for tr in n.transitions][-2:] == [
        (NavState.CRUISE, NavState.AVOID),
        (NavState.AVOID, NavState.CRUISE),
    ]


# -- a small kinematic loop: the navigator's commands move a point robot ----------------------
class Drive:
    """A point robot driven by the navigator's commands at 20 Hz, with IR and wall points
    from a caller's functions of the pose."""

    def __init__(self, n: Navigator, ir_of, walls_of=None, x=0.0, y=0.0, theta=0.0):
        self.n, self.ir_of, self.walls_of = n, ir_of, walls_of
        self.x, self.y, self.theta, self.t = x, y, theta, 0.0
        self.n.on_pose(0.0, x, y, theta)
        self.poses = [(0.0, x, y)]

    def run(self, seconds: float, until=None) -> None:
        for _ in range(int(seconds / 0.05)):
            self.t += 0.05
            t = self.t
            self.n.on_odometry(t)
            self.n.on_ir(t, self.ir_of(self.x, self.y, self.theta))
            if self.walls_of is not None and round(t * 20) % 2 == 0:
                pts, sides = self.walls_of(self.x, self.y, self.theta)
                self.n.on_walls(t, pts, sides)
            vx, vy, om = self.n.command(t)
            c, s = math.cos(self.theta), math.sin(self.theta)
            self.x += 0.05 * (c * vx - s * vy)
            self.y += 0.05 * (s * vx + c * vy)
            self.theta = math.atan2(
                math.sin(self.theta + 0.05 * om), math.cos(self.theta + 0.05 * om)
            )
            self.n.on_pose(t, self.x, self.y, self.theta)
            self.poses.append((t, self.x, self.y))
            if until is not None and until(self.n):
                return


def corridor_walls(half_width=1.2, x_end=math.inf):
    """Wall-base points of a corridor along x (walls at y = +-half_width up to x_end), as the
    push-broom laser sees them: beside the robot, across its heading."""

    def walls(x, y, theta):
        # the scan plane is the robot's y axis (-sin theta, cos theta): it meets the wall
        # y = yw at r = (yw - y) / cos(theta) along it, on the left when r > 0
        pts, sides = [], []
        if abs(math.cos(theta)) > 0.3:
            for yw in (half_width, -half_width):
                r = (yw - y) / math.cos(theta)
                px = x - math.sin(theta) * r
                if px <= x_end and abs(r) < 4.0:
                    pts.append((px, yw))
                    sides.append(LEFT if r > 0 else RIGHT)
        return np.array(pts).reshape(-1, 2), np.array(sides, dtype=int)

    return walls


def test_wall_line_fit_ignores_a_persons_legs():
    x = np.linspace(0.0, 2.0, 41)
    pts = np.column_stack([x, np.full_like(x, 1.2)])
    pts[18:24, 1] = 0.75  # legs 0.45 m in front of the wall
    u, c = fit_wall_line(pts)
    assert abs(u[1]) < 1e-9 and c[1] == pytest.approx(1.2)
    assert fit_wall_line(pts[:4]) is None  # too few points


def test_following_steers_back_to_the_corridors_middle():
    n = nav()
    n.start_autonomous(0.0)
    d = Drive(n, lambda x, y, th: FREE, corridor_walls(), y=-0.6, theta=0.2)
    d.run(40.0)
    assert d.x > 7.0  # 0.2 m/s
    tail = np.array(d.poses[-200:])  # the last 10 s
    assert np.abs(tail[:, 2]).max() < 0.05  # centred within 5 cm
    assert abs(d.theta) < 0.03
    assert n.state is NavState.CRUISE


def blocked_ahead_beyond(x_end):
    def ir_of(x, y, th):
        ahead = x + 0.49 * math.cos(th) > x_end  # 0.19 m chassis + 0.30 m sensor range
        return ir(front=0.2) if ahead else FREE

    return ir_of


def test_dead_end_turn_around_then_done_back_at_the_start():
    """A corridor closed at x = 10: the robot turns round at the dead end, drives back along
    the same walls, and stops near its start (the thesis's two-pass drive)."""
    n = nav()
    n.start_autonomous(0.0)
    d = Drive(n, blocked_ahead_beyond(10.0), corridor_walls())
    d.run(200.0, until=lambda n: n.done)
    reasons = [(tr.target, tr.reason) for tr in n.transitions]
    assert reasons[1] == (NavState.TURN_AROUND, "dead end")
    assert reasons[2] == (NavState.CRUISE, "turn done")
    assert reasons[-1][0] is NavState.DONE and n.done and n.state is NavState.DONE
    assert math.hypot(d.x, d.y) <= 1.0 and 18.0 < n.distance_m < 20.0
    assert abs(abs(d.theta) - math.pi) < 0.1  # came back facing -x
    assert n.command(d.t + 1.0) == (0.0, 0.0, 0.0)
    assert n.summary()["done"] is True and n.summary()["state"] == "done"


@pytest.mark.parametrize("open_side", [LEFT, RIGHT])
def test_corner_turns_towards_the_open_side(open_side):
    n = nav()
    n.start_autonomous(0.0)
    walls = corridor_walls()

    def one_side(x, y, th):
        pts, sides = walls(x, y, th)
        keep = (sides != open_side) | (x < 3.0)  # that side's wall ends at x = 3
        return pts[keep], sides[keep]

    d = Drive(n, blocked_ahead_beyond(5.0), one_side)
    d.run(60.0, until=lambda n: n.state is NavState.CRUISE and n.transition_count >= 3)
    corner = [tr for tr in n.transitions if tr.target is NavState.CORNER]
    assert len(corner) == 1 and ("left" if open_side == LEFT else "right") in corner[0].reason
    assert d.theta == pytest.approx(open_side * math.pi / 2, abs=n.params.turn_tolerance_rad + 0.05)


def test_a_full_turn_without_a_way_out_backs_off_and_turns_around():
    n = nav()
    n.start_autonomous(0.0)
    # blocked all round (front and sides) until the robot has backed off 0.3 m
    d = Drive(n, lambda x, y, th: ir(front=0.2, left=0.2, right=0.2) if x > -0.25 else FREE)
    d.run(30.0, until=lambda n: n.state is NavState.CRUISE and n.transition_count >= 4)
    steps = [(tr.target, tr.reason) for tr in n.transitions][1:]
    assert steps == [
        (NavState.AVOID, "front IR under 0.3 m"),
        (NavState.BACKOFF, "a full turn found no way out"),
        (NavState.TURN_AROUND, "backed off"),
        (NavState.CRUISE, "turn done"),
    ]
    assert d.x == pytest.approx(-0.3, abs=0.03)  # backed off backoff_distance_m


def test_no_progress_backs_off():
    """Wheels turning, robot going nowhere (the pose stays put): after stuck_timeout_s the
    navigator backs off instead of pushing on."""
    n = nav(stuck_timeout_s=5.0)
    n.start_autonomous(0.0)
    for k in range(1, 121):
        t = 0.05 * k
        n.on_odometry(t)
        n.on_ir(t, FREE)
        n.on_pose(t, 0.0, 0.0, 0.0)
        v = n.command(t)
    assert n.state is NavState.BACKOFF and v[0] < 0
    assert n.transitions[-1].reason == "no progress for 5 s"
    assert n.transitions[-1].t == pytest.approx(5.05, abs=0.06)


def test_back_near_the_start_without_covering_the_route_is_not_done():
    n = nav(done_excursion_m=2.0)
    n.start_autonomous(0.0)
    for k, x in enumerate([0.0, 1.0, 2.5, 3.0, 0.5]):
        t = float(k)
        n.on_odometry(t)
        n.on_ir(t, FREE)
        n.on_pose(t, x, 0.0, 0.0)
        n.command(t)
    assert not n.done  # no turn-around, no lap: just back and forth


def test_status_and_viewer_show_the_navigator():
    session = Session(ReplaySource(lambda: corridor_stream(120.0), speed=5.0)).start()
    try:
        with serve(create_app(session)) as url:
            deadline = time.monotonic() + 10
            while session.status()["counts"]["scans"] < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            st = requests.get(f"{url}/api/status", timeout=5).json()
            assert st["navigation"]["state"] == "idle" and st["navigation"]["done"] is False
            r = requests.post(f"{url}/api/session/start", json={"mode": "autonomous"}, timeout=5)
            assert r.status_code == 200, r.text
            st = requests.get(f"{url}/api/status", timeout=5).json()
            nav_st = st["navigation"]
            assert st["state"] == "running"
            assert nav_st["state"] in ("cruise", "avoid", "corner", "turn_around", "backoff")
            first = nav_st["transitions"][0]
            assert (first["from"], first["to"], first["reason"]) == (
                "idle",
                "cruise",
                "started autonomous",
            )
            text = status_text(st)
            assert "**Navigation:**" in text and "idle → cruise (started autonomous)" in text
            requests.post(f"{url}/api/session/stop", timeout=5)
            st = requests.get(f"{url}/api/status", timeout=5).json()
            assert st["navigation"]["state"] == "idle"
            assert st["navigation"]["transitions"][-1]["reason"] == "stopped"
    finally:
        session.close()

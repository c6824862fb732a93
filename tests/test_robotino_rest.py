"""The Robotino REST client against the emulator and tiny misbehaving servers, over real HTTP."""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from drivers.robotino_rest import (
    Odometry,
    RestScan,
    RobotinoClient,
    RobotinoError,
    probe_robot,
)
from drivers.sim.emulator_process import EmulatorProcess
from drivers.sim.kinematic_robot import KinematicRobot
from drivers.sim.rest_emulator import RestEmulator

ZERO = (0.0, 0.0, 0.0)


class FixedRobot(KinematicRobot):
    """A standing kinematic robot whose sensor answers are fixed and distinctive."""

    def odometry(self):
        return (1.25, -0.5, 0.75, 0.1, -0.2, 0.3, 42)

    def distances(self):
        return tuple(0.04 + 0.03 * i for i in range(9))

    def power(self):
        return {"voltage": 23.5, "current": 1.5, "batteryLow": True, "ext_power": False}


class SlowRobot(KinematicRobot):
    """A kinematic robot whose laser answers slowly (the robot's laser daemon is busy)."""

    def scan0(self):
        time.sleep(0.25)
        return super().scan0()


@pytest.fixture
def emu():
    with RestEmulator(KinematicRobot()) as e:
        yield e


@pytest.fixture
def fixed_emu():
    with RestEmulator(FixedRobot()) as e:
        yield e


@contextlib.contextmanager
def client_for(url: str, **kw):
    kw.setdefault("timeout_s", 2.0)  # reads are not what most tests time; a busy host is slow
    c = RobotinoClient(url, **kw)
    try:
        yield c
    finally:
        c.close()


def commands_between(emu: RestEmulator, t0: float, t1: float):
    return [c for c in emu.received_commands() if t0 <= c.t <= t1]


# ---------------------------------------------------------------------- reads
def test_reads_match_the_backend(fixed_emu):
    with client_for(fixed_emu.url) as c:
        assert c.odometry() == Odometry(1.25, -0.5, 0.75, 0.1, -0.2, 0.3, 42)
        assert c.distances() == pytest.approx([0.04 + 0.03 * i for i in range(9)])
        assert c.bumper() is False
        p = c.power()
        assert (p.voltage, p.current, p.battery_low) == (23.5, 1.5, True)
        assert p.raw["ext_power"] is False
    assert fixed_emu.received_commands() == []  # reading never drives


def test_odometry_follows_the_moving_robot(emu):
    robot: KinematicRobot = emu.backend
    with client_for(emu.url) as c:
        c.start_keepalive()
        c.set_velocity(0.2, 0.0, 0.0)
        time.sleep(0.4)
        o = c.odometry()
        b = robot.odometry()
    assert isinstance(o.seq, int) and 0 <= b[6] - o.seq <= 5
    assert o.x == pytest.approx(b[0], abs=0.01) and o.x > 0.01  # ramping at 0.4 m/s^2
    assert o.vx == pytest.approx(b[3], abs=0.01) and o.vx > 0.05
    assert o.y == 0.0 and o.phi == 0.0


@pytest.mark.parametrize("unit", ["m", "cm", "mm"])
def test_ir_unit_setting_converts_to_metres(unit):
    with RestEmulator(FixedRobot(), ir_unit=unit) as e, client_for(e.url, ir_unit=unit) as c:
        assert c.distances() == pytest.approx([0.04 + 0.03 * i for i in range(9)])


def test_ir_unit_must_be_known():
    with pytest.raises(ValueError, match="ir_unit"):
        RobotinoClient("http://127.0.0.1:9", ir_unit="inch")


def test_scan0_ranges_and_no_return_as_nan(emu):
    with client_for(emu.url) as c:
        s = c.scan0()
    assert isinstance(s, RestScan) and s.ranges.shape == (682,)
    assert s.angle_increment == pytest.approx(2 * math.pi / 1024)
    assert s.angle_min == pytest.approx(-340 * s.angle_increment)
    front = 340
    assert s.ranges[front] == pytest.approx(1.5)  # the kinematic robot's 3 m room
    assert np.all(np.isfinite(s.ranges))
    assert s.intensities.shape == (0,)


def test_scan0_zero_becomes_nan():
    class Blind(FixedRobot):
        def scan0(self):
            d = super().scan0()
            return {**d, "ranges": [0.0, 1.0, 0.0], "intensities": [5, 6, 7]}

    with RestEmulator(Blind()) as e, client_for(e.url) as c:
        s = c.scan0()
    assert np.isnan(s.ranges[0]) and s.ranges[1] == 1.0 and np.isnan(s.ranges[2])
    assert s.intensities.tolist() == [5.0, 6.0, 7.0]


def test_every_request_carries_the_sid():
    seen: list[str] = []

    class Recorder(BaseHTTPRequestHandler):
        def do_GET(self):
            seen.append(self.path)
            body = b'{"value": false}'
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    with tiny_server(Recorder) as url, client_for(url, sid="my-client") as c:
        c.bumper()
    assert seen == ["/data/bumper?sid=my-client"]


# ---------------------------------------------------------------------- error mapping
@contextlib.contextmanager
def tiny_server(handler: type[BaseHTTPRequestHandler]):
    srv = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    srv.daemon_threads = True
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}"
    finally:
        srv.shutdown()
        srv.server_close()
        t.join(timeout=2)


def answering(status: int, body: bytes):
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(status)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    return Handler


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connection_refused_is_robotino_error():
    url = f"http://127.0.0.1:{free_port()}"
    with client_for(url) as c, pytest.raises(RobotinoError) as ei:
        c.odometry()
    e = ei.value
    assert e.url == url + "/data/odometry" and url in str(e)
    assert e.cause == "connection refused" and "connection refused" in str(e)


def test_silent_server_times_out():
    # A listening socket that never accepts: the kernel completes the TCP handshake, and
    # nothing ever answers.
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(8)
        url = f"http://127.0.0.1:{srv.getsockname()[1]}"
        with client_for(url, timeout_s=0.2) as c:
            t0 = time.monotonic()
            with pytest.raises(RobotinoError) as ei:
                c.bumper()
            dt = time.monotonic() - t0
    assert 0.15 <= dt < 1.0
    assert url in str(ei.value) and "timed out after 0.2 s" in str(ei.value)


def test_http_500_is_robotino_error():
    with (
        tiny_server(answering(500, b"boom")) as url,
        client_for(url) as c,
        pytest.raises(RobotinoError) as ei,
    ):
        c.distances()
    assert ei.value.url == url + "/data/distancesensorarray"
    assert "HTTP 500" in str(ei.value) and "boom" in str(ei.value)


def test_malformed_json_is_robotino_error():
    with (
        tiny_server(answering(200, b"[1, 2,")) as url,
        client_for(url) as c,
        pytest.raises(RobotinoError) as ei,
    ):
        c.odometry()
    assert url in str(ei.value) and "malformed JSON" in ei.value.cause


@pytest.mark.parametrize(
    ("method", "body"),
    [
        ("odometry", b"[1, 2, 3]"),
        ("odometry", b"[1, 2, 3, 4, 5, 6, 7.5]"),
        ("distances", b"[1, 2, 3]"),
        ("distances", b'[1, 2, 3, 4, 5, 6, 7, 8, "9"]'),
        ("bumper", b"true"),
        ("bumper", b'{"value": 1}'),
        ("power", b"[]"),
        ("power", b'{"voltage": "24"}'),
        ("scan0", b'{"seq": 1}'),
    ],
)
def test_wrong_shape_is_robotino_error(method, body):
    with (
        tiny_server(answering(200, body)) as url,
        client_for(url) as c,
        pytest.raises(RobotinoError, match="unexpected answer") as ei,
    ):
        getattr(c, method)()
    assert url in str(ei.value)


# ---------------------------------------------------------------------- keep-alive
def busy_threads(n: int, stop: threading.Event) -> list[threading.Thread]:
    def spin():
        x = 0
        while not stop.is_set():
            for i in range(2000):
                x += i * i
        return x

    ts = [threading.Thread(target=spin, daemon=True) for _ in range(n)]
    for t in ts:
        t.start()
    return ts


def test_keepalive_holds_200ms_under_cpu_load_and_slow_reads():
    # The emulator runs in its own process, as the robot does: inside this loaded process
    # it would wait for the same GIL and stamp arrivals late.
    with EmulatorProcess(SlowRobot) as robot, client_for(robot.url, deadman_s=2.0) as c:
        c.start_keepalive()
        c.set_velocity(0.1, 0.0, 0.2)
        stop = threading.Event()
        load = busy_threads(4, stop)
        try:
            time.sleep(0.2)  # a send that read the earlier zero may still be on its way
            t0 = time.monotonic()
            reads = timeouts = 0
            while time.monotonic() - t0 < 3.0:
                c.set_velocity(0.1, 0.0, 0.2)
                try:
                    c.scan0()  # 250 ms on the robot side: under load some time out
                    c.odometry()
                    reads += 1
                except RobotinoError as err:
                    assert "timed out" in err.cause
                    timeouts += 1
            t1 = time.monotonic()
        finally:
            stop.set()
            for t in load:
                t.join()
        got = [g for g in robot.received_commands() if t0 <= g.t <= t1]
        stalled = max((d for t, d in robot.stalls() if t0 <= t <= t1), default=0.0)
        client_max = c.keepalive_intervals().max()
    if stalled > 0:  # the host, not the keep-alive: the robot's process could not run
        pytest.skip(f"the machine did not schedule a sleeping process for {stalled * 1e3:.0f} ms")
    arrivals = np.array([g.t for g in got])
    gaps = np.diff(arrivals)
    assert reads + timeouts >= 2  # each read takes >= 250 ms
    assert all((g.vx, g.vy, g.omega) == (0.1, 0.0, 0.2) for g in got), got
    assert len(got) >= 25  # ~10 Hz for 3 s
    assert arrivals[0] - t0 <= 0.2 and t1 - arrivals[-1] <= 0.2
    assert gaps.max() <= 0.2, (
        f"keep-alive gap {gaps.max() * 1e3:.0f} ms at the robot; client: "
        f"{client_max * 1e3:.0f} ms, last error {c.last_error}"
    )
    assert np.median(gaps) == pytest.approx(0.1, abs=0.01)


def test_client_records_its_send_intervals(emu):
    with client_for(emu.url) as c:
        c.start_keepalive()
        c.set_velocity(0.05, 0.0, 0.0)
        time.sleep(0.55)
        iv = c.keepalive_intervals()
    assert len(iv) >= 4
    assert np.all(iv < 0.2) and np.median(iv) == pytest.approx(0.1, abs=0.01)


def permitted_priority() -> str:
    """What raise_priority() obtains in a fresh process on this machine."""
    code = "from drivers.robotino_keepalive import raise_priority; print(raise_priority())"
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.strip()


def test_keepalive_child_runs_ahead_of_ordinary_load(emu):
    """SCHED_RR priority 1 where permitted, else nice -10, else as it is."""
    with client_for(emu.url) as c:
        c.start_keepalive()
        pid = c._proc.pid
        policy, param = os.sched_getscheduler(pid), os.sched_getparam(pid)
        nice = os.getpriority(os.PRIO_PROCESS, pid)
    expected = permitted_priority()
    if expected == "rr":
        assert policy == os.SCHED_RR and param.sched_priority == 1
    else:
        assert policy == os.SCHED_OTHER
        assert nice == (-10 if expected == "nice" else os.getpriority(os.PRIO_PROCESS, 0))


def test_deadman_sends_zero_after_half_a_second(emu):
    with client_for(emu.url, deadman_s=0.5) as c:
        c.start_keepalive()
        c.set_velocity(0.2, 0.1, 0.0)
        t_set = time.monotonic()
        time.sleep(0.9)
        got = commands_between(emu, t_set, time.monotonic())
    moving = [x for x in got if (x.vx, x.vy, x.omega) != ZERO]
    zeros = [x for x in got if (x.vx, x.vy, x.omega) == ZERO]
    assert moving and zeros
    assert all(m.t < z.t for m in moving for z in zeros)  # never moving again
    # the dead-man decides when a send starts; its arrival is a few ms later
    assert moving[-1].t - t_set <= 0.5 + 0.06
    assert 0.5 <= zeros[0].t - t_set <= 0.5 + 0.1 + 0.06
    assert np.diff([x.t for x in got]).max() <= 0.2  # zeros keep coming


def test_new_command_goes_out_at_once(emu):
    """A new command is sent when it is set, not at the keep-alive's next tick: set just
    after a tick, it must arrive well before the next one (half a period later at most)."""
    period = 0.18
    with client_for(emu.url, keepalive_s=period) as c:
        c.start_keepalive()
        c.set_velocity(0.1, 0.0, 0.0)
        time.sleep(0.25)
        n = len(emu.received_commands())
        while len(emu.received_commands()) == n:  # wait for a tick
            time.sleep(0.001)
        tick = emu.received_commands()[-1].t
        c.set_velocity(0.0, 0.3, 0.0)
        time.sleep(period)
        got = commands_between(emu, tick + 1e-9, time.monotonic())
    assert got and (got[0].vx, got[0].vy) == (0.0, 0.3) and got[0].t - tick < period / 2


def test_stop_sends_zero_at_once(emu):
    with client_for(emu.url) as c:
        c.start_keepalive()
        c.set_velocity(0.3, 0.0, 0.0)
        time.sleep(0.15)
        t = time.monotonic()
        assert c.stop() is True
        dt = time.monotonic() - t
        last = emu.received_commands()[-1]
        assert (last.vx, last.vy, last.omega) == ZERO and last.t >= t and dt < 0.25
        time.sleep(0.25)
        after = commands_between(emu, last.t, time.monotonic())
    assert len(after) >= 2 and all((x.vx, x.vy, x.omega) == ZERO for x in after)


def test_stop_without_driving_sends_one_zero(emu):
    with client_for(emu.url) as c:
        assert c.stop() is True
        assert not c.keepalive_running  # a client that never drove starts no keep-alive
    got = emu.received_commands()
    assert [(x.vx, x.vy, x.omega) for x in got] == [ZERO]
    url = f"http://127.0.0.1:{free_port()}"
    with client_for(url) as dead:
        assert dead.stop() is False
        assert dead.last_error is not None and dead.last_error.cause == "connection refused"


def test_reads_after_close_raise(emu):
    c = RobotinoClient(emu.url)
    c.bumper()
    c.close()
    with pytest.raises(RobotinoError, match="closed"):
        c.odometry()


def test_close_sends_zero_and_stops_the_thread(emu):
    c = RobotinoClient(emu.url)
    c.start_keepalive()
    c.set_velocity(0.3, 0.0, 0.5)
    time.sleep(0.25)
    c.close()
    n = len(emu.received_commands())
    last = emu.received_commands()[-1]
    assert (last.vx, last.vy, last.omega) == ZERO
    assert not c.keepalive_running
    time.sleep(0.3)
    assert len(emu.received_commands()) == n  # nothing after close
    c.close()  # idempotent
    with pytest.raises(RuntimeError):
        c.set_velocity(0.1, 0, 0)


def test_set_velocity_rejects_non_finite(emu):
    with client_for(emu.url) as c:
        for bad in (math.nan, math.inf):
            with pytest.raises(ValueError, match="finite"):
                c.set_velocity(bad, 0.0, 0.0)
    assert emu.received_commands() == []


def test_keepalive_survives_the_robot_going_away_and_resumes():
    robot = KinematicRobot()
    e = RestEmulator(robot).start()
    url = e.url
    with client_for(url) as c:
        c.start_keepalive()

        def drive_for(seconds: float) -> None:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                c.set_velocity(0.1, 0.0, 0.0)
                time.sleep(0.05)

        drive_for(0.3)
        assert c.connected and c.last_error is None
        e.close()
        drive_for(0.5)  # the caller never sees an exception from driving
        assert not c.connected
        assert isinstance(c.last_error, RobotinoError) and url in str(c.last_error)
        assert c.keepalive_running
        n_before = len(e.received_commands())
        e.start()  # the robot is back on the same port
        try:
            t_back = time.monotonic()
            drive_for(0.4)
            got = e.received_commands()[n_before:]
            assert got and got[0].t - t_back <= 0.2  # retries capped at 150 ms while driving
            assert c.connected
            assert np.diff([x.t for x in got]).max() <= 0.2
        finally:
            e.close()


def test_a_killed_keepalive_is_replaced_and_the_deadman_still_holds(emu):
    with client_for(emu.url) as c:
        c.start_keepalive()
        c.set_velocity(0.2, 0.0, 0.0)
        time.sleep(0.15)
        c._proc.kill()  # as if the OOM killer took it
        c._proc.wait()
        assert not c.keepalive_running
        t = time.monotonic()
        c.set_velocity(0.2, 0.0, 0.0)  # the next drive call starts a new keep-alive
        assert c.keepalive_running
        deadline = time.monotonic() + 5
        while not commands_between(emu, t, time.monotonic()) and time.monotonic() < deadline:
            c.set_velocity(0.2, 0.0, 0.0)  # keep the dead-man fed while it starts
            time.sleep(0.05)
        got = commands_between(emu, t, time.monotonic())
    assert got and (got[0].vx, got[0].vy, got[0].omega) == (0.2, 0.0, 0.0)


def test_the_keepalive_stops_the_robot_when_the_owner_dies(emu):
    """A driving program killed outright: its keep-alive sends zero and exits."""
    code = (
        "import sys, time; sys.path.insert(0, sys.argv[2]);"
        "from drivers.robotino_rest import RobotinoClient;"
        "c = RobotinoClient(sys.argv[1]); c.start_keepalive(); c.set_velocity(0.3, 0, 0);"
        "print('driving', flush=True); time.sleep(60)"
    )
    owner = subprocess.Popen(
        [sys.executable, "-c", code, emu.url, os.getcwd()], stdout=subprocess.PIPE
    )
    try:
        assert owner.stdout is not None and owner.stdout.readline() == b"driving\n"
        deadline = time.monotonic() + 5
        while not any(x.vx == 0.3 for x in emu.received_commands()):
            assert time.monotonic() < deadline, "the owner never drove"
            time.sleep(0.01)
        t_kill = time.monotonic()
        owner.kill()
        owner.wait()
        time.sleep(0.4)
    finally:
        owner.kill()
    got = emu.received_commands()
    assert any(x.vx == 0.3 for x in got)
    first_zero = next(i for i, x in enumerate(got) if x.t > t_kill and x.vx == 0.0)
    assert all((x.vx, x.vy, x.omega) == ZERO for x in got[first_zero:])
    assert got[first_zero].t - t_kill < 0.3  # at once, not only after the 0.5 s dead-man


# ---------------------------------------------------------------------- probe
def test_probe_robot_reads_without_driving(fixed_emu):
    p = probe_robot(fixed_emu.url)
    assert set(p) == {"odometry", "distances_m", "bumper", "battery_voltage"}
    assert p["odometry"] == {
        "x": 1.25,
        "y": -0.5,
        "phi": 0.75,
        "vx": 0.1,
        "vy": -0.2,
        "omega": 0.3,
        "seq": 42,
    }
    assert p["distances_m"] == pytest.approx([0.04 + 0.03 * i for i in range(9)])
    assert p["bumper"] is False and p["battery_voltage"] == 23.5
    time.sleep(0.25)  # a keep-alive, if any, would have sent by now
    assert fixed_emu.received_commands() == []
    assert fixed_emu.backend.commands() == []  # not even the watchdog ran


def test_probe_robot_without_power_reports_none():
    class NoPower(FixedRobot):
        def power(self):
            raise RuntimeError("no power board")

    with RestEmulator(NoPower()) as e:
        assert probe_robot(e.url)["battery_voltage"] is None


def test_probe_dead_url_fails_within_3s():
    url = f"http://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(RobotinoError) as ei:
        probe_robot(url, timeout_s=3.0)
    dt = time.monotonic() - t0
    assert dt <= 3.3
    msg = str(ei.value)
    assert url in msg and "within 3 s" in msg and "GET /data/odometry" in msg
    assert "connection refused" in msg


def test_probe_against_a_non_robot_names_the_cause():
    with (
        tiny_server(answering(404, b"nope")) as url,
        pytest.raises(RobotinoError, match="HTTP 404") as ei,
    ):
        probe_robot(url, timeout_s=1.5)
    assert url in str(ei.value)

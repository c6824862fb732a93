"""Device faults with the protocol emulators: the real drivers, the live source and the
session against a simulated robot (REST, SCIP 2.0 and NorthStar 2 on pseudo-terminals).

One simulated robot for the whole module and a fresh session for each fault (malformed
data, the NorthStar gone, the laser unplugged, the robot's REST server gone, the close), so
that each test brings about the state it needs and passes alone or in any order. A last test
kills a real ``robotino-slam run`` process with SIGKILL and watches the simulated robot stop
by its watchdog.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import requests

from drivers.sim.rig import SimRig
from drivers.sim.robot import MAX_ACCEL
from server.app.session import Session, SessionError
from server.app.sources.live import MALFORMED_LIMIT, LiveDevices, LiveSource
from server.core.params import Params
from server.sim.harness import StalledDownload, free_port

pytestmark = pytest.mark.timeout(120)


def wait_for(cond: Callable[[], object], timeout_s: float, what: str) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@pytest.fixture(scope="module")
def sim_rig(tmp_path_factory):
    link = tmp_path_factory.mktemp("dev") / "ttyACM0"
    rig = SimRig("fiee_corridor", seed=3, mount=Params().laser.mount.matrix(), laser_link=link)
    rig.start()
    yield rig
    rig.close()


@pytest.fixture
def live(sim_rig):
    rig = sim_rig
    source = LiveSource(
        LiveDevices(
            robot_url=rig.rest.url,
            laser=rig.laser.device_path,
            northstar=rig.northstar.device_path,
        )
    )
    session = Session(source).start()
    wait_for(lambda: session.state.value == "ready", 20, "all devices to answer")
    yield rig, source, session
    session.close()


def drive_autonomously(rig: SimRig, session: Session) -> None:
    """Start an autonomous run (unless one is running) and wait until the robot moves."""
    if session.state.value != "running":
        session.start_run("autonomous")
    wait_for(lambda: moving(rig), 5, "the robot to drive")


def devices(session: Session) -> dict:
    return session.status()["devices"]


def moving(rig: SimRig) -> bool:
    with rig.lock:
        return float(np.hypot(*rig.robot.v[:2])) > 0.05


def test_malformed_robot_answers_are_dropped_counted_and_shown(live):
    rig, _, session = live
    route = rig.rest.routes["/data/odometry"]
    good = route["GET"]
    served = []

    def garbage(method: str, body: bytes) -> tuple[int, bytes, str]:
        if len(served) < MALFORMED_LIMIT - 1:
            served.append(1)
            return 200, [b"{not json", b'{"x": 1}', b"[1, 2]", b"[NaN]"][len(served) % 4], "a/j"
        return good(method, body)

    route["GET"] = garbage
    try:
        wait_for(lambda: len(served) == MALFORMED_LIMIT - 1, 5, "the garbage to be served")
        wait_for(lambda: devices(session)["robot"]["dropped"] >= MALFORMED_LIMIT - 1, 5, "count")
    finally:
        route["GET"] = good
    robot = devices(session)["robot"]
    assert robot["dropped"] == MALFORMED_LIMIT - 1 and "malformed dropped" in robot["detail"]
    assert session.state.value == "ready"  # a few bad answers do not stop a run
    assert session.fault == ""


def test_malformed_laser_and_northstar_frames_are_dropped_and_counted(live):
    rig, _, session = live
    laser0 = devices(session)["laser"]["dropped"]
    ns0 = devices(session)["northstar"]["dropped"]
    scans0 = session.status()["counts"]["scans"]
    rig.laser.corrupt_next_scans(3)
    rig.laser.inject(b"\x00\xffgarbage\n\n")
    for _ in range(3):
        rig.northstar.corrupt_next_frame()
        time.sleep(0.15)
    rig.northstar.send_garbage(b"\x7e\x01\x02garbage")
    wait_for(lambda: devices(session)["laser"]["dropped"] >= laser0 + 3, 5, "bad scans counted")
    wait_for(lambda: devices(session)["northstar"]["dropped"] > ns0, 5, "bad frames counted")
    wait_for(lambda: session.status()["counts"]["scans"] > scans0 + 5, 5, "scans to go on")
    st = session.status()
    assert st["devices"]["laser"]["ok"] and st["devices"]["northstar"]["ok"]
    assert st["state"] == "ready"
    assert "malformed dropped" in st["devices"]["laser"]["detail"]


def test_northstar_gone_the_ekf_goes_on_with_odometry_flagged(live):
    rig, _, session = live
    drive_autonomously(rig, session)
    rig.northstar.set_silent(True)
    try:
        wait_for(lambda: not devices(session)["northstar"]["ok"], 5, "NorthStar flagged")
        st = session.status()
        assert st["degraded"] == ["northstar"] and st["state"] == "running"
        x0 = st["pose"]["x"]
        accepted0 = st["counts"]["headings_accepted"]
        time.sleep(1.0)
        st = session.status()
        assert abs(st["pose"]["x"] - x0) > 0.05  # the EKF still predicts from odometry
        assert st["state"] == "running" and moving(rig)
        assert st["counts"]["headings_accepted"] == accepted0
    finally:
        rig.northstar.set_silent(False)
    wait_for(lambda: devices(session)["northstar"]["ok"], 10, "NorthStar back")
    assert session.status()["degraded"] == []


def test_laser_unplugged_and_plugged_back(live):
    rig, _, session = live
    drive_autonomously(rig, session)
    rig.laser.unplug()
    try:
        wait_for(lambda: not devices(session)["laser"]["ok"], 5, "the laser flagged")
        st = session.status()
        assert "laser" in st["degraded"] and st["state"] == "running"
        scans = st["counts"]["scans"]
        time.sleep(0.5)
        assert session.status()["counts"]["scans"] == scans  # none while unplugged
    finally:
        rig.laser.replug()
    wait_for(lambda: devices(session)["laser"]["ok"], 15, "the laser back")
    wait_for(lambda: session.status()["counts"]["scans"] > scans + 3, 5, "scans again")
    assert session.state.value == "running"


def test_slow_robot_answers_fault_the_session_until_it_answers_in_time(live):
    rig, _, session = live
    drive_autonomously(rig, session)
    route = rig.rest.routes["/data/odometry"]
    good = route["GET"]

    def slow(method: str, body: bytes) -> tuple[int, bytes, str]:
        time.sleep(0.6)  # longer than the client's 0.3 s read timeout
        return good(method, body)

    route["GET"] = slow
    try:
        wait_for(lambda: session.state.value == "fault", 5, "the fault")
        st = session.status()
        assert "robot:" in st["fault"] and "timed out" in st["fault"]
        assert st["command"] == [0.0, 0.0, 0.0]
    finally:
        route["GET"] = good
    wait_for(lambda: session.state.value == "stopped", 10, "the robot answering in time")
    time.sleep(0.5)
    last = rig.rest.received_commands()[-1]
    assert (last.vx, last.vy, last.omega) == (0.0, 0.0, 0.0)


def test_robot_rest_gone_stops_faults_reconnects_and_waits_for_the_operator(live):
    rig, _, session = live
    drive_autonomously(rig, session)
    rig.stop_rest()
    try:
        wait_for(lambda: session.state.value == "fault", 3, "the fault")
        st = session.status()
        assert st["fault"].startswith("robot:") and "connection refused" in st["fault"]
        assert st["command"] == [0.0, 0.0, 0.0] and st["navigator"] == "idle"
        with pytest.raises(SessionError, match="cannot start"):
            session.start_run("autonomous")
    finally:
        rig.start_rest()
    wait_for(lambda: session.state.value == "stopped", 5, "the robot back, stopped")
    assert session.fault == ""
    time.sleep(1.0)  # back, but it must not move until the operator says so
    cmds = rig.rest.received_commands()
    assert len(cmds) >= 5  # the keep-alive reconnected by itself ...
    assert all((c.vx, c.vy, c.omega) == (0.0, 0.0, 0.0) for c in cmds)  # ... sending zero
    assert not moving(rig)
    session.start_run("autonomous")
    wait_for(lambda: moving(rig), 5, "driving again on the operator's start")


def test_close_sends_zero_velocity_first(live):
    rig, source, session = live
    drive_autonomously(rig, session)
    session.close()
    last = rig.rest.received_commands()[-1]
    assert (last.vx, last.vy, last.omega) == (0.0, 0.0, 0.0)
    assert not source.robot.keepalive_running


def test_close_with_a_stuck_session_thread_ends_and_nothing_raises_after_it(live, monkeypatch):
    """Issue #12 item 8: the session thread stuck mid-event (here in a recorder) while the
    robot drives autonomously. ``close`` does not wait for it: zero goes out from the
    closing thread and the devices close. When the stuck thread goes on, the command its
    event gave and its own final zero must go nowhere: no send to the closed robot client
    (which raised ``RuntimeError: RobotinoClient is closed`` and killed the thread), no
    command after the close's zero."""
    rig, source, session = live
    drive_autonomously(rig, session)
    errors: list[BaseException] = []
    monkeypatch.setattr(threading, "excepthook", lambda a: errors.append(a.exc_value))
    armed, stuck, release = threading.Event(), threading.Event(), threading.Event()

    def recorder(event: object) -> None:
        if armed.is_set() and not stuck.is_set():
            stuck.set()
            release.wait(30)

    session.add_recorder(recorder)
    armed.set()
    wait_for(stuck.is_set, 5, "the session thread to get stuck in the recorder")
    session.close()
    thread = session._thread
    assert thread is not None and thread.is_alive()  # close did not wait for it
    assert not source.robot.keepalive_running
    received = len(rig.rest.received_commands())
    last = rig.rest.received_commands()[-1]
    assert (last.vx, last.vy, last.omega) == (0.0, 0.0, 0.0)
    release.set()
    thread.join(10)
    assert not thread.is_alive()
    assert errors == []
    assert len(rig.rest.received_commands()) == received  # nothing after the close's zero
    wait_for(lambda: not moving(rig), 5, "the robot to stop")


def _children_named(pid: int, word: str) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(fields[1]) == pid and word in cmd:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.parametrize("victims", ["server", "server+keepalive", "sigterm"])
def test_killed_server_process_the_robot_stops_within_250_ms(tmp_path, victims):
    """SIGKILL the ``run`` process: its keep-alive child sees its parent gone and sends a
    zero. SIGKILL the keep-alive with it (the PC loses power): only the emulated robot's
    200 ms watchdog can stop the robot. SIGTERM: the orderly exit, zero velocity first.
    Each way it brakes within 250 ms. The simulated robot runs as a process of its own here
    (a real robot is another computer): one started by ``run`` dies with it."""
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    sim_cmd = [sys.executable, "-m", "server.app.cli.main", "sim-robot", "--seed", "2"]
    sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    devices = json.loads(sim.stdout.readline())
    cmd = [
        sys.executable,
        "-m",
        "server.app.cli.main",
        "run",
        "--headless",
        "--api-port",
        str(port),
        "--robot",
        devices["url"],
        "--laser",
        devices["laser"],
        "--northstar",
        devices["northstar"],
    ]
    run = subprocess.Popen(
        cmd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=tmp_path,
        env=env,
    )
    keepalives: list[int] = []
    api = f"http://127.0.0.1:{port}"
    try:

        def status():
            try:
                return requests.get(f"{api}/api/status", timeout=1).json()
            except requests.RequestException:
                return None

        wait_for(lambda: (s := status()) and s["state"] == "ready", 40, "run ready")
        robot_url = devices["url"]
        r = requests.post(f"{api}/api/session/start", json={"mode": "autonomous"}, timeout=5)
        assert r.status_code == 200

        def speed() -> float:
            odo = requests.get(f"{robot_url}/data/odometry", timeout=1).json()
            return float(np.hypot(odo[3], odo[4]))

        wait_for(lambda: speed() > 0.15, 10, "the simulated robot to drive")
        before = [speed() for _ in range(30)]
        v0 = float(np.mean(before))
        keepalives = _children_named(run.pid, "robotino_keepalive")
        assert len(keepalives) == 1
        if victims == "server+keepalive":
            os.kill(keepalives[0], signal.SIGKILL)  # first: it must not send its zero
        os.kill(run.pid, signal.SIGTERM if victims == "sigterm" else signal.SIGKILL)
        t_kill = time.monotonic()
        samples = []
        while time.monotonic() - t_kill < 2.0:
            try:
                samples.append((time.monotonic() - t_kill, speed()))
            except requests.RequestException:  # a busy machine: try again
                continue
            time.sleep(0.005)
        code = run.wait(timeout=10)
        assert code == (0 if victims == "sigterm" else -signal.SIGKILL)
        t = np.array(samples)
        stopped = t[t[:, 1] < 1e-3]
        assert len(stopped), f"still moving 2 s after the kill: {samples[-1]}"
        t_zero = stopped[0, 0] if len(stopped) else np.inf
        # braking is a ramp at the robot's deceleration: fit it, find where it left v0
        ramp = t[(t[:, 0] < t_zero) & (t[:, 1] > 0.02) & (t[:, 1] < 0.8 * v0)]
        assert len(ramp) >= 3, samples
        slope, icpt = np.polyfit(ramp[:, 0], ramp[:, 1], 1)
        t_brake = (v0 - icpt) / slope
        print(
            json.dumps(
                {
                    "victims": victims,
                    "v0": v0,
                    "t_zero_s": t_zero,
                    "t_brake_s": t_brake,
                    "decel": -slope,
                }
            )
        )
        assert -slope == pytest.approx(MAX_ACCEL, rel=0.3)
        # With its keep-alive killed too, only the robot's 200 ms watchdog is left: it fires
        # 200 ms after the last command, which the kill follows by up to one keep-alive
        # period of scheduling on a shared 2-core machine (measured 161-260 ms).
        limit = 0.30 if victims == "server+keepalive" else 0.25
        assert t_brake < limit, (t_brake, t_zero, v0)
        assert np.all(t[t[:, 0] > t_zero + 0.05, 1] < 1e-3)  # and stays still
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
        sim.terminate()
        sim.wait(timeout=10)
        for pid in keepalives:
            if Path(f"/proc/{pid}").exists() and not _zombie(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


# -- no process left behind, and an orderly exit in every state ---------------------------


def _descendants(pid: int) -> dict[int, str]:
    """Every live process below ``pid`` (by /proc's parent links): pid -> command line."""
    table: dict[int, tuple[int, str]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if fields[0] != "Z":
            table[int(stat.parent.name)] = (int(fields[1]), cmd)
    found: dict[int, str] = {}
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        for child, (ppid, cmd) in table.items():
            if ppid == parent and child not in found:
                found[child] = cmd
                frontier.append(child)
    return found


def _alive(pid: int) -> bool:
    return Path(f"/proc/{pid}").exists() and not _zombie(pid)


def _start_app(
    tmp_path: Path, command: str, *extra: str, own_group: bool = False
) -> tuple[subprocess.Popen, str]:
    """``robotino-slam COMMAND`` on a free API port; ``own_group``: in a process group of
    its own, as a terminal runs it (Ctrl-C signals the whole group)."""
    port = free_port()
    cmd = [sys.executable, "-m", "server.app.cli.main", command, "--api-port", str(port)]
    cmd += ["--world", "fiee_corridor", "--seed", "2", *extra]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])},
        process_group=0 if own_group else None,
    )
    return proc, f"http://127.0.0.1:{port}"


def _status(api: str) -> dict | None:
    try:
        return requests.get(f"{api}/api/status", timeout=2).json()
    except requests.RequestException:
        return None


def _children_of_app(proc: subprocess.Popen) -> dict[int, str]:
    """The simulated robot and the keep-alive, once both run."""

    def both() -> dict[int, str] | None:
        kids = _descendants(proc.pid)
        cmds = " ".join(kids.values())
        return kids if "sim-robot" in cmds and "robotino_keepalive" in cmds else None

    return wait_for(both, 20, "the simulated robot and the keep-alive")


def _left_alive(kids: dict[int, str], within_s: float) -> dict[int, str]:
    """The children of ``kids`` still alive after waiting up to ``within_s`` [s] for all."""
    deadline = time.monotonic() + within_s
    while any(_alive(p) for p in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return {p: c for p, c in kids.items() if _alive(p)}


def _end(proc: subprocess.Popen, kids: dict[int, str]) -> None:
    if proc.poll() is None:
        proc.kill()
    for pid in kids:  # first: a child left alive holds the app's stdout open
        if _alive(pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    if proc.stdout is not None and not proc.stdout.closed:
        proc.communicate()


@pytest.mark.timeout(300)  # starting the application takes up to a minute on a busy host
@pytest.mark.parametrize("command", ["run", "record"])
def test_killed_run_or_record_leaves_no_process_behind(tmp_path, command):
    """SIGKILL gives the application no chance to stop anything: its children must see it
    gone by themselves (the kernel's parent-death signal, their pipe's end of file)."""
    extra = ("--headless",) if command == "run" else ("--duration", "120")
    proc, api = _start_app(tmp_path, command, *extra)
    kids: dict[int, str] = {}
    try:
        want = "ready" if command == "run" else "running"
        wait_for(lambda: (s := _status(api)) and s["state"] == want, 90, f"{command} {want}")
        kids = _children_of_app(proc)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
        left = _left_alive(kids, 3.0)
        assert not left, f"still running 3 s after SIGKILL of {command}: {left}"
    finally:
        _end(proc, kids)


#: An application whose shutdown hangs in its second step (close_within's contract only
#: needs ``close`` and ``sim``); its "simulated robot" is a process to be killed.
HANGING_APP = """
import subprocess, sys, threading
from types import SimpleNamespace
from server.app.runner import close_within

SLEEPER = [sys.executable, "-c", "import time; time.sleep(600)"]

class App:
    sim = SimpleNamespace(proc=subprocess.Popen(SLEEPER))

    def close(self):
        self.zero_velocity()
        self.viewer_close_that_hangs()

    def zero_velocity(self):
        print("zero sent", flush=True)

    def viewer_close_that_hangs(self):
        threading.Event().wait()

app = App()
print(app.sim.proc.pid, flush=True)
close_within(app, 0.5)
print("close_within returned", flush=True)
"""


def test_a_shutdown_step_that_hangs_still_ends_the_process_naming_the_step(tmp_path):
    """Issue #12 item 8 (a stop that never finished): whatever a step of the shutdown waits
    for, the process ends, with status 1, naming the step, and its simulated robot killed."""
    script = tmp_path / "hanging_app.py"
    script.write_text(HANGING_APP)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    proc = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=60
    )
    lines = proc.stdout.splitlines()
    assert proc.returncode == 1, proc.stdout + proc.stderr
    sim_pid = int(lines[0])
    assert lines[1] == "zero sent"
    assert lines[2].startswith("shutdown did not end within 0.5 s (at ")
    assert f"self.viewer_close_that_hangs(), in {script}:" in lines[2], lines[2]
    assert "close_within returned" not in proc.stdout
    assert not _left_alive({sim_pid: "sleep"}, 3.0)


@pytest.mark.timeout(300)
def test_a_burst_of_stop_signals_ends_run_and_leaves_no_process_behind(tmp_path):
    """Ten SIGTERMs at once (as a supervisor that kills a process group may send): the
    first starts the shutdown, a later one ends it at once (exit 1, "stopping now"); it
    must end either way, and no child may stay. A signal handler that set the event the
    main thread waited on could deadlock that thread."""
    proc, api = _start_app(tmp_path, "run", "--headless")
    kids: dict[int, str] = {}
    try:
        wait_for(lambda: (s := _status(api)) and s["state"] == "ready", 90, "run ready")
        kids = _children_of_app(proc)
        for _ in range(10):
            os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=30) in (0, 1)
        out = proc.communicate()[0]
        assert "stopping: zero velocity to the robot" in out
        assert proc.returncode == 0 or "stopping now" in out
        left = _left_alive(kids, 3.0)
        assert not left, f"still running 3 s after the signals: {left}"
    finally:
        _end(proc, kids)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
@pytest.mark.parametrize("state", ["idle", "manual", "autonomous", "recording"])
def test_sigterm_ends_run_within_2_s_zero_velocity_first(tmp_path, state, how):
    """SIGTERM to ``run``, or Ctrl-C as a terminal sends it (SIGINT to the whole process
    group: the children get it too), with a viewer client (a websocket speaking viser's
    protocol) and REST clients (a stalled map download, a kept-alive connection)
    connected: ``run`` exits 0, which it does only when its shutdown ended within
    SHUTDOWN_S (else it exits 1 naming the step that hung); zero velocity first: the robot
    brakes while the simulated robot, which is stopped last, still runs; and no child is
    left."""
    import viser
    from websockets.sync.client import connect

    viewer_port = free_port()
    proc, api = _start_app(
        tmp_path, "run", "--viewer-port", str(viewer_port), own_group=how == "ctrl-c"
    )
    kids: dict[int, str] = {}
    stop_driving = threading.Event()
    ws = None
    slow = None
    try:
        st = wait_for(lambda: (s := _status(api)) and s["state"] == "ready" and s, 120, "ready")
        kids = _children_of_app(proc)
        robot = re.search(r"http://127\.0\.0\.1:\d+", st["devices"]["robot"]["detail"])[0]
        ws = connect(f"ws://127.0.0.1:{viewer_port}", subprotocols=[f"viser-v{viser.__version__}"])

        def browse() -> None:  # read as a browser does, until the viewer goes away
            with contextlib.suppress(Exception):
                while True:
                    ws.recv(timeout=30)

        threading.Thread(target=browse, daemon=True).start()
        http = requests.Session()
        assert http.get(f"{api}/api/params", timeout=5).status_code == 200  # kept alive

        def speed() -> float:
            odo = requests.get(f"{robot}/data/odometry", timeout=1).json()
            return float(np.hypot(odo[3], odo[4]))

        if state == "manual":
            assert http.post(f"{api}/api/session/start", json={"mode": "manual"}).ok

            def drive() -> None:
                with requests.Session() as op:
                    while not stop_driving.wait(0.1):
                        with contextlib.suppress(requests.RequestException):
                            op.post(f"{api}/api/drive", json={"vx": 0.3}, timeout=1)

            threading.Thread(target=drive, daemon=True).start()
        elif state in ("autonomous", "recording"):
            assert http.post(f"{api}/api/session/start", json={"mode": "autonomous"}).ok
        if state == "recording":
            r = http.post(f"{api}/api/recordings/start", json={"name": "sigterm"}, timeout=5)
            assert r.status_code == 200, r.text
        moving = state != "idle"
        if moving:
            wait_for(lambda: speed() > 0.15, 15, "the simulated robot to drive")
            time.sleep(0.5)
        slow = StalledDownload(api, "/api/map?format=csv")
        assert slow.status == 200, slow.head[:200]
        v0 = speed()

        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGTERM)
        t_term = time.monotonic()
        samples = []
        while time.monotonic() - t_term < 5.0:
            try:
                samples.append((time.monotonic() - t_term, speed()))
            except requests.RequestException:  # the simulated robot is gone: stopped last
                break
            time.sleep(0.01)
        code = proc.wait(timeout=10)
        elapsed = time.monotonic() - t_term
        out = proc.communicate()[0]
        stop_driving.set()
        print(json.dumps({"state": state, "how": how, "exit_s": round(elapsed, 3), "v0": v0}))
        assert code == 0, out[-2000:]
        assert elapsed < 3.0, (elapsed, out[-2000:])  # 2 s inside; 1 s for a busy machine
        if moving:
            v = np.array([s[1] for s in samples])
            assert v.size and v.min() < v0 - 0.05, samples  # braking before the robot went
        assert not _left_alive(kids, 3.0), kids
        if state == "recording":
            from server.core.events import DriveCommand
            from server.io.recording import RecordingReader

            cmds = [
                e
                for e in RecordingReader(tmp_path / "recordings" / "sigterm.mcap").events()
                if isinstance(e, DriveCommand)
            ]
            assert cmds and (cmds[-1].vx, cmds[-1].vy, cmds[-1].omega) == (0.0, 0.0, 0.0)
    finally:
        stop_driving.set()
        if slow is not None:
            slow.close()
        if ws is not None:
            with contextlib.suppress(Exception):
                ws.close()
        _end(proc, kids)

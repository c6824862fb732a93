"""``robotino-slam run``: devices -> session -> REST API (and viewer), until Ctrl-C.

With no robot URL it first starts ``robotino-slam sim-robot`` (the protocol emulators on a
simulated world) as a subprocess and connects the real drivers to it, so the default run
exercises exactly the code that runs on a real robot; that subprocess dies with this one
however this one ends (``--parent-pid``, :mod:`drivers.lifeline`). It also reports the
robot's true pose (``--truth-hz``), which every recording of the session then holds on
``/truth/pose`` (:meth:`server.app.recordings.RecordingManager.write_truth`), as the
sample recording does.

Shutdown (:meth:`Application.close`) has one order: stop the session thread and send zero
velocity, then close the clients (the recording, the devices: the keep-alive's last zero),
then the servers (REST, viewer, simulated robot). Each step is bounded in time, and the
whole within :data:`SHUTDOWN_S` (``run`` enforces it, see :mod:`server.app.cli.run`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import uvicorn

from server.app.api.app import create_app
from server.app.auth import TOKEN_ENV, TokenGuard, operator_guard, read_token_file
from server.app.config import AppConfig, load_config
from server.app.foxglove_live import FoxgloveLive
from server.app.recordings import RecordingManager
from server.app.session import Session
from server.app.sources.live import LiveDevices, LiveSource
from server.app.sources.replay import ReplaySource
from web.viewer import Viewer

#: How long [s] the simulated robot may take to print its device line (it starts in 2-3 s on
#: a quiet machine; 20 s were seen on a 2-core machine under a load average of 12).
SIM_START_TIMEOUT_S = 60.0
#: The whole shutdown takes at most this long [s] (then ``run`` exits regardless).
SHUTDOWN_S = 2.0
#: Open REST connections (a download being read) get this long [s] to finish on shutdown.
API_GRACE_S = 0.3
#: The simulated robot gets this long [s] to stop after SIGTERM before it is killed.
SIM_STOP_S = 0.5
#: The simulated robot reports its true pose this often [Hz] (the sample's rate).
TRUTH_HZ = 10.0

#: Called with each true pose the simulated robot reports: t [s, time.monotonic()], x, y
#: [m], theta [rad] (the estimator's frame).
TruthSink = Callable[[float, float, float, float], None]


class RunError(RuntimeError):
    """The application could not start (the message says what to do)."""


def config_from_args(args: argparse.Namespace) -> AppConfig:
    """The config file (if any) with the command-line options applied.

    The operator token: ``--token``, else ``--token-file``, else ``$ROBOTINO_SLAM_TOKEN``,
    else the file's ``server.token``, else its ``server.token_file``.
    """
    token_file = getattr(args, "token_file", None)
    token = (
        args.token
        or (read_token_file(token_file) if token_file else None)
        or os.environ.get(TOKEN_ENV)
        or None
    )
    overrides = {
        "devices": {"robot": args.robot, "laser": args.laser, "northstar": args.northstar},
        "server": {
            "host": args.host,
            "api_port": args.api_port,
            "viewer_port": args.viewer_port,
            "headless": args.headless,
            "token": token,
        },
        "sim": {"world": args.world, "seed": args.seed, "profile": getattr(args, "profile", None)},
    }
    if args.robot_model:
        overrides["params"] = {"robot": {"model": args.robot_model}}
    return load_config(args.config, overrides)


@dataclass
class SimRobotProcess:
    """``robotino-slam sim-robot`` as a subprocess, with the devices it announced; its true
    poses (the lines after the device line) go to ``on_truth`` once that is set."""

    proc: subprocess.Popen
    url: str
    laser: str
    northstar: str
    on_truth: TruthSink | None = None

    @classmethod
    def start(cls, world: str, seed: int, profile: str = "seed") -> SimRobotProcess:
        """Start it and wait for its JSON line (``url``, ``laser``, ``northstar``).

        Call it from the main thread: the kernel's parent-death signal is tied to the
        thread that starts a child. Its standard input is a pipe kept open until
        :meth:`stop` (its end of file, at our death too, stops it as well)."""
        cmd = [
            sys.executable,
            "-m",
            "server.app.cli.main",
            "sim-robot",
            "--world",
            world,
            "--seed",
            str(seed),
            "--profile",
            profile,
            "--parent-pid",
            str(os.getpid()),
            "--truth-hz",
            str(TRUTH_HZ),
        ]
        # its own session: Ctrl-C reaches only us, and we stop the robot before the simulator
        proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True
        )
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(SIM_START_TIMEOUT_S)
        if not line or not line[0].strip():
            proc.kill()
            proc.wait()
            raise RunError(f"the simulated robot did not start within {SIM_START_TIMEOUT_S} s")
        info = json.loads(line[0])
        sim = cls(proc, info["url"], info["laser"], info["northstar"])
        threading.Thread(target=sim._read_truth, name="sim-truth", daemon=True).start()
        return sim

    def _read_truth(self) -> None:
        """Hand each truth line to ``on_truth`` (read always: a full pipe would stall the
        simulator's truth thread) until the pipe closes."""
        try:
            for line in self.proc.stdout:
                sink = self.on_truth
                if sink is not None and line.startswith('{"truth"'):
                    sink(*json.loads(line)["truth"])
        except ValueError:  # the pipe was closed by stop()
            return

    def stop(self, timeout_s: float = SIM_STOP_S) -> None:
        """Terminate it (and kill it if it has not gone within ``timeout_s``). Idempotent."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for pipe in (self.proc.stdin, self.proc.stdout):
            if pipe is not None:
                pipe.close()


@dataclass
class Application:
    """Everything ``run`` starts, so that it can be stopped in the right order."""

    config: AppConfig
    session: Session
    api: uvicorn.Server
    recordings: RecordingManager
    guard: TokenGuard = field(default_factory=TokenGuard)
    sim: SimRobotProcess | None = None
    viewer: Any = None
    foxglove: FoxgloveLive | None = None
    threads: list[threading.Thread] = field(default_factory=list)

    @property
    def api_url(self) -> str:
        """Where the REST API listens."""
        host = self.config.server.host
        return f"http://{host}:{self.config.server.api_port}"

    def close(self) -> None:
        """The one shutdown order (see the module docstring): the session thread stopped
        and zero sent; the clients (the recording, which so holds the final stop; the
        devices); then the servers. Idempotent."""
        self.session.close()  # zero velocity, then its source's devices
        self.recordings.close()
        self.api.should_exit = True
        for th in self.threads:
            th.join(timeout=API_GRACE_S + 0.5)
        if self.viewer is not None:
            self.viewer.close()
        if self.foxglove is not None:
            self.foxglove.close()
        if self.sim is not None:
            self.sim.stop()


def close_within(app: Application, timeout_s: float = SHUTDOWN_S) -> bool:
    """Run :meth:`Application.close` and wait at most ``timeout_s``; True when it ended.

    When it did not, the step of ``app.close`` that hangs (and the innermost line outside
    the threading module it waits in) is printed and the process ends at once with
    status 1 (``os._exit``): zero velocity was the first step, the keep-alive sends a last
    zero when this process is gone, and the simulated robot is killed here (it would also
    go by itself: :mod:`drivers.lifeline`)."""
    th = threading.Thread(target=app.close, name="shutdown", daemon=True)
    th.start()
    th.join(timeout_s)
    if not th.is_alive():
        return True
    frame = sys._current_frames().get(th.ident or -1)
    stack = traceback.extract_stack(frame) if frame is not None else []
    own = [s for s in stack if s.filename != threading.__file__]  # app.close, its step, ...
    where = f"{own[0].line}, in {own[-1].filename}:{own[-1].lineno}" if own else "unknown"
    print(f"shutdown did not end within {timeout_s} s (at {where}); exiting", flush=True)
    if app.sim is not None:
        app.sim.proc.kill()
    os._exit(1)


def truth_to_recordings(session: Session, recordings: RecordingManager) -> TruthSink:
    """A :data:`TruthSink` that records each true pose in ``session`` time, t_session =
    t_monotonic - (monotonic now - session clock now), into the recording in progress."""
    offset = time.monotonic() - session.clock()

    def sink(t: float, x: float, y: float, theta: float) -> None:
        recordings.write_truth(t - offset, x, y, theta)

    return sink


def start_viewer(
    session: Session,
    host: str,
    port: int,
    guard: TokenGuard | None = None,
    recordings: RecordingManager | None = None,
    replay: ReplaySource | None = None,
    replay_span: tuple[float, float] = (0.0, 0.0),
    truth: np.ndarray | None = None,
) -> Viewer:
    """Start the browser viewer on ``session`` (this module is the only one importing web);
    ``recordings``: the manager of the REST routes, for the viewer's record toggle;
    ``replay`` and its time span [s]: the replay the viewer's timeline drives; ``truth``
    (N, 4: t, x, y, theta) the recording's true trajectory, drawn beside the estimate."""
    return Viewer(
        session,
        host=host,
        port=port,
        guard=guard,
        recordings=recordings,
        replay=replay,
        replay_span=replay_span,
        truth=truth,
    ).start()


def start_application(
    config: AppConfig, record: Path | None = None, foxglove_port: int | None = None
) -> Application:
    """Start the simulated robot (if no robot is given), the session, API and viewer.

    ``record``: a file to record the whole session to, from its first event.
    ``foxglove_port``: also serve the live data over the Foxglove WebSocket protocol there
    (:mod:`server.app.foxglove_live`). The operator
    guard comes from :func:`server.app.auth.operator_guard` (a token is generated when serving
    off loopback without one; ``Application.guard.generated`` says so).
    """
    guard = operator_guard(config.server.host, config.server.token)
    sim = None
    devices = config.devices
    if devices.robot is None:
        sim = SimRobotProcess.start(config.sim.world, config.sim.seed, config.sim.profile)
        devices = devices.model_copy(
            update={"robot": sim.url, "laser": sim.laser, "northstar": sim.northstar}
        )
    try:
        source = LiveSource(
            LiveDevices(
                robot_url=devices.robot,
                laser=devices.laser,
                northstar=devices.northstar,
                northstar_room=devices.northstar_room,
                ceiling_m=devices.ceiling_m,
                ir_unit=devices.ir_unit,
            )
        )
        session = Session(source, config.params)
        recordings = RecordingManager(session, config.recordings_dir)
        if sim is not None:
            sim.on_truth = truth_to_recordings(session, recordings)
        if record is not None:
            recordings.start(path=record)
        fox = None
        if foxglove_port is not None:  # before the session runs: a busy port stops nothing
            try:
                fox = FoxgloveLive(session, config.server.host, foxglove_port)
            except RuntimeError as exc:  # foxglove-sdk's FoxgloveError
                raise RunError(f"cannot serve Foxglove on port {foxglove_port}: {exc}") from None
        session.start()
        app = create_app(session, recordings, guard)
        api = uvicorn.Server(
            uvicorn.Config(
                app,
                host=config.server.host,
                port=config.server.api_port,
                log_level="warning",
                lifespan="off",
                timeout_graceful_shutdown=API_GRACE_S,
            )
        )
        api_thread = threading.Thread(target=api.run, name="api", daemon=True)
        api_thread.start()
        application = Application(
            config, session, api, recordings, guard, sim, foxglove=fox, threads=[api_thread]
        )
        if not config.server.headless:
            application.viewer = start_viewer(
                session, config.server.host, config.server.viewer_port, guard, recordings
            )
        return application
    except BaseException:
        if "recordings" in locals():
            recordings.close()
        if locals().get("fox") is not None:
            fox.close()
        if sim is not None:
            sim.stop()
        raise

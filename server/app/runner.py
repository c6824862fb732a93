"""``robotino-slam run``: devices -> session -> REST API (and viewer), until Ctrl-C.

With no robot URL it first starts ``robotino-slam sim-robot`` (the protocol emulators on a
simulated world) as a subprocess and connects the real drivers to it, so the default run
exercises exactly the code that runs on a real robot. Shutdown order on Ctrl-C or SIGTERM:
zero velocity to the robot, then the session, the servers and the simulator.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import uvicorn

from server.app.api.app import create_app
from server.app.auth import TOKEN_ENV, TokenGuard, operator_guard, read_token_file
from server.app.config import AppConfig, load_config
from server.app.foxglove_live import FoxgloveLive
from server.app.recordings import RecordingManager
from server.app.session import Session
from server.app.sources.live import LiveDevices, LiveSource
from web.viewer import Viewer

#: How long [s] the simulated robot may take to print its device line (it starts in 2-3 s on
#: a quiet machine; 20 s were seen on a 2-core machine under a load average of 12).
SIM_START_TIMEOUT_S = 60.0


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
        "sim": {"world": args.world, "seed": args.seed},
    }
    if args.robot_model:
        overrides["params"] = {"robot": {"model": args.robot_model}}
    return load_config(args.config, overrides)


@dataclass
class SimRobotProcess:
    """``robotino-slam sim-robot`` as a subprocess, with the devices it announced."""

    proc: subprocess.Popen
    url: str
    laser: str
    northstar: str

    @classmethod
    def start(cls, world: str, seed: int) -> SimRobotProcess:
        """Start it and wait for its JSON line (``url``, ``laser``, ``northstar``)."""
        cmd = [
            sys.executable,
            "-m",
            "server.app.cli.main",
            "sim-robot",
            "--world",
            world,
            "--seed",
            str(seed),
        ]
        # its own session: Ctrl-C reaches only us, and we stop the robot before the simulator
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, start_new_session=True)
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(SIM_START_TIMEOUT_S)
        if not line or not line[0].strip():
            proc.kill()
            raise RunError(f"the simulated robot did not start within {SIM_START_TIMEOUT_S} s")
        info = json.loads(line[0])
        return cls(proc, info["url"], info["laser"], info["northstar"])

    def stop(self) -> None:
        """Terminate it (and kill it if it does not go)."""
        self.proc.terminate()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()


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
        """Zero velocity first (the session closes its source), then the recording (which
        so holds the final stop), then everything else."""
        self.session.close()
        self.recordings.close()
        self.api.should_exit = True
        for th in self.threads:
            th.join(timeout=5.0)
        if self.viewer is not None:
            self.viewer.close()
        if self.foxglove is not None:
            self.foxglove.close()
        if self.sim is not None:
            self.sim.stop()


def start_viewer(session: Session, host: str, port: int, guard: TokenGuard | None = None) -> Viewer:
    """Start the browser viewer on ``session`` (this module is the only one importing web)."""
    return Viewer(session, host=host, port=port, guard=guard).start()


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
        sim = SimRobotProcess.start(config.sim.world, config.sim.seed)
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
            )
        )
        api_thread = threading.Thread(target=api.run, name="api", daemon=True)
        api_thread.start()
        application = Application(
            config, session, api, recordings, guard, sim, foxglove=fox, threads=[api_thread]
        )
        if not config.server.headless:
            application.viewer = start_viewer(
                session, config.server.host, config.server.viewer_port, guard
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

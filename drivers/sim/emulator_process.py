"""The REST emulator in a child process of its own, as the real robot is a computer of its own.

Used to measure the drive keep-alive "at the robot" while the client's process is loaded:
an emulator inside the loaded process would wait for the same GIL and stamp arrivals late.
The child also watches its own scheduling (a thread sleeping 10 ms, logging every wake-up
more than 50 ms late) so that a measurement can tell a late command from a host that ran
nothing on time. Arrival times are ``time.monotonic()`` (CLOCK_MONOTONIC: one clock for all
processes on Linux).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from drivers.sim.child_process import ChildProcess
from drivers.sim.kinematic_robot import KinematicRobot
from drivers.sim.rest_emulator import ReceivedCommand, RestEmulator, RobotBackend

#: A wake-up this much later than asked [s] counts as a stall of the host.
STALL_S = 0.05
_TICK_S = 0.01


def _serve(conn: Connection, factory: Callable[[], RobotBackend], nice: int | None) -> None:
    if nice is not None:
        with contextlib.suppress(OSError):  # best effort: needs CAP_SYS_NICE
            os.setpriority(os.PRIO_PROCESS, 0, nice)
    stalls: list[tuple[float, float]] = []
    done = threading.Event()

    def watch_scheduling() -> None:
        t = time.monotonic()
        while not done.wait(_TICK_S):
            now = time.monotonic()
            if now - t - _TICK_S > STALL_S:
                stalls.append((t, now - t - _TICK_S))
            t = now

    watcher = threading.Thread(target=watch_scheduling, daemon=True)
    watcher.start()
    with RestEmulator(factory()) as emu:
        conn.send(emu.url)
        while conn.recv() == "log":
            cmds = [(c.t, c.vx, c.vy, c.omega, c.method) for c in emu.received_commands()]
            conn.send((cmds, list(stalls), emu.watchdog_stops))
    done.set()
    watcher.join()


class EmulatorProcess(ChildProcess):
    """A :class:`RestEmulator` for ``backend_factory()`` (a picklable callable, e.g. a class)
    served by a spawned child process at ``nice`` priority (best effort; None keeps it)."""

    def __init__(
        self,
        backend_factory: Callable[[], RobotBackend] = KinematicRobot,
        nice: int | None = -10,
        start_timeout_s: float = 20.0,
    ) -> None:
        super().__init__(_serve, (backend_factory, nice), start_timeout_s, "emulator process")
        self.url = ""

    def start(self) -> EmulatorProcess:
        """Spawn the child and wait for its URL; returns self."""
        self.url = self._spawn()
        return self

    def _log(self) -> tuple[list[Any], list[tuple[float, float]], int]:
        return self._ask("log")

    def received_commands(self) -> list[ReceivedCommand]:
        """The omnidrive commands the child received, oldest first."""
        return [ReceivedCommand(*c) for c in self._log()[0]]

    def stalls(self) -> list[tuple[float, float]]:
        """(start time [s], extra delay [s]) of every wake-up over ``STALL_S`` late."""
        return self._log()[1]

    def watchdog_stops(self) -> int:
        """How often the emulator's 200 ms watchdog stopped the robot."""
        return self._log()[2]

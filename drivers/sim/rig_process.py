"""The simulated robot and its emulators (:class:`SimRig`) in a child process of its own.

As the real robot is a computer of its own: measurements "at the robot" (the arrival times
of drive commands, the watchdog's stops) must not wait for the GIL of a loaded client
process, or they read late. The pseudo-terminals the child opens are reachable from any
process, so the real drivers connect to :attr:`RigProcess.info` exactly as to
``robotino-slam sim-robot``. For the same reason the child takes the keep-alive's
scheduling priority where permitted (:func:`drivers.robotino_keepalive.raise_priority`):
a robot's computer does not share its CPU with the operator's browser. Arrival times are
``time.monotonic()`` (one clock for all processes on Linux).
"""

from __future__ import annotations

from multiprocessing.connection import Connection
from typing import Any

from drivers.robotino_keepalive import raise_priority
from drivers.sim.child_process import ChildProcess
from drivers.sim.rest_emulator import ReceivedCommand


def _serve(conn: Connection, world: str, seed: int, mount: Any, profile: str) -> None:
    from drivers.sim.rig import SimRig

    raise_priority()  # before the rig's threads start: they inherit it
    rig = SimRig(world, seed, mount=mount, profile=profile).start()
    try:
        conn.send(rig.info())
        while True:
            request = conn.recv()
            if request == "log":
                cmds = [(c.t, c.vx, c.vy, c.omega, c.method) for c in rig.rest.received_commands()]
                conn.send((cmds, rig.rest.watchdog_stops))
            elif request == "pose":
                conn.send(rig.true_pose())
            else:
                break
    finally:
        rig.close()


class RigProcess(ChildProcess):
    """``SimRig(world, seed, mount, profile=profile)`` served by a spawned child;
    ``start()``/``close()``."""

    def __init__(
        self,
        world: str = "fiee_corridor",
        seed: int = 1,
        mount: Any = None,
        timeout_s: float = 30,
        profile: str = "seed",
    ) -> None:
        super().__init__(_serve, (world, seed, mount, profile), timeout_s, "the simulated robot")
        self.info: dict[str, Any] = {}

    def start(self) -> RigProcess:
        """Spawn the child and wait for its device line (``url``, ``laser``, ``northstar``)."""
        self.info = self._spawn()
        return self

    def received_commands(self) -> list[ReceivedCommand]:
        """The omnidrive commands the robot received, oldest first."""
        return [ReceivedCommand(*c) for c in self._ask("log")[0]]

    def watchdog_stops(self) -> int:
        """How often the robot's 200 ms watchdog stopped it."""
        return self._ask("log")[1]

    def true_pose(self) -> tuple[float, float, float]:
        """The robot's true pose (x, y, theta) in the world frame."""
        return self._ask("pose")

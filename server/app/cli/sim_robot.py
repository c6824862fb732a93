"""``robotino-slam sim-robot``: a simulated Robotino on its real protocols, until stopped.

Prints one JSON line ``{"url", "laser", "northstar", "world"}`` (the REST base URL and the
two pseudo-terminal paths), then serves until SIGINT/SIGTERM. The laser is mounted as the
default parameter model says (:class:`server.core.params.LaserMount`), so a pipeline with
default parameters projects the simulated scans correctly.

``--parent-pid PID`` (given by ``run`` and ``record``, which start it): it also stops when
that parent dies, however it dies (:mod:`drivers.lifeline`): the kernel sends it SIGTERM,
and its standard input (a pipe from the parent) reads end-of-file.

``--truth-hz HZ`` (``run`` and ``record`` give 10): after the device line, the robot's true
pose HZ times a second, one JSON line each, ``{"truth": [t, x, y, theta]}``: ``t`` the
host's ``time.monotonic()`` [s] (one clock for every process on Linux) when the pose was
read, (x, y) [m] and theta [rad] in the estimator's frame (origin and heading of the world's
start pose, :func:`server.sim.metrics.poses_to_start`), as the recordings' ``/truth/pose``
holds it. The pose is the physics thread's latest (100 Hz): at most 10 ms older than ``t``.

How it waits: the main thread reads a pipe (:func:`drivers.lifeline.stop_pipe`) that a stop
signal writes to, as does the end of file of standard input; no lock is taken in a signal
handler. A handler calling ``Event.set()`` once deadlocked the main thread inside
``Event.wait()`` when SIGTERMs came in a burst, as they do when a multi-threaded parent is
killed, so the process never reached its close; the truth thread waiting on the same
event made that likely.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time

from drivers.lifeline import die_with_parent, exit_now, stop_pipe, watch_for_eof
from drivers.sim.error_profile import PROFILES
from drivers.sim.rig import SimRig
from drivers.sim.world import WorldError
from server.core.params import Params
from server.sim.metrics import poses_to_start

#: After a stop signal, the longest the orderly close may take before the process just ends [s]
#: (the physics thread's join alone may take 2 s).
CLOSE_DEADLINE_S = 2.5


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``sim-robot``."""
    p = sub.add_parser(
        "sim-robot",
        help="a simulated Robotino on its real protocols (REST, SCIP 2.0, NorthStar 2)",
        description="Start the protocol emulators on a simulated robot, print one JSON line "
        "with the REST URL and the two device paths, and run until stopped.",
    )
    p.add_argument("--world", default="fiee_corridor", help="world name or JSON path")
    p.add_argument("--seed", type=int, default=1, help="seed of every random element")
    p.add_argument(
        "--profile", default="seed", choices=PROFILES, help="the simulated robot's error profile"
    )
    p.add_argument(
        "--parent-pid",
        type=int,
        metavar="PID",
        help="stop when process PID (the parent) dies or closes this one's standard input",
    )
    p.add_argument(
        "--truth-hz",
        type=float,
        default=0.0,
        metavar="HZ",
        help="also print the true pose HZ times a second as JSON lines (default 0: never)",
    )
    p.set_defaults(func=main)


def truth_line(rig: SimRig) -> str:
    """One ``{"truth": [t, x, y, theta]}`` line (see the module docstring)."""
    t = time.monotonic()
    ((xs, ys, theta),) = poses_to_start(rig.world.start, [rig.true_pose()])
    return json.dumps({"truth": [t, float(xs), float(ys), float(theta)]})


def print_truth(rig: SimRig, hz: float, done: threading.Event) -> None:
    """Print :func:`truth_line` ``hz`` times a second until ``done`` (or stdout closes)."""
    period = 1.0 / hz
    next_t = time.monotonic()
    while not done.is_set():
        try:
            print(truth_line(rig), flush=True)
        except (BrokenPipeError, ValueError):  # the parent is gone: nobody reads
            return
        next_t += period
        done.wait(max(0.0, next_t - time.monotonic()))


def main(args: argparse.Namespace) -> int:
    """Start the rig, print where it is, serve until a stop signal arrives (or the parent of
    ``--parent-pid`` is gone)."""
    wake, wake_write = stop_pipe()  # first: die_with_parent may signal at once
    done = threading.Event()
    if args.parent_pid is not None:
        die_with_parent(args.parent_pid, signal.SIGTERM)
        watch_for_eof(sys.stdin.fileno(), lambda: os.write(wake_write, b"\0"))
    try:
        rig = SimRig(
            args.world, args.seed, mount=Params().laser.mount.matrix(), profile=args.profile
        ).start()
    except WorldError as exc:
        print(f"robotino-slam sim-robot: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(rig.info()), flush=True)
    if args.truth_hz > 0:
        threading.Thread(
            target=print_truth, args=(rig, args.truth_hz, done), name="truth", daemon=True
        ).start()
    os.read(wake, 1)  # a stop signal, or the parent's end of file
    done.set()
    # Whatever the close waits for (each emulator joins its threads with a timeout of its
    # own), the process ends within CLOSE_DEADLINE_S of the stop signal.
    deadline = threading.Timer(CLOSE_DEADLINE_S, os._exit, args=(1,))
    deadline.daemon = True
    deadline.start()
    rig.close()
    exit_now(0)

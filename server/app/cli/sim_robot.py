"""``robotino-slam sim-robot``: a simulated Robotino on its real protocols, until stopped.

Prints one JSON line ``{"url", "laser", "northstar", "world"}`` (the REST base URL and the
two pseudo-terminal paths), then serves until SIGINT/SIGTERM. The laser is mounted as the
default parameter model says (:class:`server.core.params.LaserMount`), so a pipeline with
default parameters projects the simulated scans correctly.

``--parent-pid PID`` (given by ``run`` and ``record``, which start it): it also stops when
that parent dies, however it dies (:mod:`drivers.lifeline`): the kernel sends it SIGTERM,
and its standard input (a pipe from the parent) reads end-of-file.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from drivers.lifeline import die_with_parent, exit_now, watch_for_eof
from drivers.sim.error_profile import PROFILES
from drivers.sim.rig import SimRig
from drivers.sim.world import WorldError
from server.core.params import Params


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
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Start the rig, print where it is, serve until a signal arrives (or the parent of
    ``--parent-pid`` is gone)."""
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    if args.parent_pid is not None:
        die_with_parent(args.parent_pid, signal.SIGTERM)
        watch_for_eof(sys.stdin.fileno(), done.set)
    try:
        rig = SimRig(
            args.world, args.seed, mount=Params().laser.mount.matrix(), profile=args.profile
        ).start()
    except WorldError as exc:
        print(f"robotino-slam sim-robot: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(rig.info()), flush=True)
    try:
        done.wait()
    finally:
        rig.close()
    exit_now(0)

"""Regenerate ``recordings/sample_corridor.mcap``: a simulated two-pass corridor drive.

    python recordings/make_sample.py [--out recordings/sample_corridor.mcap] [--seed 1]

The lockstep simulator (server.sim.simulation) drives the ``two-pass`` route of the
``fiee_corridor`` world with a careful operator; every event goes to a pipeline with the
default parameters and to the recorder, in delivery order, exactly as in a live run. The
true pose is recorded on ``/truth/pose`` at 10 Hz, moved into the estimator's start frame
(origin and heading of the world's start pose) so that Foxglove draws it over the EKF's
``/pose``. The script then replays the file and checks that the replay reproduces the
pipeline's trajectory and map bit for bit.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: The truth is recorded every this many control cycles (10 ms each).
TRUTH_EVERY = 10


def make_sample(out: Path, seed: int = 1) -> dict:
    """Simulate, record to ``out`` (replaced if present), verify; return the figures."""
    sys.path.insert(0, str(ROOT))  # run as a script from anywhere
    from server.core.params import Params
    from server.core.pipeline import Pipeline
    from server.io.recording import McapRecorder
    from server.io.replay import replay_fast
    from server.sim.simulation import LockstepSimulation

    params = Params()
    sim = LockstepSimulation("fiee_corridor", "two-pass", seed, mount=params.laser.mount.matrix())
    pipeline = Pipeline(params)
    out.unlink(missing_ok=True)
    with McapRecorder(out, params, pipeline=pipeline) as rec:

        def consume(ev):
            command = pipeline.step(ev)
            rec(ev)
            return command

        run = sim.run(consume)
        pipeline.flush()
        xs, ys, ths = run.start
        c, s = math.cos(ths), math.sin(ths)
        for t, (x, y, th) in zip(run.times[::TRUTH_EVERY], run.poses[::TRUTH_EVERY], strict=True):
            dx, dy = x - xs, y - ys
            theta = math.atan2(math.sin(th - ths), math.cos(th - ths))
            rec.write_truth(t, c * dx + s * dy, -s * dx + c * dy, theta)
    replay = replay_fast(out)
    p = replay.pipeline
    exact = np.array_equal(p.trajectory.array, pipeline.trajectory.array) and all(
        np.array_equal(p.map.field(n), pipeline.map.field(n)) for n in ("xyz", "t", "range")
    )
    if not exact:
        raise SystemExit("the replay of the sample does not reproduce the run: not written")
    fig = replay.figures()
    fig["bytes"] = out.stat().st_size
    fig["sim_duration_s"] = run.duration_s
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "recordings" / "sample_corridor.mcap")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    fig = make_sample(args.out, args.seed)
    err = fig["trajectory_error"] or {}
    print(
        f"{args.out}: {fig['bytes'] / 1e6:.1f} MB, {fig['duration_s']:.0f} s, {fig['scans']} "
        f"scans, {fig['points']} points; position RMS vs truth "
        f"{err.get('position_rms_m', float('nan')):.3f} m; replay is bit-exact"
    )


if __name__ == "__main__":
    main()

"""The shipped sample recording replays to the same outputs, bit for bit, in every EKF mode.

A refactoring of the estimator, the pipeline, the projection or the landmark detection must
not change a single bit of what the same events give: this test pins a SHA-256 of each
mode's trajectories (EKF, odometry, NorthStar), map (positions, beam times, beam indices)
and landmarks (their JSON). When a change is *meant* to change the numbers (a new model, a
retuned default, a dependency whose floating-point results differ), the failure prints the
new fingerprints; replace FINGERPRINTS with them in the same commit and say why.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from server.core.landmarks.detection import to_json
from server.core.pipeline import Pipeline
from server.io.replay import replay_fast

SAMPLE = Path(__file__).resolve().parents[1] / "recordings" / "sample_corridor.mcap"

#: mode -> (trajectories, map, landmarks): the first 16 hex digits of each SHA-256.
FINGERPRINTS = {
    "thesis": ("cad1147e583a5e05", "412d13ab33e2568b", "6491f6a70a83cbe9"),
    "increment": ("416a7f012d180df4", "edf5ac5c13a29237", "208dec0f4b4b744d"),
    "odometry": ("781662cd2a970a94", "1b0ebb756282f86c", "8277bdbaa7868a1b"),
    "slam": ("c6533724826d3ee7", "b5436f99401da72a", "f463c29d00b99fa9"),
}


def _sha(*parts: np.ndarray | dict) -> str:
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, np.ndarray):
            h.update(str((part.dtype, part.shape)).encode())
            h.update(np.ascontiguousarray(part).tobytes())
        else:
            h.update(json.dumps(part, sort_keys=True).encode())
    return h.hexdigest()[:16]


def fingerprint(p: Pipeline) -> tuple[str, str, str]:
    """(trajectories, map, landmarks) of a pipeline after its run."""
    return (
        _sha(p.trajectory.array, p.odometry_trajectory.array, p.northstar_trajectory.array),
        _sha(p.map.points(), p.map.field("t"), p.map.field("beam")),
        _sha(to_json(p.landmarks())),
    )


@pytest.mark.parametrize("mode", list(FINGERPRINTS))
def test_sample_recording_replays_bit_for_bit(mode: str) -> None:
    result = replay_fast(SAMPLE, {"ekf": {"mode": mode}})
    assert result.pipeline.counts.scans > 900  # the whole recording went through
    got = fingerprint(result.pipeline)
    assert got == FINGERPRINTS[mode], f"new fingerprint of {mode!r}: {got}"

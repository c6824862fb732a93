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
    "thesis": ("7945ca2adddfdf1e", "5778284683f1c545", "cb03c3ce48be63aa"),
    "increment": ("63d1aa506fc9ab28", "b62b3c351b106a6a", "f2cd978c9845c811"),
    "odometry": ("ce9d6fdefd48cc05", "5e01de37587da6b0", "9d7f7309bfdfb13a"),
    "slam": ("529c2c9baf224fda", "aae35e9cbe8b2bf2", "cdfc0ecc74dc1302"),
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

"""The shipped sample recording replays to the same outputs in every EKF mode.

A refactoring of the estimator, the pipeline, the projection or the landmark detection must
not change what the same events give. This test compares each mode's trajectories (EKF,
odometry, NorthStar: every ``TRAJECTORY_EVERY``-th pose), map (its size, sums of positions
and beam times, every ``MAP_EVERY``-th point) and landmarks (their JSON) with the reference
in ``tests/fixtures/replay_reference.json``, to :data:`TOLERANCE`: tight enough that any
change of a model or a default shows, loose enough for the last-bit differences of another
numpy or BLAS build (measured: 4e-16 m on the sample). Bit-for-bit sameness within one
installation is tested by ``test_pipeline.py`` and ``test_recording.py``.

When a change is *meant* to change the numbers (a new model, a retuned default), rewrite
the reference with ``REPLAY_REFERENCE_WRITE=1 pytest tests/test_replay_fingerprint.py`` in
the same commit and say why.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.core.landmarks.detection import to_json
from server.core.pipeline import Pipeline
from server.io.replay import replay_fast

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample_corridor.mcap"
REFERENCE = ROOT / "tests" / "fixtures" / "replay_reference.json"
MODES = ("thesis", "increment", "odometry", "slam")
TRAJECTORY_EVERY = 50
MAP_EVERY = 2999
#: Absolute tolerance of every number compared [m, s, rad; sums: per summed value].
TOLERANCE = 1e-7


def summary(p: Pipeline) -> dict[str, Any]:
    """What the reference keeps of a pipeline after its run (plain JSON numbers)."""
    xyz, t = p.map.points().astype(float), p.map.field("t")
    return {
        "trajectories": {
            name: log.array[::TRAJECTORY_EVERY].tolist()
            for name, log in (
                ("ekf", p.trajectory),
                ("odometry", p.odometry_trajectory),
                ("northstar", p.northstar_trajectory),
            )
        },
        "trajectory_lengths": [
            len(p.trajectory),
            len(p.odometry_trajectory),
            len(p.northstar_trajectory),
        ],
        "map": {
            "points": len(xyz),
            "mean_xyz": xyz.mean(axis=0).tolist() if len(xyz) else [],
            "mean_t": float(t.mean()) if len(t) else 0.0,
            "sampled_xyz": xyz[::MAP_EVERY].tolist(),
            "sampled_beam": p.map.field("beam")[::MAP_EVERY].tolist(),
        },
        "landmarks": to_json(p.landmarks()),
    }


def differences(got: Any, want: Any, path: str = "") -> list[str]:
    """Where ``got`` and ``want`` differ: numbers beyond TOLERANCE, or in structure."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or set(got) != set(want):
            return [f"{path}: keys {sorted(got) if isinstance(got, dict) else got!r}"]
        return [d for k in want for d in differences(got[k], want[k], f"{path}.{k}")]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            n = len(got) if isinstance(got, list) else got
            return [f"{path}: length {n} != {len(want)}"]
        out: list[str] = []
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            out += differences(g, w, f"{path}[{i}]")
        return out
    if isinstance(want, bool) or not isinstance(want, int | float):
        return [] if got == want else [f"{path}: {got!r} != {want!r}"]
    if isinstance(got, bool) or not isinstance(got, int | float):
        return [f"{path}: {got!r} != {want!r}"]
    if math.isnan(want):
        return [] if math.isnan(got) else [f"{path}: {got!r} != nan"]
    return [] if abs(got - want) <= TOLERANCE else [f"{path}: {got!r} != {want!r}"]


@pytest.fixture(scope="module")
def reference() -> dict[str, Any]:
    return json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}


@pytest.mark.parametrize("mode", MODES)
def test_sample_recording_replays_to_the_reference(mode: str, reference: dict) -> None:
    result = replay_fast(SAMPLE, {"ekf": {"mode": mode}})
    assert result.pipeline.counts.scans > 900  # the whole recording went through
    got = json.loads(json.dumps(summary(result.pipeline)))
    if os.environ.get("REPLAY_REFERENCE_WRITE") == "1":
        stored = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
        stored[mode] = got
        REFERENCE.write_text(json.dumps(stored, sort_keys=True) + "\n")
        return
    assert mode in reference, f"no reference for {mode!r}: see the module docstring"
    diff = differences(got, reference[mode])
    assert not diff, f"{mode!r} replays differently ({len(diff)} values), e.g. {diff[:5]}"


def test_the_comparison_sees_a_change_beyond_the_tolerance() -> None:
    want = {"a": [1.0, 2.0], "b": {"n": 3}}
    assert differences({"a": [1.0, 2.0 + 0.5 * TOLERANCE], "b": {"n": 3}}, want) == []
    assert differences({"a": [1.0, 2.0 + 2 * TOLERANCE], "b": {"n": 3}}, want) == [
        f".a[1]: {2.0 + 2 * TOLERANCE!r} != 2.0"
    ]
    assert differences({"a": [1.0], "b": {"n": 3}}, want) == [".a: length 1 != 2"]
    assert differences({"a": [1.0, 2.0], "b": {"n": 4}}, want) == [".b.n: 4 != 3"]
    assert np.isnan(float("nan")) and differences(float("nan"), float("nan")) == []

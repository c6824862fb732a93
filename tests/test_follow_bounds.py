"""The map follows the smoother comparing only the chunks whose bound reaches the threshold
(:mod:`server.core.mapping.follow_bounds`): the same map, step by step, as comparing every
chunk, for a fraction of the comparisons."""

from __future__ import annotations

import numpy as np
import pytest

from server.core.events import OdometryReading
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream


def _compare_all(p: Pipeline) -> None:
    """Make ``p`` compare every chunk at every comparison (what the bounds spare)."""
    p._bounds.candidates = lambda store, threshold: np.arange(len(store.chunks))  # type: ignore[method-assign]


@pytest.mark.parametrize(("mode", "gap"), [("increment", False), ("slam", False), ("slam", True)])
def test_the_bounded_comparison_keeps_the_map_of_comparing_every_chunk(
    mode: str, gap: bool
) -> None:
    """Odometry curving by 0.02 rad/m in a straight corridor for 80 s, small chunks (about
    ten scans each), with ``gap`` no odometry from 40 to 42 s (the scans meanwhile wait
    SCAN_WAIT_S, then are kept with the odometry held, which the readings after the gap
    move): after every event the chunks' poses are those of a pipeline that compares every
    chunk with the smoother, bit for bit."""
    params = Params().updated({"ekf": {"mode": mode}, "smoother": {"enabled": True}})
    bounded, full = Pipeline(params, chunk_size=5_000), Pipeline(params, chunk_size=5_000)
    _compare_all(full)
    events = [
        ev
        for ev in corridor_stream(80.0, drift_rad_per_m=0.02)
        if not (gap and isinstance(ev, OdometryReading) and 40.0 < ev.t < 42.0)
    ]
    for i, ev in enumerate(events):
        bounded.step(ev)
        full.step(ev)
        if i % 20 == 0:
            assert len(bounded.map.chunks) == len(full.map.chunks)
            for a, b in zip(bounded.map.chunks, full.map.chunks, strict=True):
                assert a.projections == b.projections
                np.testing.assert_array_equal(a.filled_parts["poses"], b.filled_parts["poses"])
    reprojected = sum(c.projections for c in full.map.chunks)
    assert len(full.map.chunks) > 50 and reprojected > 20  # the smoother moved the past
    np.testing.assert_array_equal(bounded.map.points(), full.map.points())
    # a fraction of the chunks were compared (most of the past did not move)
    assert full._bounds.comparisons > 20
    print(
        f"{mode}: {bounded._bounds.chunks_compared} chunks compared in "
        f"{bounded._bounds.comparisons} comparisons, against {full._bounds.chunks_compared} "
        f"in {full._bounds.comparisons}"
    )
    assert bounded._bounds.chunks_compared < 0.5 * full._bounds.chunks_compared
    bounded.flush()
    full.flush()
    np.testing.assert_array_equal(bounded.map.points(), full.map.points())


def test_a_chunk_re_projected_from_outside_is_compared_again() -> None:
    """Someone else's re-projection (a test's, a tool's) leaves no bound: the next
    comparison looks at that chunk and brings it back to the smoothed poses."""
    params = Params().updated({"ekf": {"mode": "increment"}, "smoother": {"enabled": True}})
    p = Pipeline(params, chunk_size=5_000)
    events = list(corridor_stream(30.0, drift_rad_per_m=0.02))
    for ev in events[: len(events) // 2]:
        p.step(ev)
    sm = p.smoother
    assert sm is not None
    shifted = lambda t: sm.poses_at(t) + np.array([0.0, 0.5, 0.0])  # noqa: E731
    assert p.map.reproject(shifted, 0.01, p.reproject_lever_m(), [2]).changed == [2]
    updates = sm.stats.updates
    for ev in events[len(events) // 2 :]:
        p.step(ev)
        if sm.stats.updates > updates + 1:
            break
    kept = p.map.chunks[2].project().xyz
    assert np.abs(kept - p.map.chunks[2].project(poses_at=sm.poses_at).xyz).max() <= 0.01

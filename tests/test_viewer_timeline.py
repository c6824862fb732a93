"""The replay timeline's seeking without a browser: the session's map after a seek equals a
fresh pipeline fed the events before that time, backward and forward."""

from __future__ import annotations

import time

import numpy as np
import pytest

from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.events import LaserScan
from server.core.pipeline import Pipeline
from server.sim.synthetic import corridor_stream
from web.timeline import go_to

pytestmark = pytest.mark.timeout(120)


def events() -> list:
    return list(corridor_stream(20.0, beams=129))


def reference(t: float) -> Pipeline:
    """A fresh pipeline fed every event before ``t`` [s]."""
    p = Pipeline(chunk_size=4_000)
    for e in events():
        if e.t < t:
            p.step(e)
    return p


def wait(predicate, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_seek_back_and_forth_reproduces_the_map() -> None:
    source = ReplaySource(events, speed=None)
    session = Session(source, chunk_size=4_000).start()
    try:
        wait(lambda: source.finished and session.backlog == 0)
        full = len(session.pipeline.map)
        assert full == len(reference(1e9).map)
        source.pause()
        for t in (12.0, 5.0, 15.0, 0.0):  # back, back, forward, to the start
            go_to(source, session, t)
            scans = sum(isinstance(e, LaserScan) and e.t < t for e in events())
            # (a scan is projected once odometry covers it: the last may still wait)
            ref = reference(t)
            wait(lambda ref=ref: len(session.pipeline.map) == len(ref.map) and session.backlog == 0)
            # held at the first event at or after t: nothing later came in
            time.sleep(0.3)
            assert session.pipeline.counts.scans == ref.counts.scans >= scans - 1
            with session.reading() as p:
                np.testing.assert_allclose(p.pose, ref.pose, atol=1e-9)
            assert source.paused
        source.pause(False)
        wait(lambda: source.finished and session.backlog == 0)
        assert len(session.pipeline.map) == full
    finally:
        session.close()

"""The viewer's tools in a real browser (Debian's chromium driven by Playwright): landmarks
and their parameters, the record toggle, colouring, level of detail, floor plan, measuring,
sections and the replay timeline.

One session replays the sample recording (``recordings/sample_corridor.mcap``, a simulated
two-pass drive of fiee_corridor: walls, doors, corners) at 1.5 times real time; the REST
API (real HTTP) and the viewer run over it on free ports on 127.0.0.1.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from server.app.api.app import create_app
from server.app.recordings import RecordingManager
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.events import ParamChange
from server.io.recording import RecordingReader
from server.io.replay import replay_events_factory, replay_params
from server.sim.harness import CHROMIUM
from tests.test_viewer_browser import Browser, press, wait_for
from web.viewer import Viewer

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample_corridor.mcap"
OUTPUT = ROOT / "test-output"

pytestmark = [
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium: apt-get install -y chromium"
    ),
    pytest.mark.timeout(900),
]


class ToolStack:
    """Session (replaying the sample) + recording manager + REST API + viewer."""

    def __init__(self, tmp: Path) -> None:
        reader = RecordingReader(SAMPLE)
        self.source = ReplaySource(replay_events_factory(SAMPLE), speed=1.5, label=SAMPLE.name)
        self.source.pause()  # held until the first page is up (a browser starts slowly here)
        self.session = Session(self.source, replay_params(reader, None))
        self.recordings = RecordingManager(self.session, tmp / "recordings")
        self.session.start()
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.api_url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        app = create_app(self.session, self.recordings)
        self.api = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
        self._api_thread = threading.Thread(
            target=self.api.run, kwargs={"sockets": [sock]}, daemon=True
        )
        self._api_thread.start()
        times = [e.t for e in reader.events()]
        self.viewer = Viewer(
            self.session,
            port=0,
            export_dir=tmp,
            recordings=self.recordings,
            replay=self.source,
            replay_span=(times[0], times[-1]),
        ).start()
        # A light page: the machine's software WebGL draws every point of every frame.
        self.viewer.set_view(replace(self.viewer.view, voxel_m=0.2, full_res_s=0.0))
        self.http = httpx.Client(base_url=self.api_url, timeout=10.0)
        wait_for(lambda: self.api.started, what="the REST API to start")

    def finished(self) -> bool:
        """The whole recording is in the pipeline."""
        return self.source.finished and self.session.backlog == 0

    def close(self) -> None:
        self.http.close()
        self.viewer.close()
        self.recordings.close()
        self.api.should_exit = True
        self._api_thread.join(timeout=5.0)
        self.session.close()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ToolStack]:
    s = ToolStack(tmp_path_factory.mktemp("tools"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(stack: ToolStack, context: Any) -> Browser:
    """The operator's page; ``panel_id`` names its panel."""
    before = set(stack.viewer.panels)
    b = Browser(context, stack.viewer.url)
    b.panel_id = wait_for(lambda: set(stack.viewer.panels) - before, what="its panel").pop()
    return b


def test_record_toggle_writes_a_recording(stack: ToolStack, page: Browser) -> None:
    """The Session folder's toggle starts and stops the REST routes' recording manager.

    The replay is held while the buttons are pressed (a page receiving a live map on this
    machine's software WebGL answers input slowly) and runs while recording (if it has not
    finished: tests run in any order); three PATCH /api/params are recorded in any case."""
    stack.source.pause()
    press(page.page.get_by_role("button", name="Start recording"))
    wait_for(lambda: stack.recordings.info()["recording"], what="the recording to start")
    name = stack.recordings.info()["name"]
    page.page.get_by_text(f"{name}").first.wait_for()
    stack.source.pause(False)
    for speed in (0.21, 0.22, 0.2):
        r = stack.http.patch("/api/params", json={"navigation": {"cruise_speed": speed}})
        assert r.status_code == 200
    wait_for(lambda: stack.recordings.info()["events"] >= 3, what="events recorded")
    page.page.wait_for_timeout(1000)
    stack.source.pause()
    # the panel shows the file growing (name, size on disk in kB, events)
    page.page.get_by_text(" events", exact=False).first.wait_for()
    press(page.page.get_by_role("button", name="Stop recording"))
    page.page.get_by_text(f"Recorded {name}").wait_for()
    assert not stack.recordings.info()["recording"]
    answer = stack.http.get("/api/recordings").json()
    assert answer["current"]["recording"] is False
    listed = {r["name"]: r["bytes"] for r in answer["recordings"]}
    assert listed[name] > 1000
    reader = RecordingReader(stack.recordings.directory / name)
    assert reader.stats.file_bytes == listed[name]
    changes = [e.changes for e in reader.events() if isinstance(e, ParamChange)]
    assert changes[-3:] == [{"navigation": {"cruise_speed": v}} for v in (0.21, 0.22, 0.2)]
    page.page.get_by_role("button", name="Start recording").wait_for()
    stack.source.pause(False)


def test_replay_timeline_seeks_back_and_forth(stack: ToolStack, page: Browser) -> None:
    """Pause, the time slider to the start (the map as it was: empty) and to the end (the
    whole map again), speed, play, restart — from the browser's Replay folder."""
    stack.source.pause(False)
    wait_for(stack.finished, timeout=180.0, what="the whole sample replayed")
    with stack.session.reading() as p:
        full = len(p.map)
    t1 = stack.viewer.replay_span[1]
    press(page.page.get_by_role("button", name="Pause", exact=True))
    wait_for(lambda: stack.source.paused, what="the replay paused")
    thumb = page.slider_thumb("Time [s]")
    thumb.focus()
    thumb.press("Home")  # back to the start: the pipeline starts over, held at t0
    wait_for(lambda: len(stack.session.pipeline.map) == 0, what="the map as at the start")
    wait_for(lambda: stack.viewer.voxels.voxel_count == 0, what="the browser's map emptied")
    page.page.get_by_text("t = 0.0 s of").first.wait_for()
    thumb.press("End")  # forward to the end, as fast as possible, still paused
    wait_for(
        lambda: len(stack.session.pipeline.map) >= full - 700,  # all but the last scan
        timeout=120.0,
        what="the map as at the end",
    )
    assert stack.source.paused
    speed = page.slider_thumb("Speed [×]")
    speed.focus()
    speed.press("ArrowRight")
    wait_for(lambda: stack.source.speed == pytest.approx(1.75), what="speed 1.75x")
    press(page.page.get_by_role("button", name="Play", exact=True))
    wait_for(lambda: not stack.source.paused, what="playing again")
    wait_for(stack.finished, timeout=60.0, what="the end")
    with stack.session.reading() as p:
        assert len(p.map) == full  # the same events give the same map
    press(page.page.get_by_role("button", name="Restart"))
    wait_for(lambda: len(stack.session.pipeline.map) < full, what="the replay restarted")
    stack.source.seek(t1 + 1.0)  # leave the stack as the other tests expect it: finished
    wait_for(stack.finished, timeout=120.0, what="the whole sample replayed again")
    stack.source.set_speed(1.5)

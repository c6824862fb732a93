"""The viewer in a real browser: Debian's chromium driven by Playwright.

One session replays the synthetic corridor drive in real time; the REST API (uvicorn, real
HTTP) and the viewer run over it on free ports on 127.0.0.1. What the browser received is
read from its websocket frames (decoded with :mod:`web.wire`), what it shows from the DOM.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn

from server.app.api.app import create_app
from server.app.auth import TokenGuard
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.sim.harness import CHROMIUM
from server.sim.synthetic import corridor_stream
from web.scene import chunk_name
from web.viewer import Viewer
from web.wire import (
    buffer_sizes,
    decode_frame,
    node_names,
    point_clouds,
    point_counts,
    removed_names,
)

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "test-output"

pytestmark = [
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium: apt-get install -y chromium"
    ),
    pytest.mark.timeout(300),
]


def wait_for(
    predicate: Callable[[], Any], timeout: float = 15.0, what: str = "", page: Any = None
) -> Any:
    """Poll ``predicate`` until it returns something truthy; fail after ``timeout`` s.

    Playwright's sync API delivers page events (websocket frames) only while it runs, so
    with a ``page`` the wait is the page's own ``wait_for_timeout``.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if page is not None:
            page.wait_for_timeout(50)
        else:
            time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what or predicate}")


class Stack:
    """Session + REST API + viewer on free ports."""

    def __init__(self, tmp: Path) -> None:
        # 129 beams a scan and 4000-point chunks: a light page that still fills several
        # chunks within the test (the machine's software WebGL draws every point).
        self.session = Session(
            ReplaySource(lambda: corridor_stream(600, beams=129)), chunk_size=4_000
        )
        self.session.start()
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.api_url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        config = uvicorn.Config(create_app(self.session), log_level="warning")
        self.api = uvicorn.Server(config)
        self._api_thread = threading.Thread(
            target=self.api.run, kwargs={"sockets": [sock]}, daemon=True
        )
        self._api_thread.start()
        self.viewer = Viewer(self.session, port=0, export_dir=tmp).start()
        self.http = httpx.Client(base_url=self.api_url, timeout=5.0)
        wait_for(lambda: self.api.started, what="the REST API to start")

    def close(self) -> None:
        self.http.close()
        self.viewer.close()
        self.api.should_exit = True
        self._api_thread.join(timeout=5.0)
        self.session.close()


class Browser:
    """One page; records every request and, if ``observe``, what its websocket delivered:
    the scene nodes created or updated, the latest point count of each point cloud under
    /map/ and size [bytes] of every node's ``points``, the nodes removed (decoding every
    frame in Python is costly: observe a growing map only briefly); with ``arrays`` also
    the map positions each frame carried (``clouds``: receive time and node -> (N, 3) per
    frame)."""

    def __init__(self, context: Any, url: str, observe: bool = False, arrays: bool = False) -> None:
        self.requests: list[str] = []
        self.nodes: set[str] = set()
        self.points: dict[str, int] = {}
        self.sizes: dict[str, int] = {}
        self.removed: set[str] = set()
        self.arrays = arrays
        self.clouds: list[tuple[float, dict[str, np.ndarray]]] = []
        self.robot_updates: list[float] = []
        self.panel_id: int | None = None
        self.page = context.new_page()
        # the machine is shared and draws WebGL in software: a page may stall for a while
        self.page.set_default_timeout(90_000)
        self.page.on("request", lambda r: self.requests.append(r.url))
        if observe:
            self.page.on("websocket", self._on_websocket)
        self.page.goto(url)
        # A generous wait: on a loaded CI machine the page (software WebGL) starts slowly.
        self.page.get_by_text("Connected").wait_for(timeout=45_000)

    def _on_websocket(self, ws: Any) -> None:
        ws.on("framereceived", self._on_frame)

    def _on_frame(self, payload: Any) -> None:
        if not isinstance(payload, bytes):
            return
        messages = decode_frame(payload, arrays=self.arrays)
        self.nodes |= node_names(messages)
        self.sizes.update(buffer_sizes(messages))
        self.removed |= removed_names(messages)
        now = time.monotonic()
        if self.arrays:
            clouds = point_clouds(messages)
            self.points.update({name: len(xyz) for name, xyz in clouds.items()})
            if clouds:
                self.clouds.append((now, clouds))
        else:
            self.points.update(point_counts(messages))
        for m in messages:
            if m.get("name") == "/robot" and m["type"] == "SetPositionMessage":
                self.robot_updates.append(now)

    def slider_thumb(self, label: str) -> Any:
        """The thumb of the GUI slider labelled ``label``."""
        target = self.page.locator("label", has_text=label).first.get_attribute("for")
        return self.page.locator(f"[id='{target}'] [role=slider]")


def press(locator: Any) -> None:
    """Activate a control from the keyboard (focus, Enter): a pointer click waits for the
    page to composite a frame first, which software WebGL on a loaded machine delays."""
    locator.focus()
    locator.press("Enter")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    s = Stack(tmp_path_factory.mktemp("exports"))
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(stack: Stack, context: Any) -> Browser:
    """The operator's page (not observing frames); ``panel_id`` names its panel."""
    before = set(stack.viewer.panels)
    b = Browser(context, stack.viewer.url)
    b.panel_id = wait_for(lambda: set(stack.viewer.panels) - before, what="its panel").pop()
    return b


@pytest.fixture
def observer(stack: Stack, context: Any) -> Iterator[Browser]:
    """A second page that decodes what its websocket receives, closed after the test."""
    b = Browser(context, stack.viewer.url, observe=True)
    yield b
    b.page.close()


def test_every_pose_change_reaches_the_browser(stack: Stack, observer: Browser) -> None:
    """The EKF pose changes at the odometry rate (10 Hz here); the viewer moves /robot
    every tick (20 Hz) when it changed, so the browser sees each change."""

    def poses() -> int:
        with stack.session.reading() as p:
            return len(p.trajectory)

    wait_for(lambda: observer.robot_updates, what="a first pose update", page=observer.page)
    start, before = len(observer.robot_updates), poses()
    observer.page.wait_for_timeout(2000)
    changes, received = poses() - before, len(observer.robot_updates) - start
    assert changes >= 18, f"only {changes} EKF poses in 2 s"
    assert received >= 0.8 * changes, f"{received} pose updates for {changes} changes"


def test_late_browser_gets_every_chunk(stack: Stack, context: Any) -> None:
    wait_for(lambda: len(stack.viewer.map.names) >= 2, timeout=30.0, what="a second chunk")
    before = set(stack.viewer.panels)
    late = Browser(context, stack.viewer.url, observe=True)
    (late_id,) = wait_for(lambda: set(stack.viewer.panels) - before, what="the late panel")
    try:
        names = set(stack.viewer.map.names)
        wait_for(
            lambda: names <= late.nodes, what="every chunk in the late browser", page=late.page
        )
        _, full = stack.viewer.map.layout(stack.session.pipeline.map.chunk_size)
        wait_for(
            lambda: full in late.points.values(),
            what="a full chunk",
            page=late.page,
        )
    finally:
        late.page.close()
    wait_for(lambda: late_id not in stack.viewer.panels, what="the late browser's panel to go")


def test_controls_lock_per_browser(stack: Stack, page: Browser, context: Any) -> None:
    before = set(stack.viewer.panels)
    other = Browser(context, stack.viewer.url)
    try:
        (new,) = wait_for(lambda: set(stack.viewer.panels) - before, what="the second panel")
        stack.viewer.panels[new].set_locked(True)
        start = other.page.get_by_role("button", name="Start autonomous")
        wait_for(
            start.is_disabled,
            timeout=30.0,  # a whole panel's messages first: 15 s ran out once on a loaded CI
            what="the locked browser's start button",
            page=other.page,
        )
        assert other.page.get_by_role("button", name="Export map (PLY)").is_enabled()
        assert other.page.get_by_role("button", name="Stop", exact=True).is_enabled()
        assert page.page.get_by_role("button", name="Start autonomous").is_enabled()
    finally:
        other.page.close()
    wait_for(lambda: new not in stack.viewer.panels, what="the second panel to go")


def test_operator_token_unlocks_one_browser(stack: Stack, context: Any) -> None:
    before = set(stack.viewer.panels)
    stack.viewer.guard = TokenGuard("s3cret-token")
    other = Browser(context, stack.viewer.url)
    try:
        (guarded,) = wait_for(lambda: set(stack.viewer.panels) - before, what="the guarded panel")
        start = other.page.get_by_role("button", name="Start autonomous")
        wait_for(start.is_disabled, what="a locked start button", page=other.page)
        assert other.page.get_by_role("button", name="Stop", exact=True).is_enabled()
        # the text input sits in the label's row (label > p > div > row)
        label = other.page.locator("label", has_text="Operator token").first
        field = label.locator("xpath=../../..").locator("input").first
        unlock = other.page.get_by_role("button", name="Unlock controls")
        field.fill("wrong")
        field.press("Enter")
        unlock.click()
        wait_for(
            lambda: other.page.get_by_text("Wrong token").count() > 0,
            what="the refusal",
            page=other.page,
        )
        assert start.is_disabled()
        field.fill("s3cret-token")
        field.press("Enter")
        unlock.click()
        wait_for(start.is_enabled, what="the unlocked start button", page=other.page)
    finally:
        stack.viewer.guard = None
        other.page.close()
    wait_for(lambda: guarded not in stack.viewer.panels, what="the guarded panel to go")


def test_a_connect_finishing_after_its_disconnect_leaves_no_panel(
    stack: Stack, context: Any
) -> None:
    """viser runs connect and disconnect callbacks on a thread pool, so a page closed while
    its panel is still being built can be disconnected first; the late panel is dropped."""
    before = set(stack.viewer.panels)
    other = Browser(context, stack.viewer.url)
    (gone,) = wait_for(lambda: set(stack.viewer.panels) - before, what="the panel")
    assert stack.viewer.server is not None
    handle = stack.viewer.server.get_clients()[gone]
    other.page.close()
    wait_for(lambda: gone not in stack.viewer.panels, what="the panel to go")
    stack.viewer._on_disconnect(handle)  # the disconnect that overtook the connect
    stack.viewer._on_connect(handle)  # the connect finishing late
    assert gone not in stack.viewer.panels


def test_slider_changes_rest_params(stack: Stack, page: Browser) -> None:
    before = stack.http.get("/api/params").json()["navigation"]["cruise_speed"]
    assert before == pytest.approx(0.20)
    thumb = page.slider_thumb("Cruise speed")
    thumb.focus()
    for _ in range(5):
        thumb.press("ArrowRight")
    assert thumb.get_attribute("aria-valuenow") == "0.25"
    wait_for(
        lambda: (
            stack.http.get("/api/params").json()["navigation"]["cruise_speed"]
            == pytest.approx(0.25)
        ),
        what="GET /api/params to show cruise_speed 0.25",
    )


def test_rest_patch_moves_the_browsers_slider(stack: Stack, page: Browser) -> None:
    r = stack.http.patch("/api/params", json={"ekf": {"r_x": 0.2}})
    assert r.status_code == 200
    thumb = page.slider_thumb("R x")
    wait_for(
        lambda: thumb.get_attribute("aria-valuenow") == "0.2",
        what="the R x slider to follow PATCH /api/params",
    )
    # an R change re-tunes the whole run: the Status folder follows it to its end
    wait_for(
        lambda: stack.http.get("/api/status").json()["retune"]["state"] == "done",
        what="the re-tune to finish",
    )
    page.page.get_by_text("Re-tune: done, map and trajectory swapped in").wait_for(timeout=10_000)


def test_invalid_value_is_shown_not_applied(stack: Stack, page: Browser) -> None:
    panel = stack.viewer.panels[page.panel_id]
    before = stack.http.get("/api/params").json()["ekf"]["r_y"]
    error = panel.apply_params({"ekf": {"r_y": -1.0}})
    assert "r_y" in error
    page.page.get_by_text("Not applied").wait_for()
    assert stack.http.get("/api/params").json()["ekf"]["r_y"] == before > 0


def test_start_button_changes_status(stack: Stack, page: Browser) -> None:
    # ready, or stopped by a test that ran before (the order is shuffled)
    assert stack.http.get("/api/status").json()["state"] in ("ready", "stopped")
    press(page.page.get_by_role("button", name="Start autonomous"))
    status = wait_for(
        lambda: (s := stack.http.get("/api/status").json())["state"] == "running" and s,
        what="GET /api/status to say running",
    )
    assert status["mode"] == "autonomous"
    page.page.get_by_text("State: running (autonomous)").wait_for()
    press(page.page.get_by_role("button", name="Stop", exact=True))
    wait_for(
        lambda: stack.http.get("/api/status").json()["state"] == "stopped",
        what="GET /api/status to say stopped",
    )


def test_drive_button_holds_a_manual_motion(stack: Stack, page: Browser) -> None:
    page.page.get_by_role("button", name="Start manual").click()
    wait_for(
        lambda: stack.http.get("/api/status").json()["mode"] == "manual",
        what="manual mode",
    )
    forward = page.page.get_by_role("button", name="Forward")
    forward.hover()
    page.page.mouse.down()  # held: the button repeats the dead-man refresh
    try:
        wait_for(
            lambda: stack.http.get("/api/status").json()["command"][0] == pytest.approx(0.2),
            what="the forward command at the speed slider's 0.2 m/s",
            page=page.page,
        )
    finally:
        page.page.mouse.up()
    wait_for(
        lambda: stack.http.get("/api/status").json()["command"] == [0.0, 0.0, 0.0],
        what="the dead-man stop after release",
        page=page.page,
    )
    page.page.get_by_role("button", name="Stop", exact=True).click()


def test_page_loads_nothing_from_outside_and_screenshot(stack: Stack, page: Browser) -> None:
    local = (stack.viewer.url, stack.viewer.url.replace("http", "ws"), "data:", "blob:")
    outside = [u for u in page.requests if not u.startswith(local)]
    assert page.requests and not outside, outside
    OUTPUT.mkdir(exist_ok=True)
    notice = page.page.locator(".mantine-Notification-closeButton")  # "software WebGL"
    for i in range(notice.count()):
        notice.nth(i).dispatch_event("click")  # no wait for a composited frame
    # Look along the corridor from behind the robot, as an operator would.
    panel = stack.viewer.panels[page.panel_id]
    x = stack.session.status()["pose"]["x"]
    panel.client.camera.position = (x - 3.0, -0.8, 1.5)
    panel.client.camera.look_at = (x + 1.0, 0.0, 0.6)
    page.page.wait_for_timeout(1500)
    shot = OUTPUT / "viewer.png"
    page.page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000


def test_plots_folder_draws_the_navigator_state(stack: Stack, page: Browser) -> None:
    """The Plots folder holds the x, y, theta plots and the navigator's state machine."""
    # the folder's own click handler: a pointer click waits for software WebGL to composite
    page.page.get_by_text("Plots", exact=True).dispatch_event("click")
    title = page.page.get_by_text("Navigator state: 0 idle", exact=False)
    wait_for(lambda: title.count() > 0, what="the navigator plot", page=page.page)
    assert page.page.get_by_text("θ [deg]", exact=True).count() == 1


def test_colour_by_along_track_uncertainty(stack: Stack, page: Browser) -> None:
    """The View folder's Colour dropdown offers the pose's along-track s.d.: choosing it
    shows its legend and hands the map layers the filter's s.d. log."""
    before = stack.viewer.view
    try:
        label = page.page.locator("label", has_text="Colour").first
        label.locator("xpath=../../..").locator("input").first.click()
        page.page.get_by_role("option", name="along-track σ").click()
        wait_for(
            lambda: page.page.get_by_text("along-track s.d.", exact=False).count() > 0,
            what="the along-track legend",
            page=page.page,
        )
        assert stack.viewer.view.color_mode == "along-track σ"
        wait_for(
            lambda: stack.viewer.map.pose_std is not None and len(stack.viewer.map.pose_std) > 0,
            what="the s.d. log in the map layer",
        )
    finally:
        stack.viewer.set_view(before)


def test_a_loop_closure_resends_the_chunks_it_moved_and_nothing_else(
    stack: Stack, context: Any
) -> None:
    """A deterministic correction of the past, as a loop closure makes: the trajectory
    moved by 0.3 m sideways over the newest finished chunk's scans. The map re-projects the
    chunks it moved (``MapStore.reproject``); the browser receives those chunks' nodes with
    the moved points, and no other full-resolution node but the growing ones."""
    before_view = stack.viewer.view
    stack.viewer.set_view(replace(before_view, full_res_s=120.0))  # every chunk as a node
    _, per_node = stack.viewer.map.layout(stack.session.pipeline.map.chunk_size)
    assert per_node == stack.session.pipeline.map.chunk_size  # one node per chunk here
    wait_for(lambda: len(stack.session.pipeline.map.chunks) >= 3, timeout=30.0, what="3 chunks")
    index = len(stack.session.pipeline.map.chunks) - 2  # finished, inside the window
    target = chunk_name(index)
    b = Browser(context, stack.viewer.url, observe=True, arrays=True)
    try:
        wait_for(lambda: target in b.points, timeout=45.0, what=target, page=b.page)
        before = next(c[target] for _, c in reversed(b.clouds) if target in c).copy()
        with stack.session.reading() as p:
            t_a, t_b = p.map.chunks[index].t_span
            growing = len(p.map.chunks) - 1  # the open chunk (and any after it) grows

            def corrected(t: np.ndarray) -> np.ndarray:
                # whole scans: one lasts 13 ms, they come 100 ms apart
                poses = p.trajectory.interpolate(t)
                poses[(t >= t_a - 0.02) & (t <= t_b + 0.02), 1] += 0.3
                return poses

            moved = p.map.reproject(corrected, 0.01, p.reproject_lever_m()).changed
            expected = p.map.chunks[index].project().xyz
        fixed = time.monotonic()
        # a scan split between two chunks moves both: the neighbours may move too, and
        # the chunk after the target may be the growing one by now
        assert index in moved and set(moved) <= {index - 1, index, index + 1}
        wanted = {chunk_name(i) for i in moved}

        def resent() -> set[str]:
            return {n for t, c in b.clouds if t >= fixed for n in c if n.startswith("/map/chunk")}

        # the page decodes every frame in Python: on a loaded machine the re-send of a
        # grown map's chunks has taken over 30 s (a CI run at 790 s against 668 s)
        wait_for(
            lambda: wanted <= resent(), timeout=60.0, what="the moved chunks re-sent", page=b.page
        )
        after = next(c[target] for _, c in reversed(b.clouds) if target in c)
        np.testing.assert_array_equal(after, expected)
        shift = after - before
        assert np.allclose(shift[:, 1], 0.3, atol=1e-3) and np.allclose(shift[:, [0, 2]], 0.0)

        def grew(name: str) -> bool:
            # sent after the correction with more points than the page had before it (a
            # chunk finished just before the correction may still be on its way)
            old = [c[name] for t, c in b.clouds if t < fixed and name in c]
            new = next(c[name] for t, c in b.clouds if t >= fixed and name in c)
            return not old or len(new) > len(old[-1])

        others = {
            n for n in resent() - wanted if int(n.rsplit("_", 1)[1]) < growing and not grew(n)
        }
        assert not others, f"re-sent without being moved or growing: {sorted(others)}"
    finally:
        b.page.close()
        stack.viewer.set_view(before_view)

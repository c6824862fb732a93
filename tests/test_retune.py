"""Whole-history re-tuning over real HTTP: a PATCH re-runs every event so far in the
background, shows its progress in ``/api/status``, swaps in a pipeline equal bit for bit to
``replay --params`` of the session's recording, a newer PATCH cancels an older re-run, and
a navigation change starts none."""

import json
import time

import numpy as np
import pytest
import requests

from server.app.api.app import create_app
from server.app.cli.main import main as cli
from server.app.recordings import RecordingManager
from server.app.retune import SWAP_TAIL, RetuneJob, RetuneState
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.core.event_log import EventLog
from server.core.landmarks.detection import to_json
from server.core.params import (
    ESTIMATION_SECTIONS,
    LANDMARK_INPUT_FIELDS,
    LandmarkParams,
    Params,
)
from server.core.pipeline import Pipeline
from server.io.recording import RecordingReader
from server.io.replay import replay_fast, retuned
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream

#: Seconds of the drive mapped (as fast as the session takes them) before the test's PATCH.
HISTORY_S = 60.0
#: Replay pace while the re-run goes on [x real time]: live mapping meanwhile.
LIVE_SPEED = 5.0
SCALE = {"robot": {"odometry_scale": {"forward": 1.1}}}
#: The live session's parameters: the increment filter without the smoother, whose
#: trajectory is the scaled odometry's, so that a forward scale shows as exactly x / 1.1
#: (slam and the smoother re-run in test_a_smoother_retune_ends_with_the_pipeline_a_replay_gives).
BASE = Params().updated({"ekf": {"mode": "increment"}, "smoother": {"enabled": False}})


def test_every_parameter_section_decides_whether_it_retunes():
    """A new section of Params must be put in ESTIMATION_SECTIONS or named here."""
    assert set(Params.model_fields) - set(ESTIMATION_SECTIONS) == {"navigation"}
    assert set(ESTIMATION_SECTIONS) <= set(Params.model_fields)


#: A value for every detection-only field of ``landmarks``, each unlike its default.
DETECTION_CHANGE = {
    "extractor": "split_merge",
    "k_pp": 0.2,
    "k_pl": 0.08,
    "failure_limit": 3,
    "k_pp_sweep": 0.4,
    "grow_gap_m": 1.0,
    "grow_occluded_m": 1.0,
    "min_points": 20,
    "min_length_m": 2.0,
    "corner_angle_min_deg": 45.0,
    "corner_gate_m": 0.4,
    "corner_reach_m": 0.1,
    "corner_min_points": 30,
    "corner_merge_m": 1.0,
    "merge_angle_deg": 6.0,
    "merge_offset_m": 0.1,
    "merge_gap_m": 1.0,
    "point_sigma_m": 0.02,
}


def test_detection_parameters_change_nothing_stepping_produces():
    """What :func:`estimation_changed` leaves out of a re-run must not change the estimate:
    two pipelines, every detection-only field of ``landmarks`` changed in one, step a
    drive in ``slam`` mode with the smoother on to the same trajectories and map."""
    assert set(DETECTION_CHANGE) | set(LANDMARK_INPUT_FIELDS) == set(LandmarkParams.model_fields)
    base = Params().updated({"ekf": {"mode": "slam"}, "smoother": {"enabled": True}})
    other = base.updated({"landmarks": DETECTION_CHANGE})
    assert all(getattr(other.landmarks, k) != getattr(base.landmarks, k) for k in DETECTION_CHANGE)
    runs = []
    for params in (base, other):
        p = Pipeline(params)
        for event in corridor_stream(40.0, drift_rad_per_m=0.01):
            p.step(event)
        p.flush()
        runs.append(p)
    np.testing.assert_array_equal(runs[0].trajectory.array, runs[1].trajectory.array)
    np.testing.assert_array_equal(runs[0].map.points(), runs[1].map.points())
    assert runs[0].smoother is not None and runs[0].smoother.stats.updates > 0
    np.testing.assert_array_equal(runs[0].smoother.trajectory(), runs[1].smoother.trajectory())
    assert to_json(runs[0].landmarks()) != to_json(runs[1].landmarks())


def test_a_smoother_retune_ends_with_the_pipeline_a_replay_gives():
    """A re-run in ``slam`` mode with the smoother leaves the map behind the smoother
    until it swaps (``Pipeline.catch_up``) and brings it level just before; fed the rest
    of the drive and flushed, the swapped pipeline has the trajectories and the map, bit
    for bit, of one run over the whole drive with the new parameters (``replay --params``)."""
    base = Params().updated({"ekf": {"mode": "slam"}, "smoother": {"enabled": True}})
    events = list(corridor_stream(40.0, drift_rad_per_m=0.01))
    half = len(events) // 2
    history = EventLog()
    for event in events[:half]:
        history.append(event)
    swapped: list[Pipeline] = []

    def swap(job: RetuneJob, pipeline: Pipeline, fed: int) -> bool:
        sm = pipeline.smoother
        assert sm is not None and sm.stats.updates > 10 and fed > half - SWAP_TAIL
        level = pipeline.map.project(poses_at=sm.poses_at).xyz
        assert np.abs(pipeline.map.project().xyz - level).max() <= base.smoother.reproject_m
        for event in retuned(job.history.events(fed), job.override):
            pipeline.step(event)
        swapped.append(pipeline)
        return True

    job = RetuneJob(history, base, SCALE, chunk_size=20_000)
    job.run(swap)
    assert job.state is RetuneState.DONE, job.error
    (retuned_p,) = swapped
    for event in events[half:]:
        retuned_p.step(event)
    retuned_p.flush()
    replay = Pipeline(base.updated(SCALE), chunk_size=20_000)
    for event in retuned(events, SCALE):
        replay.step(event)
    replay.flush()
    for name in ("trajectory", "odometry_trajectory"):
        np.testing.assert_array_equal(
            getattr(retuned_p, name).array, getattr(replay, name).array, err_msg=name
        )
    np.testing.assert_array_equal(retuned_p.best_trajectory().array, replay.best_trajectory().array)
    np.testing.assert_array_equal(retuned_p.map.points(), replay.map.points())
    np.testing.assert_array_equal(retuned_p.map.field("t"), replay.map.field("t"))


def _wait(cond, timeout: float = 60.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


@pytest.fixture
def live(tmp_path):
    """A session replaying a 240 s corridor drive, recorded from its first event: fast up
    to HISTORY_S, then at LIVE_SPEED; served over HTTP."""
    path = tmp_path / "session.mcap"
    source = ReplaySource(lambda: corridor_stream(240.0), speed=LIVE_SPEED)
    source.seek(HISTORY_S)
    session = Session(source, BASE)
    recorder = RecordingManager(session, tmp_path)
    recorder.start(path=path)
    session.start()
    with serve(create_app(session)) as url:
        _wait(lambda: session.pipeline.now >= HISTORY_S, what="the history")
        _wait(lambda: session.backlog < 20, what="the session to catch up")
        yield url, session, source, recorder, path
    session.close()
    if recorder.recorder is not None:
        recorder.stop()


def _status(url: str) -> dict:
    return requests.get(f"{url}/api/status", timeout=10).json()["retune"]


def _finish(session: Session, source: ReplaySource) -> None:
    """Let the rest of the drive through as fast as possible, then end the session."""
    source.set_speed(None)
    _wait(lambda: source.finished and session.backlog == 0, what="the end of the drive")
    session.close()


def _fresh_run(session: Session, override: dict) -> Pipeline:
    """A fresh pipeline over the session's whole history with ``override`` (the re-tune's
    rule), not flushed: as the live one."""
    p = Pipeline(BASE.updated(override))
    for event in retuned(session.history.events(), override):
        p.step(event)
    return p


def test_patch_retunes_the_whole_history_as_replay_params_does(live, tmp_path, capsys):
    url, session, source, recorder, path = live
    before = session.pipeline.trajectory.array.copy()
    r = requests.patch(f"{url}/api/params", json=SCALE, timeout=10)
    assert r.status_code == 200, r.text
    seen = []
    _wait(lambda: seen.append(_status(url)) or seen[-1]["state"] != "running", what="re-tune")
    assert seen[0]["runs"] == 1
    assert any(s["state"] == "running" and 0.0 <= s["progress"] < 1.0 for s in seen), seen
    progress = [s["progress"] for s in seen]
    assert progress == sorted(progress)
    assert seen[-1]["state"] == "done" and seen[-1]["progress"] == 1.0, seen[-1]
    t_done = session.pipeline.now  # the swap came before this event time
    assert seen[-1]["events"] > HISTORY_S * 40  # the whole history and what came meanwhile
    # the past itself changed: the first 60 s of the drive are now 1/1.1 as long
    after = session.pipeline.trajectory.array
    k = np.searchsorted(before[:, 0], 60.0)
    np.testing.assert_array_equal(after[:k, 0], before[:k, 0])
    np.testing.assert_allclose(after[:k, 1], before[:k, 1] / 1.1, rtol=1e-9, atol=1e-12)
    assert not np.array_equal(after[:k, 1], before[:k, 1])

    _finish(session, source)
    assert recorder.stop()["dropped"] == 0
    live_p = session.pipeline
    live_p.flush()
    replay = replay_fast(path, SCALE).pipeline
    assert replay.counts == live_p.counts
    for name in ("trajectory", "odometry_trajectory", "northstar_trajectory"):
        np.testing.assert_array_equal(
            getattr(live_p, name).array, getattr(replay, name).array, err_msg=name
        )
    np.testing.assert_array_equal(live_p.map.points(), replay.map.points())
    np.testing.assert_array_equal(live_p.map.field("t"), replay.map.field("t"))
    assert live_p.params == replay.params
    # the command line, with the PATCH as --params and without: a recorded estimation
    # change holds over the whole run (server.io.replay), so the plain replay is the same
    params_file = tmp_path / "scale.json"
    params_file.write_text(json.dumps(SCALE))
    capsys.readouterr()
    for extra in (["--params", str(params_file)], []):
        assert cli(["replay", str(path), "--fast", "--json", *extra]) == 0
        fig = json.loads(capsys.readouterr().out)
        assert fig["points"] == len(live_p.map) and fig["scans"] == live_p.counts.scans
        pose = fig["final_pose"]
        assert [pose["x"], pose["y"], pose["theta"]] == live_p.pose.tolist(), extra
    # the recorder's /pose follows the swapped-in pipeline
    poses = RecordingReader(path).ekf_poses()
    after = poses[poses[:, 0] > t_done]
    traj = live_p.trajectory.array
    row = {t: i for i, t in enumerate(traj[:, 0].tolist())}
    assert len(after) > 100
    np.testing.assert_array_equal(after, traj[[row[t] for t in after[:, 0].tolist()]])


def test_a_second_patch_cancels_the_first(live):
    url, session, source, _, _ = live
    first = {"ekf": {"q_wheel_rel": 0.01}, **SCALE}
    second = {"robot": {"odometry_scale": {"forward": 0.9}}}
    # back to back: the first re-run (a minute of history) is still going
    assert requests.patch(f"{url}/api/params", json=first, timeout=10).status_code == 200
    assert requests.patch(f"{url}/api/params", json=second, timeout=10).status_code == 200
    _wait(lambda: _status(url)["state"] != "running", what="re-tune")
    st = _status(url)
    assert (st["state"], st["runs"], st["cancelled"]) == ("done", 2, 1), st
    _finish(session, source)
    # in force over the whole history: the second scale and the first change's Q
    override = {"ekf": {"q_wheel_rel": 0.01}, **second}
    assert session.pipeline.params == BASE.updated(override)
    np.testing.assert_array_equal(
        session.pipeline.trajectory.array, _fresh_run(session, override).trajectory.array
    )


def test_a_detection_patch_redetects_without_a_retune(live):
    """A gate of detection alone needs no re-run: the next ``/api/landmarks`` uses it;
    a field of the wall-base reduction (read by the filter and the smoother) re-runs."""
    url, session, _, _, _ = live
    before = session.pipeline
    walls = requests.get(f"{url}/api/landmarks", timeout=10).json()["walls"]
    assert len(walls) >= 2
    r = requests.patch(f"{url}/api/params", json={"landmarks": {"min_length_m": 99.0}})
    assert r.status_code == 200
    assert requests.get(f"{url}/api/landmarks", timeout=10).json()["walls"] == []
    st = _status(url)
    assert (st["state"], st["runs"]) == ("idle", 0), st
    assert session.pipeline is before
    band = {"landmarks": {"wall_floor_clearance_m": 0.1}}
    assert requests.patch(f"{url}/api/params", json=band, timeout=10).status_code == 200
    assert _status(url)["runs"] == 1


def test_a_navigation_patch_starts_no_retune(live):
    url, session, _, _, _ = live
    before = session.pipeline
    r = requests.patch(f"{url}/api/params", json={"navigation": {"cruise_speed": 0.3}})
    assert r.status_code == 200
    st = _status(url)
    assert (st["state"], st["runs"]) == ("idle", 0), st
    # an estimation change to the value in force is no change either
    same = {"ekf": {"r_theta": session.params.ekf.r_theta}}
    assert requests.patch(f"{url}/api/params", json=same, timeout=10).status_code == 200
    assert _status(url)["runs"] == 0
    assert session.pipeline is before and session.params.navigation.cruise_speed == 0.3

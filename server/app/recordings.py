"""Recording a live session: named recordings in the recordings folder, and headless mode.

A :class:`RecordingManager` starts and stops one :class:`McapRecorder` on a session (the
REST toggle, the viewer's button and ``run --record`` all use it). Names given over REST
are file names inside the recordings folder only: letters, digits, ``.``, ``_`` and ``-``,
at most 100 characters, starting with a letter or a digit (so no name reads as a
command-line option: ``--help``, ``-``); ``.mcap`` is appended when missing. Anything else
(a slash, ``..``, an absolute path) is refused with :class:`RecordingNameError`. With no
name the recording is named after the local date and time to the millisecond and a
counter of this process (``2026-12-14_21-40-05.123_1.mcap``): two started in the same
millisecond differ, and a name taken by another process is skipped for the next.

A recording started with the session (``run --record``, ``record``) holds every event
the pipeline consumed, so ``replay --fast`` reproduces the run bit for bit. One started
mid-run begins with the pipeline's parameters at that moment, but not its state (pose,
map): its replay is a new run from the first recorded event.

``robotino-slam record --duration S [--out PATH]`` (:func:`main_record`) is the headless
recording mode: the application with no viewer, the autonomous navigator, S seconds of
recording, then the robot stopped and the file closed.
"""

from __future__ import annotations

import re
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from server.app.session import Session
from server.io.recording import McapRecorder, RecordingError, RecordingExistsError

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")
#: Default names tried before giving up when every one is taken (by other processes).
DEFAULT_NAME_TRIES = 100


class RecordingNameError(ValueError):
    """A recording name that is not a plain file name inside the recordings folder."""


def default_name(attempt: int = 0) -> str:
    """A new recording name: the local date and time to the millisecond, then ``attempt``.
    The file is created exclusively, so names never collide: while a name is taken (by
    this process or another) the manager tries the next ``attempt``."""
    now = datetime.now()
    return f"{now:%Y-%m-%d_%H-%M-%S}.{now.microsecond // 1000:03d}_{attempt}.mcap"


def recording_path(directory: Path, name: str | None, attempt: int = 0) -> Path:
    """The file for recording ``name`` in ``directory`` (see the module docstring); with
    no name, the default name's ``attempt`` (:func:`default_name`)."""
    name = default_name(attempt) if name is None else name
    if not NAME_RE.fullmatch(name) or ".." in name:
        raise RecordingNameError(
            f"invalid recording name {name!r}: use 1-100 letters, digits, '.', '_' or '-', "
            "starting with a letter or a digit, no folders"
        )
    if not name.endswith(".mcap"):
        name += ".mcap"
    root = directory.resolve()
    path = (root / name).resolve()
    if path.parent != root:
        raise RecordingNameError(f"invalid recording name {name!r}: outside {directory}")
    return path


class RecordingManager:
    """At most one recording at a time on ``session``, in ``directory`` by default."""

    def __init__(self, session: Session, directory: Path | str = Path("recordings")) -> None:
        self.session = session
        self.directory = Path(directory)
        self.recorder: McapRecorder | None = None
        self.started_utc: str | None = None
        self._lock = threading.Lock()

    def start(self, name: str | None = None, path: Path | None = None) -> dict[str, Any]:
        """Start recording to ``name`` in the folder, or to ``path`` (CLI only: any file).

        Raises RecordingError when a recording is running or the file cannot be created
        (it never overwrites one), RecordingNameError for a bad name.
        """
        with self._lock:
            if self.recorder is not None:
                raise RecordingError(f"already recording to {self.recorder.path.name}")
            tries = DEFAULT_NAME_TRIES if path is None and name is None else 1
            for attempt in range(tries):
                target = (
                    Path(path)
                    if path is not None
                    else recording_path(self.directory, name, attempt)
                )
                try:
                    with self.session.reading() as pipeline:
                        # under the session lock: the recorder sees the params in force and
                        # every event after them, none twice
                        # the session, not this pipeline: a re-tune swaps in another one
                        recorder = McapRecorder(target, pipeline.params, pipeline=self.session)
                        self.session.add_recorder(recorder)
                    break
                except RecordingExistsError:
                    if attempt == tries - 1:
                        raise
            self.recorder = recorder
            self.started_utc = datetime.now(UTC).isoformat()
            return self.info()

    def stop(self) -> dict[str, Any]:
        """Stop recording; the file is complete (summary and footer written)."""
        with self._lock:
            recorder = self.recorder
            if recorder is None:
                raise RecordingError("not recording")
            self.session.remove_recorder(recorder)
            info = self.info()
            self.recorder = None
            self.started_utc = None
            counts = recorder.close()
            info.update(_counts(counts), bytes=recorder.path.stat().st_size, recording=False)
            return info

    def info(self) -> dict[str, Any]:
        """The recording in progress (``recording`` false when there is none)."""
        rec = self.recorder
        if rec is None:
            return {"recording": False}
        return {
            "recording": True,
            "name": rec.path.name,
            "path": str(rec.path),
            "started_utc": self.started_utc,
            **_counts(rec.counts),
        }

    def write_truth(self, t: float, x: float, y: float, theta: float) -> None:
        """Record a simulator's true pose (t [s] session time, x, y [m], theta [rad], the
        estimator's frame) into the recording in progress; nothing when there is none.
        Any thread: under the manager's lock, so a pose never reaches a closed recorder."""
        with self._lock:
            if self.recorder is not None:
                self.recorder.write_truth(t, x, y, theta)

    def list(self) -> list[dict[str, Any]]:
        """The recordings in the folder, newest first: name, bytes, modified (UTC)."""
        if not self.directory.is_dir():
            return []
        files = sorted(self.directory.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
        return [
            {
                "name": p.name,
                "bytes": p.stat().st_size,
                "modified_utc": datetime.fromtimestamp(p.stat().st_mtime, UTC).isoformat(),
            }
            for p in reversed(files)
        ]

    def close(self) -> None:
        """Stop the recording in progress, if any."""
        if self.recorder is not None:
            self.stop()


def _counts(c: Any) -> dict[str, Any]:
    return {
        "events": c.events,
        "truth": c.truth,
        "chunks": c.chunks,
        "dropped": c.dropped,
        "by_topic": dict(c.by_topic),
    }


def record_session(
    session: Session, manager: RecordingManager, duration_s: float, out: Path | None
) -> dict[str, Any]:
    """Record ``duration_s`` [s] of autonomous driving on a started session; stop the
    robot, close the file and return what was recorded (path, counts)."""
    if not duration_s > 0:
        raise ValueError(f"duration must be > 0 s, got {duration_s}")
    manager.start(path=out)
    try:
        session.start_run("autonomous")
        time.sleep(duration_s)
    except KeyboardInterrupt:
        pass  # Ctrl-C ends the recording early, cleanly
    finally:
        try:
            session.stop_run()
        finally:
            info = manager.stop()
    return info

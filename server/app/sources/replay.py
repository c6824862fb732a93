"""The replay source: events from a recording (or any event iterable) at a chosen pace.

``speed`` 1.0 replays in real time (the gaps between the events' own time stamps, scaled),
``None`` as fast as the session takes them. Pause, speed, seek and rewind are for the
viewer's timeline (:mod:`web.timeline`); ``events`` is a factory: each call reads the
recording afresh from its start. Drive commands are not sent anywhere: a replay moves no robot.

Seeking: :meth:`ReplaySource.seek` forward emits the events up to the target time as fast
as the session takes them, then goes on at ``speed`` (or stays paused). Backward,
:meth:`ReplaySource.rewind` starts the recording again, *held* before its first event
until :meth:`ReplaySource.release`, so that the session can replace its pipeline in
between; an event of the run before the rewind that had not been emitted yet is dropped
(each run has a generation number, checked under a lock at every emit).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

from server.app.sources import Clock, DeviceStatus, Emit
from server.core.events import DriveCommand, Event


class ReplaySource:
    """See the module docstring."""

    name = "replay"

    def __init__(
        self,
        events: Callable[[], Iterable[Event]],
        speed: float | None = 1.0,
        label: str = "events",
    ) -> None:
        if speed is not None and not speed > 0:
            raise ValueError(
                f"replay speed must be > 0 (or None for as fast as possible), got {speed}"
            )
        self._events = events
        self.speed = speed
        self.label = label
        self.replayed = 0
        self._finished = False
        self._rebase = threading.Event()
        self._paused = threading.Event()
        self._restart = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error = ""
        #: Time stamp [s] of the last event emitted (nan before the first).
        self.position = float("nan")
        self._target: float | None = None
        self._hold = threading.Event()
        self._emit_lock = threading.Lock()
        self._generation = 0

    def start(self, emit: Emit, clock: Clock) -> None:
        """Start the replay thread."""
        self._thread = threading.Thread(target=self._run, args=(emit,), name="replay", daemon=True)
        self._thread.start()

    def send_command(self, command: DriveCommand) -> None:
        """A replay moves nothing."""

    def devices(self) -> dict[str, DeviceStatus]:
        """The recording as the one device."""
        if self._error:
            return {"replay": DeviceStatus(False, f"{self.label}: {self._error}")}
        state = "finished" if self._finished else "paused" if self._paused.is_set() else "playing"
        return {"replay": DeviceStatus(True, f"{self.label}: {state}, {self.replayed} events")}

    @property
    def connected(self) -> bool:
        """A replay is always connected."""
        return True

    @property
    def battery_voltage(self) -> float | None:
        """A replay has no battery."""
        return None

    @property
    def finished(self) -> bool:
        """True once every event was emitted."""
        return self._finished

    def pause(self, paused: bool = True) -> None:
        """Hold (or resume) the replay."""
        if paused:
            self._paused.set()
        else:
            self._paused.clear()

    def set_speed(self, speed: float | None) -> None:
        """Change the pace mid-run (None: as fast as possible); time runs on from here."""
        if speed is not None and not speed > 0:
            raise ValueError(
                f"replay speed must be > 0 (or None for as fast as possible), got {speed}"
            )
        self.speed = speed
        self._rebase.set()

    @property
    def paused(self) -> bool:
        """True while the replay is held by :meth:`pause`."""
        return self._paused.is_set()

    def seek(self, t: float) -> None:
        """Emit, as fast as possible, every event before time ``t`` [s] (forward only; see
        :meth:`rewind`); paused or not, the replay stays so."""
        self._target = t

    def rewind(self, t: float) -> None:
        """Start again from the first event and seek to ``t`` [s], held before the first
        event until :meth:`release` (replace the pipeline in between)."""
        with self._emit_lock:
            self._generation += 1
            self._hold.set()
            self._target = t
            self._restart.set()

    def release(self) -> None:
        """Let a rewound replay start."""
        self._hold.clear()

    def close(self) -> None:
        """Stop the replay thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self, emit: Emit) -> None:
        while not self._stop.is_set():
            while self._hold.is_set() and not self._stop.is_set():
                self._stop.wait(0.02)
            with self._emit_lock:
                self._restart.clear()
                generation = self._generation
            self._finished = False
            self.replayed = 0
            self.position = float("nan")
            try:
                self._play(emit, generation)
            except Exception as exc:  # a truncated or corrupt recording: show it, keep what came
                self._error = f"{type(exc).__name__}: {exc}"
            self._finished = True
            while not (self._stop.is_set() or self._restart.is_set()):
                self._stop.wait(0.05)

    def _play(self, emit: Emit, generation: int) -> None:
        wall0 = time.monotonic()
        t0: float | None = None
        for event in self._events():
            if self._stop.is_set() or self._restart.is_set():
                return
            if self._target is not None and event.t >= self._target:
                self._target, t0 = None, None  # arrived: go on at the pace from here
            while self._paused.is_set() and self._target is None and not self._stop.is_set():
                if self._restart.is_set():
                    return
                self._stop.wait(0.05)
                wall0, t0 = time.monotonic(), None  # resume without catching up
            if self._rebase.is_set():
                self._rebase.clear()
                t0 = None
            if self._target is not None:
                t0 = None  # seeking: no pacing
            elif self.speed is not None:
                if t0 is None:
                    t0, wall0 = event.t, time.monotonic()
                delay = (event.t - t0) / self.speed - (time.monotonic() - wall0)
                if delay > 0:
                    self._stop.wait(delay)
            with self._emit_lock:
                if generation != self._generation:
                    return  # rewound meanwhile: this event belongs to the old run
                emit(event)
            self.position = event.t
            self.replayed += 1

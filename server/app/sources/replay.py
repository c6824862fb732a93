"""The replay source: events from a recording (or any event iterable) at a chosen pace.

``speed`` 1.0 replays in real time (the gaps between the events' own time stamps, scaled),
``None`` as fast as the session takes them; :meth:`ReplaySource.set_speed` changes the pace
mid-run. ``events`` is a factory: each call reads the recording afresh from its start.
Drive commands are not sent anywhere: a replay moves no robot.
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
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error = ""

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
        state = "finished" if self._finished else "playing"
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

    def set_speed(self, speed: float | None) -> None:
        """Change the pace mid-run (None: as fast as possible); time runs on from here."""
        if speed is not None and not speed > 0:
            raise ValueError(
                f"replay speed must be > 0 (or None for as fast as possible), got {speed}"
            )
        self.speed = speed
        self._rebase.set()

    def close(self) -> None:
        """Stop the replay thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self, emit: Emit) -> None:
        try:
            self._play(emit)
        except Exception as exc:  # a truncated or corrupt recording: show it, keep what came
            self._error = f"{type(exc).__name__}: {exc}"
        self._finished = True

    def _play(self, emit: Emit) -> None:
        wall0 = time.monotonic()
        t0: float | None = None
        for event in self._events():
            if self._stop.is_set():
                return
            if self._rebase.is_set():
                self._rebase.clear()
                t0 = None
            if self.speed is not None:
                if t0 is None:
                    t0, wall0 = event.t, time.monotonic()
                delay = (event.t - t0) / self.speed - (time.monotonic() - wall0)
                if delay > 0:
                    self._stop.wait(delay)
            emit(event)
            self.replayed += 1

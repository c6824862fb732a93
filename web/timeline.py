"""The replay timeline (``robotino-slam replay FILE --viewer``): one browser's Replay folder.

Controls: *Time [s]* (the recording's span), *Play* / *Pause*, *Speed [×]* (0.25 to 20)
and *Restart*. Dragging the time slider shows the map and the robot as they were at that
time: forward, the replay emits the events up to it as fast as the session takes them
(:meth:`ReplayControl.seek`); backward, the replay is rewound (held at its start), the
session's pipeline replaced by an empty one with the parameters in force, and the events
up to the time replayed again (:func:`go_to`). Playing or paused, the replay stays so.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

import viser

SPEED_MIN, SPEED_MAX = 0.25, 20.0
#: A slider the user touched this recently [s] is not moved by :meth:`TimelineFolder.sync`.
USER_EDIT_GRACE_S = 1.0


class ReplayControl(Protocol):
    """What the timeline needs of the replay source
    (:class:`server.app.sources.replay.ReplaySource`)."""

    position: float
    speed: float | None

    @property
    def paused(self) -> bool:
        """Held by :meth:`pause`."""

    @property
    def finished(self) -> bool:
        """Every event was emitted."""

    def pause(self, paused: bool = True) -> None:
        """Hold (or resume) the replay."""

    def set_speed(self, speed: float | None) -> None:
        """Times real time."""

    def seek(self, t: float) -> None:
        """Emit the events before ``t`` [s] as fast as possible (forward)."""

    def rewind(self, t: float) -> None:
        """Start again, held, then seek to ``t`` [s]."""

    def release(self) -> None:
        """Let a rewound replay start."""


class Resettable(Protocol):
    """The session: :meth:`server.app.session.Session.reset_pipeline`."""

    def reset_pipeline(self) -> None:
        """A new, empty pipeline with the parameters in force."""


def go_to(replay: ReplayControl, session: Resettable, t: float) -> None:
    """Show the map and robot as at time ``t`` [s] (module docstring)."""
    if math.isfinite(replay.position) and t >= replay.position:
        replay.seek(t)
        return
    replay.rewind(t)
    try:
        session.reset_pipeline()
    finally:
        replay.release()


class TimelineFolder:
    """The Replay folder of one browser."""

    def __init__(
        self,
        gui: viser.GuiApi,
        replay: ReplayControl,
        session: Resettable,
        span: tuple[float, float],
    ) -> None:
        self.replay = replay
        self.session = session
        self.span = span
        t0, t1 = span
        with gui.add_folder("Replay"):
            self.time = gui.add_slider("Time [s]", t0, max(t1, t0 + 0.1), 0.1, t0)
            self.time.on_update(self._on_time)
            self.play = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.play.on_click(lambda _: self.toggle())
            self.speed = gui.add_slider(
                "Speed [×]", SPEED_MIN, SPEED_MAX, 0.25, replay.speed or SPEED_MAX
            )
            self.speed.on_update(self._on_speed)
            restart = gui.add_button("Restart", icon=viser.Icon.PLAYER_SKIP_BACK)
            restart.on_click(lambda _: go_to(self.replay, self.session, self.span[0]))
            self.markdown = gui.add_markdown("")
        self._text = ""

    def toggle(self) -> None:
        """Play or pause."""
        self.replay.pause(not self.replay.paused)
        self.sync()

    def _on_time(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            go_to(self.replay, self.session, float(self.time.value))

    def _on_speed(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.replay.set_speed(float(self.speed.value))

    def sync(self) -> None:
        """Show the replay's time, state and speed (skipping a slider being dragged)."""
        r = self.replay
        pos = r.position if math.isfinite(r.position) else self.span[0]
        if time.time() - self.time.update_timestamp > USER_EDIT_GRACE_S:
            self.time.value = min(max(round(pos, 1), self.time.min), self.time.max)
        label = "Play" if r.paused else "Pause"
        if self.play.label != label:
            self.play.label = label
            self.play.icon = viser.Icon.PLAYER_PLAY if r.paused else viser.Icon.PLAYER_PAUSE
        state = "finished" if r.finished else "paused" if r.paused else "playing"
        speed = f"{r.speed:g}×" if r.speed else "as fast as possible"
        text = f"**t = {pos - self.span[0]:.1f} s** of {self.span[1] - self.span[0]:.1f} s · "
        text += f"{state} · {speed}"
        if text != self._text:
            self._text = text
            self.markdown.content = text

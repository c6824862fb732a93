"""Event sources: what feeds a session's pipeline.

A source turns what it senses into :mod:`server.core.events` and applies the drive commands
the pipeline returns. The session only knows the :class:`Source` protocol.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from server.core.events import DriveCommand, Event

#: Called by a source (from any of its threads) for each event it produces.
Emit = Callable[[Event], None]
#: The session's clock: seconds since the session started.
Clock = Callable[[], float]


@dataclass(frozen=True)
class DeviceStatus:
    """One device's health as users see it: ``ok`` and a human-readable ``detail``.

    ``critical``: losing it stops the robot and faults the session (the robot itself);
    a non-critical device (laser, NorthStar) is flagged and the run goes on without it.
    ``dropped``: malformed answers or frames from it, dropped and counted since the start.
    """

    ok: bool
    detail: str
    critical: bool = True
    dropped: int = 0


class Source(Protocol):
    """What a session needs of a source."""

    #: A short name for status pages ("live", "replay", ...).
    name: str

    def start(self, emit: Emit, clock: Clock) -> None:
        """Start producing events; returns once the source's threads run."""

    def send_command(self, command: DriveCommand) -> None:
        """Apply a drive command (a no-op for sources that cannot move anything)."""

    def devices(self) -> dict[str, DeviceStatus]:
        """Each device's health, by name."""

    @property
    def connected(self) -> bool:
        """True once every required device has answered at least once."""

    @property
    def battery_voltage(self) -> float | None:
        """The robot's battery voltage [V], None when the source has no battery."""

    @property
    def finished(self) -> bool:
        """True when the source has no more events (a replay that reached its end)."""

    def close(self) -> None:
        """Stop the robot (zero velocity first), stop producing events, release devices."""

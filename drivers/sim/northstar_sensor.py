"""The simulated robot's NorthStar 2 detector: the fitted error model or an ideal one.

:func:`make_northstar` builds :class:`drivers.sim.northstar_model.NorthStarModel` from a
world file's ``"northstar"`` rooms, or, for noise-free runs, :class:`IdealNorthStar`, which
reports the exact pose in the nearest room's NorthStar frame (no bias, no noise, x/y not
scaled) with the same reach rule.
"""

from __future__ import annotations

from drivers.sim.northstar_model import (
    NO_FIX,
    NorthStarMeasurement,
    NorthStarModel,
    NorthStarRoom,
)


class IdealNorthStar:
    """A NorthStar without errors: ``measure`` = the true pose in the room's frame."""

    def __init__(self, rooms: list[NorthStarRoom]) -> None:
        self._model = NorthStarModel(rooms, seed=0)

    def measure(self, x: float, y: float, theta: float) -> NorthStarMeasurement:
        """Exact (x, y, theta) in the nearest room's frame; no fix outside every reach."""
        room = self._model.room_for(x, y)
        if room is None:
            return NO_FIX
        xn, yn, thn = room.to_frame(x, y, theta)
        return NorthStarMeasurement(thn, xn, yn, 2, (4000, 4000), room.room, True)


def make_northstar(
    rooms_json: list[dict], seed: int, noise_free: bool = False
) -> NorthStarModel | IdealNorthStar:
    """The detector for world rooms ``rooms_json`` (world-file entries), seeded by ``seed``."""
    rooms = [NorthStarRoom.from_json(r) for r in rooms_json]
    return IdealNorthStar(rooms) if noise_free else NorthStarModel(rooms, seed)

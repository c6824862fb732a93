"""Building blocks of world files: oriented boxes for walls, doors, lamps and people.

:class:`Builder` collects solids in the world file's format (:mod:`drivers.sim.world`);
``drivers/sim/worlds/build_worlds.py`` builds the shipped worlds with it and
:mod:`drivers.sim.random_world` the generated ones. Lengths in metres, angles in degrees.
"""

from __future__ import annotations

import math

WALL_T = 0.2  # wall thickness [m]
DOOR_W = 1.0  # door opening [m] (frame included)
DOOR_H = 2.1  # door height [m]
FRAME = 0.05  # door frame (reveal) width [m]


class Builder:
    """Collects solids; every helper appends boxes in the world file's format."""

    def __init__(self, ceiling: float) -> None:
        self.ceiling = ceiling
        self.solids: list[dict] = []
        self.count: dict[str, int] = {}

    def box(self, kind: str, center, size, yaw_deg: float = 0.0, recessed: bool = False):
        n = self.count.get(kind, 0)
        self.count[kind] = n + 1
        solid = {
            "kind": kind,
            "name": f"{kind}_{n}",
            "center": [round(float(v), 4) for v in center],
            "size": [round(float(v), 4) for v in size],
            "yaw_deg": round(float(yaw_deg), 4),
        }
        if recessed:
            solid["recessed"] = True
        self.solids.append(solid)

    def wall_x(self, y_face: float, side: int, x0: float, x1: float, doors=(), open_door=None):
        """A wall along x with its face at ``y_face``; ``side`` +1 if the wall lies at y > face.

        ``doors`` are door centres [m along x]; the one equal to ``open_door`` is open.
        """
        yc = y_face + side * WALL_T / 2
        edges = [x0]
        for xd in sorted(doors):
            edges += [xd - DOOR_W / 2, xd + DOOR_W / 2]
        edges.append(x1)
        for a, b in zip(edges[0::2], edges[1::2], strict=True):
            self.box("wall", ((a + b) / 2, yc, self.ceiling / 2), (b - a, WALL_T, self.ceiling))
        for xd in doors:
            self.door(xd, y_face, side, xd == open_door)

    def door(self, xd: float, y_face: float, side: int, is_open: bool) -> None:
        """Frame, lintel and leaf of a door in a wall along x (face at ``y_face``)."""
        yc = y_face + side * WALL_T / 2
        lintel_h = self.ceiling - DOOR_H
        self.box("wall", (xd, yc, DOOR_H + lintel_h / 2), (DOOR_W, WALL_T, lintel_h))
        for sx in (-1, 1):
            xf = xd + sx * (DOOR_W / 2 - FRAME / 2)
            self.box("door_recess", (xf, yc, DOOR_H / 2), (FRAME, WALL_T, DOOR_H))
        leaf_w = DOOR_W - 2 * FRAME
        if not is_open:
            yl = y_face + side * 0.15
            self.box("door_closed", (xd, yl, DOOR_H / 2 - 0.005), (leaf_w, 0.04, DOOR_H - 0.01))
            return
        # Hinged at the opening's -x edge on the far face, swung 70 deg into the room.
        hx, hy = xd - leaf_w / 2, y_face + side * WALL_T
        ang = math.radians(70.0) * side
        cx, cy = hx + leaf_w / 2 * math.cos(ang), hy + leaf_w / 2 * math.sin(ang)
        self.box(
            "door_open",
            (cx, cy + side * 0.03, DOOR_H / 2 - 0.005),
            (leaf_w, 0.04, DOOR_H - 0.01),
            math.degrees(ang),
        )

    def wall_y(self, x_face: float, side: int, y0: float, y1: float, doors=()):
        """A wall along y with its face at ``x_face`` (``side`` +1 if the wall is at x > face)."""
        xc = x_face + side * WALL_T / 2
        edges = [y0]
        for yd in sorted(doors):
            edges += [yd - DOOR_W / 2, yd + DOOR_W / 2]
        edges.append(y1)
        for a, b in zip(edges[0::2], edges[1::2], strict=True):
            self.box("wall", (xc, (a + b) / 2, self.ceiling / 2), (WALL_T, b - a, self.ceiling))
        for yd in doors:
            lintel_h = self.ceiling - DOOR_H
            self.box("wall", (xc, yd, DOOR_H + lintel_h / 2), (WALL_T, DOOR_W, lintel_h))
            for sy in (-1, 1):
                yf = yd + sy * (DOOR_W / 2 - FRAME / 2)
                self.box("door_recess", (xc, yf, DOOR_H / 2), (WALL_T, FRAME, DOOR_H))
            self.box(
                "door_closed",
                (x_face + side * 0.15, yd, DOOR_H / 2 - 0.005),
                (0.04, DOOR_W - 2 * FRAME, DOOR_H - 0.01),
            )

    def lamp(self, x: float, y: float, yaw_deg: float = 0.0) -> None:
        """A recessed ceiling lamp: 1.2 x 0.3 m footprint, its face 8 cm above the ceiling."""
        self.box("lamp", (x, y, self.ceiling + 0.08 + 0.05), (1.2, 0.3, 0.1), yaw_deg, True)

    def notice_board(self, x: float, y: float, yaw_deg: float = 0.0) -> None:
        self.box("notice_board", (x, y, 1.45), (1.2, 0.02, 0.9), yaw_deg)

    def person(self, x: float, y: float, yaw_deg: float, arms_raised: bool) -> None:
        """Legs, torso, head and arms; the person faces +x of its own frame."""
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))

        def at(dx: float, dy: float) -> tuple[float, float]:
            return x + c * dx - s * dy, y + s * dx + c * dy

        for dy in (-0.1, 0.1):
            self.box("person_leg", (*at(0, dy), 0.425), (0.14, 0.13, 0.85), yaw_deg)
        self.box("person_torso", (*at(0, 0), 1.15), (0.25, 0.40, 0.60), yaw_deg)
        self.box("person_head", (*at(0, 0), 1.59), (0.20, 0.17, 0.22), yaw_deg)
        for dy in (-0.25, 0.25):
            if arms_raised:
                self.box("person_arm", (*at(0, dy), 1.45 + 0.33), (0.09, 0.09, 0.66), yaw_deg)
            else:
                self.box("person_arm", (*at(0, dy), 1.12), (0.09, 0.09, 0.62), yaw_deg)

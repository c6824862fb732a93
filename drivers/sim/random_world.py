"""Generated buildings nobody tuned for: ``random:N`` is the world :func:`random_world` builds
from the integer N (the same N, the same world, on every machine: every draw comes from
``numpy.random.default_rng(SeedSequence([WORLD_STREAM, N]))``).

The building, in its own frame before the final rotation (x east, y north, metres):

- **A ring of four corridors** around a block (so the ``loop`` route closes a loop with four
  L junctions): outer wall faces x = 0, x = W, y = 0, y = H; the block's faces x = w_W,
  x = W - w_E, y = w_S, y = H - w_N, each corridor width w_* drawn in
  CORRIDOR_WIDTH_RANGE_M (1.8-3.5 m); ceiling in CEILING_RANGE_M.
- **A featureless north corridor**: the block's north face is FEATURELESS_RANGE_M
  (40-46 m) long and the north corridor carries nothing (no door, lamp, cabinet, pillar,
  board): along it only the odometry (and a NorthStar, if one happens to reach) can tell
  how far the robot went.
- **Two T junctions**: dead-end spurs (width 1.8-3.0 m, length 4-8 m) leaving the south
  corridor's outer wall (to -y) and the west corridor's outer wall (to -x).
- **Glass**: one pane of 1.5-3.5 m in the south block face and, with probability 1/2, one in
  the west outer wall (kind ``glass``: the laser gets no echo there).
- **Cabinets and pillars along the walls** of the south, west and east corridors: 2-4
  cabinets (0.8-2.0 m wide, 0.35-0.6 m deep, 0.9-2.0 m high) against a wall, 2-4 pillars
  (0.3-0.45 m square, floor to ceiling) half in a wall; 0-2 closed doors in each of the two
  south walls; recessed lamps every 2.5 m in every corridor but the north one; 1-2 notice
  boards.
- **NorthStar rooms sparse or absent**: 0, 1 or 2 projectors (probabilities 0.3, 0.4, 0.3)
  at random points of the corridors' centre lines, reach 4.5-5.0 m, frame rotated at random.
- **Rotated by any angle**: the whole building (solids, start, rooms, landmarks, routes)
  is finally rotated by a uniform angle in [0, 360) deg about the origin.

The robot starts on the south corridor's centre line 14-20 m east of the west corridor,
facing west. Routes (waypoints on the corridors' centre lines):

- ``two-pass``: west along the south corridor (past its spur and glass), north up the west
  corridor (past its spur) to the north-west corner, back the same way, past the start by
  1 m and a last turn back onto it (sweeping the scan plane, as fiee_corridor's route does);
  the second pass starts at the north-west corner.
- ``loop``: the whole ring clockwise (west, north, east, south) and on past the start by
  4 m; the lap ends (``second_pass_from``) on arriving back at the start.

Landmarks: every wall face as a floor-plan segment (glass panes and spur openings cut
out), and the corners where two wall faces meet: the ring's 4 outer and 4 block corners and
each spur's 2 junction and 2 end corners.
"""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.world_builder import DOOR_W, WALL_T, Builder

#: The worlds the accuracy benchmark reports (benchmarks/accuracy.py). Never tune on them.
REPORTED_WORLDS = tuple(range(1, 21))
#: The worlds to develop and tune on, kept apart from the reported ones.
DEVELOPMENT_WORLDS = tuple(range(1000, 1020))
#: Stream key that keeps world draws apart from the robots' ``SeedSequence(seed)`` draws.
WORLD_STREAM = 0x57041D
CORRIDOR_WIDTH_RANGE_M = (1.8, 3.5)
CEILING_RANGE_M = (2.5, 3.4)
FEATURELESS_RANGE_M = (40.0, 46.0)
BLOCK_DEPTH_RANGE_M = (5.0, 10.0)
SPUR_WIDTH_RANGE_M = (1.8, 3.0)
SPUR_LENGTH_RANGE_M = (4.0, 8.0)
GLASS_LENGTH_RANGE_M = (1.5, 3.5)
START_FROM_WEST_RANGE_M = (14.0, 20.0)
LAMP_SPACING_M = 2.5


def _gaps_to_segments(lo: float, hi: float, gaps: list[tuple[float, float]]) -> list[tuple]:
    """[lo, hi] without the (sorted, disjoint) gaps."""
    out, a = [], lo
    for g0, g1 in sorted(gaps):
        if g0 > a:
            out.append((a, g0))
        a = max(a, g1)
    if hi > a:
        out.append((a, hi))
    return out


class _Face:
    """One wall face: runs along ``axis`` ('x' or 'y') at ``face`` (the other coordinate),
    the wall body on ``side`` (+1: towards +y / +x of the face), spanning [lo, hi]."""

    def __init__(self, axis: str, face: float, side: int, lo: float, hi: float, plain=False):
        self.axis, self.face, self.side, self.lo, self.hi = axis, face, side, lo, hi
        self.plain = plain  # featureless: nothing is attached or cut
        self.gaps: list[tuple[float, float]] = []  # openings (spurs, glass, doors)
        self.glass: list[tuple[float, float]] = []
        self.doors: list[float] = []
        self.taken: list[tuple[float, float]] = []  # occupied along the face (+ margins)

    def normal_at(self, off: float) -> float:
        """The across-face coordinate ``off`` into the corridor (away from the wall)."""
        return self.face - self.side * off

    def point(self, along: float) -> tuple[float, float]:
        """Floor-plan point ``along`` the face."""
        return (along, self.face) if self.axis == "x" else (self.face, along)

    def free(self, a: float, b: float, margin: float = 0.3) -> bool:
        lo, hi = self.lo + 0.5, self.hi - 0.5
        return (
            lo <= a
            and b <= hi
            and all(b + margin <= t0 or a - margin >= t1 for t0, t1 in self.taken)
        )

    def take(self, a: float, b: float) -> None:
        self.taken.append((a, b))

    def place(self, rng: np.random.Generator, width: float, lo=None, hi=None) -> float | None:
        """A free interval of ``width`` (its start), drawn uniformly; None after 50 tries."""
        lo = self.lo + 0.5 if lo is None else lo
        hi = self.hi - 0.5 if hi is None else hi
        for _ in range(50):
            a = float(rng.uniform(lo, hi - width)) if hi - width > lo else lo
            if self.free(a, a + width):
                self.take(a, a + width)
                return a
        return None

    def build(self, b: Builder, ceiling: float, extend_lo: float = 0.0, extend_hi: float = 0.0):
        """The wall's boxes (segments between gaps, the ends extended by ``extend_*`` to close
        a corner), glass panes and door leaves (doors are placed on x faces only)."""
        c = self.face + self.side * WALL_T / 2
        gaps = self.gaps + self.glass + [(d - DOOR_W / 2, d + DOOR_W / 2) for d in self.doors]
        for a, z in _gaps_to_segments(self.lo - extend_lo, self.hi + extend_hi, gaps):
            self.box(b, "wall", (a + z) / 2, c, z - a, WALL_T, ceiling / 2, ceiling)
        for g0, g1 in self.glass:
            pane = self.face + self.side * 0.01
            self.box(b, "glass", (g0 + g1) / 2, pane, g1 - g0, 0.02, ceiling / 2, ceiling)
        for d in self.doors:
            b.door(d, self.face, self.side, False)

    def box(self, b, kind, along, normal, length, depth, zc, height) -> None:
        if self.axis == "x":
            b.box(kind, (along, normal, zc), (length, depth, height))
        else:
            b.box(kind, (normal, along, zc), (depth, length, height))

    def segments(self) -> list[list[float]]:
        """The face as floor-plan segments [x0, y0, x1, y1], openings cut out."""
        out = []
        for a, z in _gaps_to_segments(self.lo, self.hi, self.gaps + self.glass):
            (x0, y0), (x1, y1) = self.point(a), self.point(z)
            out.append([x0, y0, x1, y1])
        return out


def _rotate(obj: dict, angle_deg: float) -> dict:
    """The world object rotated by ``angle_deg`` about the origin (in place; returned)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)

    def rot(x: float, y: float) -> list[float]:
        return [round(c * x - s * y, 4), round(s * x + c * y, 4)]

    for solid in obj["solids"]:
        x, y, z = solid["center"]
        solid["center"] = [*rot(x, y), z]
        solid["yaw_deg"] = round(solid["yaw_deg"] + angle_deg, 4)
    st = obj["start"]
    st["x"], st["y"] = rot(st["x"], st["y"])
    st["theta_deg"] = round(st["theta_deg"] + angle_deg, 4)
    for room in obj["northstar"]:
        room["x"], room["y"] = rot(room["x"], room["y"])
        room["theta_deg"] = round(room["theta_deg"] + angle_deg, 4)
    marks = obj["landmarks"]
    marks["walls"] = [[*rot(w[0], w[1]), *rot(w[2], w[3])] for w in marks["walls"]]
    marks["corners"] = [rot(*p) for p in marks["corners"]]
    for route in obj["routes"].values():
        route["waypoints"] = [rot(*p) for p in route["waypoints"]]
    return obj


def random_world(n: int) -> dict:
    """The world file object (format: :mod:`drivers.sim.world`) of building ``random:n``."""
    if n < 0:
        raise ValueError(f"random world number must be >= 0, got {n}")
    rng = np.random.default_rng(np.random.SeedSequence([WORLD_STREAM, n]))
    ws, wn, ww, we = (float(v) for v in rng.uniform(*CORRIDOR_WIDTH_RANGE_M, size=4))
    ceiling = float(rng.uniform(*CEILING_RANGE_M))
    length = float(rng.uniform(*FEATURELESS_RANGE_M))
    depth = float(rng.uniform(*BLOCK_DEPTH_RANGE_M))
    W, H = ww + length + we, ws + depth + wn
    b = Builder(ceiling=ceiling)
    faces = {
        "s_out": _Face("x", 0.0, -1, 0.0, W),
        "n_out": _Face("x", H, +1, 0.0, W, plain=True),
        "w_out": _Face("y", 0.0, -1, 0.0, H),
        "e_out": _Face("y", W, +1, 0.0, H),
        "s_blk": _Face("x", ws, +1, ww, W - we),
        "n_blk": _Face("x", H - wn, -1, ww, W - we, plain=True),
        "w_blk": _Face("y", ww, +1, ws, H - wn),
        "e_blk": _Face("y", W - we, -1, ws, H - wn),
    }
    x_start = ww + float(rng.uniform(*START_FROM_WEST_RANGE_M))
    corners = [[0.0, 0.0], [W, 0.0], [W, H], [0.0, H]]
    corners += [[ww, ws], [W - we, ws], [W - we, H - wn], [ww, H - wn]]
    spur_faces: list[_Face] = []

    # Spur off the south corridor (to -y), between the west corridor and the start.
    sw, sl = float(rng.uniform(*SPUR_WIDTH_RANGE_M)), float(rng.uniform(*SPUR_LENGTH_RANGE_M))
    sx = faces["s_out"].place(rng, sw, ww + 2.0, x_start - 2.0)
    assert sx is not None  # the south outer face is still empty
    faces["s_out"].gaps.append((sx, sx + sw))
    spur_faces += [
        _Face("y", sx, -1, -sl, 0.0),
        _Face("y", sx + sw, +1, -sl, 0.0),
        _Face("x", -sl, -1, sx, sx + sw),
    ]
    corners += [[sx, 0.0], [sx + sw, 0.0], [sx, -sl], [sx + sw, -sl]]
    # Spur off the west corridor (to -x).
    tw, tl = float(rng.uniform(*SPUR_WIDTH_RANGE_M)), float(rng.uniform(*SPUR_LENGTH_RANGE_M))
    ty = faces["w_out"].place(rng, tw, ws + 1.0, H - wn - 1.0)
    assert ty is not None
    faces["w_out"].gaps.append((ty, ty + tw))
    spur_faces += [
        _Face("x", ty, -1, -tl, 0.0),
        _Face("x", ty + tw, +1, -tl, 0.0),
        _Face("y", -tl, -1, ty, ty + tw),
    ]
    corners += [[0.0, ty], [0.0, ty + tw], [-tl, ty], [-tl, ty + tw]]

    # Glass: in the south block face between the west corridor and the start; maybe west wall.
    for key, prob in (("s_blk", 1.0), ("w_out", 0.5)):
        if rng.uniform() < prob:
            gl = float(rng.uniform(*GLASS_LENGTH_RANGE_M))
            hi = x_start - 1.0 if key == "s_blk" else None
            g = faces[key].place(rng, gl, None, hi)
            if g is not None:
                faces[key].glass.append((g, g + gl))
    # Doors in the south walls.
    for key in ("s_out", "s_blk"):
        for _ in range(int(rng.integers(0, 3))):
            d = faces[key].place(rng, DOOR_W)
            if d is not None:
                faces[key].doors.append(d + DOOR_W / 2)
    featured = [k for k, f in faces.items() if not f.plain]
    # Cabinets against the walls, pillars half in them, notice boards on them.
    for _ in range(int(rng.integers(2, 5))):
        f = faces[featured[int(rng.integers(len(featured)))]]
        cw, cd = float(rng.uniform(0.8, 2.0)), float(rng.uniform(0.35, 0.6))
        ch = float(rng.uniform(0.9, 2.0))
        a = f.place(rng, cw)
        if a is not None:
            f.box(b, "cabinet", a + cw / 2, f.normal_at(cd / 2), cw, cd, ch / 2, ch)
    for _ in range(int(rng.integers(2, 5))):
        f = faces[featured[int(rng.integers(len(featured)))]]
        pw = float(rng.uniform(0.3, 0.45))
        a = f.place(rng, pw)
        if a is not None:
            f.box(b, "pillar", a + pw / 2, f.face, pw, pw, ceiling / 2, ceiling)
    for _ in range(int(rng.integers(1, 3))):
        f = faces[featured[int(rng.integers(len(featured)))]]
        a = f.place(rng, 1.2)
        if a is not None:
            f.box(b, "notice_board", a + 0.6, f.normal_at(0.01), 1.2, 0.02, 1.45, 0.9)

    for key in ("s_out", "n_out"):  # the outer x walls close the ring's outer corners
        faces[key].build(b, ceiling, WALL_T, WALL_T)
    for key in ("w_out", "e_out", "s_blk", "n_blk", "w_blk", "e_blk"):
        faces[key].build(b, ceiling)
    for i, f in enumerate(spur_faces):  # sides closed at the dead end, end walls both ways
        f.build(b, ceiling, WALL_T, WALL_T if i % 3 == 2 else 0.0)
    # Lamps on the centre lines of the south, west and east corridors.
    ys, yn, xw, xe = ws / 2, H - wn / 2, ww / 2, W - we / 2
    for x in np.arange(1.5, W - 1.5, LAMP_SPACING_M):
        b.lamp(float(x), ys)
    for y in np.arange(ws + 1.5, H - wn - 1.0, LAMP_SPACING_M):
        b.lamp(xw, float(y), 90.0)
        b.lamp(xe, float(y), 90.0)

    # NorthStar rooms: sparse or absent.
    rooms = []
    lines = [((xw, ys), (xe, ys)), ((xw, yn), (xe, yn)), ((xw, ys), (xw, yn)), ((xe, ys), (xe, yn))]
    for i in range(int(rng.choice(3, p=[0.3, 0.4, 0.3]))):
        (x0, y0), (x1, y1) = lines[int(rng.integers(len(lines)))]
        u = float(rng.uniform())
        rooms.append(
            {
                "room": 3 + i,
                "x": round(x0 + u * (x1 - x0), 4),
                "y": round(y0 + u * (y1 - y0), 4),
                "theta_deg": round(float(rng.uniform(-180.0, 180.0)), 4),
                "ceiling_m": round(ceiling, 4),
                "reach_m": round(float(rng.uniform(4.5, 5.0)), 4),
            }
        )
    walls = [seg for f in (*faces.values(), *spur_faces) for seg in f.segments()]
    obj = {
        "name": f"random:{n}",
        "description": f"Generated building {n}: a {W:.1f} x {H:.1f} m ring of corridors "
        f"({ws:.2f}/{wn:.2f}/{ww:.2f}/{we:.2f} m wide) with two spurs, glass, cabinets, "
        f"pillars and a featureless {length:.1f} m north corridor; {len(rooms)} NorthStar rooms.",
        "floor_z": 0.0,
        "ceiling_z": round(ceiling, 4),
        "start": {"x": round(x_start, 4), "y": round(ys, 4), "theta_deg": 180.0},
        "solids": b.solids,
        "northstar": rooms,
        "landmarks": {"walls": walls, "corners": corners},
        "routes": {
            "two-pass": {
                "waypoints": [
                    [x_start, ys],
                    [xw, ys],
                    [xw, yn],
                    [xw, ys],
                    [x_start + 1.0, ys],
                    [x_start, ys],
                ],
                "second_pass_from": 2,
            },
            "loop": {
                "waypoints": [
                    [x_start, ys],
                    [xw, ys],
                    [xw, yn],
                    [xe, yn],
                    [xe, ys],
                    [x_start, ys],
                    [x_start - 4.0, ys],
                ],
                "second_pass_from": 5,
            },
        },
    }
    return _rotate(obj, float(rng.uniform(0.0, 360.0)))

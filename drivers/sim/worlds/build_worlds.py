"""Generate the shipped world files ``fiee_corridor.json``, ``loop_200m2.json``,
``dead_end.json`` and ``building_1000m2.json``.

Run ``python drivers/sim/worlds/build_worlds.py`` from the repository root; the JSON files
beside this script are rewritten (they are committed, so the simulator never runs this).

fiee_corridor: a straight corridor 2.4 m wide (inner wall faces at y = +-1.2), ceiling
3.0 m, from an end wall at x = -1.5 to stairs that start at x = 20 (10 risers of 0.17 m,
0.30 m deep) and an end wall at x = 24; doors on both sides (one open into an office),
recessed lamps every 2.5 m, two notice boards, a box, a person with raised arms and one
with arms down. The robot starts at the origin facing +x.

loop_200m2: corridors 2.4 m wide around a block: outer inner-faces x in [0, 26],
y in [0, 20.5], the block [2.4, 23.6] x [2.4, 18.1]; floor = 26 * 20.5 - 21.2 * 15.7
= 200.2 m^2, ceiling 2.8 m. Doors on the outer and block walls, lamps, a box, a person.

dead_end: an L of corridors 1.8 m wide, ceiling 2.6 m: from an end wall at x = -1.5 along
+x to x = 10 (faces y = +-0.9), where a branch turns left (x in [8.2, 10]) and ends in a
wall at y = 7: a dead end. Closed doors, lamps, a box. The robot starts at the origin facing
+x; driving on its own it meets a left corner, the dead end, and on the way back a right
corner.

building_1000m2: a floor of an office building, corridors 3.2 m wide around two blocks
(a figure of eight): outer inner-faces x in [0, 80], y in [0, 46]; the south block
[3.2, 76.8] x [3.2, 21.4], the north block [3.2, 76.8] x [24.6, 42.8], the cross corridor
between them joining the west and east corridors in two T junctions; floor = 80 * 46 -
2 * 73.6 * 18.2 = 1001 m^2, ceiling 3.0 m. Doors on every long wall, lamps every 2.5 m,
notice boards, boxes, people, three NorthStar rooms. Route ``loop``: the outer ring
counter-clockwise from the south corridor (239 m a lap), past the cross corridor's two
openings.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from drivers.sim.world_builder import WALL_T, Builder

HERE = Path(__file__).parent


def fiee_corridor() -> dict:
    """The thesis's corridor (see the module docstring)."""
    b = Builder(ceiling=3.0)
    x0, x1 = -1.5, 24.0
    open_door = 8.0
    b.wall_x(1.2, +1, x0, x1, doors=(3.0, open_door, 13.0), open_door=open_door)
    b.wall_x(-1.2, -1, x0, x1, doors=(5.5, 11.0, 16.0))
    for x_face, side in ((x0, -1), (x1, +1)):
        b.box("wall", (x_face + side * WALL_T / 2, 0.0, 1.5), (WALL_T, 2.4 + 2 * WALL_T, 3.0))
    # The office behind the open door: side walls and a back wall.
    for xs in (6.0, 10.0):
        b.box("wall", (xs, 1.4 + 1.75, 1.5), (WALL_T, 3.5, 3.0))
    b.box("wall", (8.0, 1.4 + 3.5 + WALL_T / 2, 1.5), (4.0 + WALL_T, WALL_T, 3.0))
    for i in range(10):
        # Riser i spans x in [20 + 0.3 i, 24], z in [0.17 i, 0.17 (i + 1)].
        b.box("stair_riser", (22.0 + 0.15 * i, 0.0, 0.17 * i + 0.085), (4.0 - 0.3 * i, 2.4, 0.17))
    for x in (0.0, 2.5, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0, 22.5):
        b.lamp(x, 0.0)
    b.notice_board(1.8, -1.2 + 0.01)
    b.notice_board(9.0, -1.2 + 0.01)
    b.notice_board(15.0, 1.2 - 0.01)
    b.box("box", (14.0, 0.9, 0.225), (0.5, 0.4, 0.45), 10.0)
    b.person(10.0, -0.75, 90.0, arms_raised=True)
    b.person(17.5, 0.8, -90.0, arms_raised=False)
    walls = [
        [x0, 1.2, 20.0, 1.2],
        [x0, -1.2, 20.0, -1.2],
        [x0, -1.2, x0, 1.2],
    ]
    corners = [[x0, 1.2], [x0, -1.2]]
    return {
        "name": "fiee_corridor",
        "description": "Straight corridor 2.4 m x 20 m, ceiling 3.0 m, doors both sides (one "
        "open), recessed lamps, notice boards, a box, two people, stairs at the far end.",
        "floor_z": 0.0,
        "ceiling_z": 3.0,
        "start": {"x": 0.0, "y": 0.0, "theta_deg": 0.0},
        "solids": b.solids,
        "northstar": [
            {"room": r, "x": x, "y": 0.0, "theta_deg": 25.0, "ceiling_m": 3.0, "reach_m": 4.5}
            for r, x in ((3, 2.0), (4, 9.5), (5, 17.0))
        ],
        "landmarks": {"walls": walls, "corners": corners},
        "routes": {
            # down the corridor and back; the final turn by the start wall sweeps the scan
            # plane past the corridor's two corners (a push-broom sees a corner only when
            # its plane passes it), like the thesis's runs that ended by turning at a wall
            "two-pass": {
                "waypoints": [[0.0, 0.0], [18.5, 0.0], [-0.6, 0.0], [0.4, 0.0]],
                "second_pass_from": 1,
            }
        },
    }


def loop_200m2() -> dict:
    """Corridors around a block, a closed loop of 200 m^2 (see the module docstring)."""
    ceiling = 2.8
    b = Builder(ceiling=ceiling)
    W, H, c = 26.0, 20.5, 2.4
    # Outer walls (faces on the corridor side) and the block's walls.
    b.wall_x(0.0, -1, -WALL_T, W + WALL_T, doors=(6.0, 14.0, 21.0), open_door=14.0)
    b.wall_x(H, +1, -WALL_T, W + WALL_T, doors=(5.0, 13.0, 20.0))
    b.wall_y(0.0, -1, 0.0, H, doors=(10.0,))
    b.wall_y(W, +1, 0.0, H, doors=(7.0, 14.0))
    b.wall_x(c, +1, c, W - c, doors=(8.0, 17.0))
    b.wall_x(H - c, -1, c, W - c, doors=(10.0,))
    b.wall_y(c, +1, c + WALL_T, H - c - WALL_T)
    b.wall_y(W - c, -1, c + WALL_T, H - c - WALL_T, doors=(10.0,))
    # Office behind the open door in the bottom outer wall.
    for xs in (12.0, 16.0):
        b.box("wall", (xs, -0.2 - 1.75, ceiling / 2), (WALL_T, 3.5, ceiling))
    b.box("wall", (14.0, -0.2 - 3.5 - WALL_T / 2, ceiling / 2), (4.0 + WALL_T, WALL_T, ceiling))
    for x in [1.2 + 2.5 * i for i in range(10)]:
        b.lamp(x, c / 2)
        b.lamp(x, H - c / 2)
    for y in [3.7 + 2.5 * i for i in range(6)]:
        b.lamp(c / 2, y, 90.0)
        b.lamp(W - c / 2, y, 90.0)
    b.notice_board(10.0, 0.01)
    b.notice_board(18.0, c - 0.01)
    b.notice_board(W - 0.01, 3.6, 90.0)
    b.box("box", (25.55, 17.0, 0.225), (0.5, 0.4, 0.45), 5.0)
    b.person(12.0, H - 0.45, -90.0, arms_raised=True)
    b.person(0.45, 15.0, 0.0, arms_raised=False)
    walls = [
        [0.0, 0.0, W, 0.0],
        [W, 0.0, W, H],
        [W, H, 0.0, H],
        [0.0, H, 0.0, 0.0],
        [c, c, W - c, c],
        [W - c, c, W - c, H - c],
        [W - c, H - c, c, H - c],
        [c, H - c, c, c],
    ]
    corners = [
        [0.0, 0.0],
        [W, 0.0],
        [W, H],
        [0.0, H],
        [c, c],
        [W - c, c],
        [W - c, H - c],
        [c, H - c],
    ]
    m = c / 2
    return {
        "name": "loop_200m2",
        "description": "Corridors 2.4 m wide around a 21.2 x 15.7 m block: 200 m^2 of floor, "
        "ceiling 2.8 m, a closed loop with doors, lamps, a box and two people.",
        "floor_z": 0.0,
        "ceiling_z": ceiling,
        "start": {"x": 5.0, "y": m, "theta_deg": 0.0},
        "solids": b.solids,
        "northstar": [
            {"room": r, "x": x, "y": y, "theta_deg": 25.0, "ceiling_m": ceiling, "reach_m": 5.0}
            for r, (x, y) in ((3, (5.0, m)), (4, (W - m, 10.25)), (5, (13.0, H - m)))
        ],
        "landmarks": {"walls": walls, "corners": corners},
        "routes": {
            "loop": {
                "waypoints": [
                    [5.0, m],
                    [W - m, m],
                    [W - m, H - m],
                    [m, H - m],
                    [m, m],
                    [12.0, m],
                ],
                "second_pass_from": 4,
            }
        },
    }


def dead_end() -> dict:
    """An L of corridors ending in a dead end (see the module docstring)."""
    ceiling = 2.6
    b = Builder(ceiling=ceiling)
    x0, x1, xb, h, y_end = -1.5, 10.0, 8.2, 0.9, 7.0
    b.wall_x(-h, -1, x0 - WALL_T, x1 + WALL_T, doors=(3.0,))  # right wall, through the corner
    b.wall_x(h, +1, x0 - WALL_T, xb, doors=(5.0,))  # left wall up to the branch
    b.wall_y(x1, +1, -h, y_end)  # the corner's outer wall, on along the branch
    b.wall_y(xb, -1, h, y_end, doors=(4.0,))  # the branch's left wall
    b.box("wall", (x0 - WALL_T / 2, 0.0, ceiling / 2), (WALL_T, 2 * h, ceiling))  # start end
    b.box("wall", ((xb + x1) / 2, y_end + WALL_T / 2, ceiling / 2), (x1 - xb, WALL_T, ceiling))
    for x in (0.0, 2.5, 5.0, 7.5):
        b.lamp(x, 0.0)
    for y in (2.5, 5.0):
        b.lamp((xb + x1) / 2, y, 90.0)
    b.box("box", (6.5, -0.65, 0.225), (0.4, 0.4, 0.45), 0.0)
    walls = [
        [x0, -h, x1, -h],
        [x1, -h, x1, y_end],
        [x1, y_end, xb, y_end],
        [xb, y_end, xb, h],
        [xb, h, x0, h],
        [x0, h, x0, -h],
    ]
    corners = [[x0, -h], [x1, -h], [x1, y_end], [xb, y_end], [xb, h], [x0, h]]
    return {
        "name": "dead_end",
        "description": "An L of corridors 1.8 m wide, ceiling 2.6 m: 11.5 m along x, then a "
        "6 m branch to the left that ends in a wall (a dead end); doors, lamps, a box.",
        "floor_z": 0.0,
        "ceiling_z": ceiling,
        "start": {"x": 0.0, "y": 0.0, "theta_deg": 0.0},
        "solids": b.solids,
        "northstar": [
            {"room": 3, "x": 2.0, "y": 0.0, "theta_deg": 25.0, "ceiling_m": ceiling, "reach_m": 4.5}
        ],
        "landmarks": {"walls": walls, "corners": corners},
        "routes": {},
    }


def building_1000m2() -> dict:
    """Two blocks in a ring of corridors: 1,001 m^2 of floor (see the module docstring)."""
    ceiling = 3.0
    b = Builder(ceiling=ceiling)
    L, H, c = 80.0, 46.0, 3.2
    ys1, yn0 = H / 2 - c / 2, H / 2 + c / 2  # the cross corridor's faces (21.4, 24.6)
    # Outer walls, their faces on the corridor side.
    b.wall_x(0.0, -1, -WALL_T, L + WALL_T, doors=(7.0, 19.0, 33.0, 46.0, 61.0, 72.0))
    b.wall_x(H, +1, -WALL_T, L + WALL_T, doors=(11.0, 28.0, 52.0, 67.0))
    b.wall_y(0.0, -1, 0.0, H, doors=(9.0, 35.0))
    b.wall_y(L, +1, 0.0, H, doors=(14.0, 31.0))
    # The two blocks.
    for y0, y1, doors0, doors1 in (
        (c, ys1, (14.0, 38.0, 57.0), (25.0, 49.0)),
        (yn0, H - c, (21.0, 60.0), (16.0, 40.0, 64.0)),
    ):
        b.wall_x(y0, +1, c, L - c, doors=doors0)
        b.wall_x(y1, -1, c, L - c, doors=doors1)
        b.wall_y(c, +1, y0 + WALL_T, y1 - WALL_T)
        b.wall_y(L - c, -1, y0 + WALL_T, y1 - WALL_T)
    m = c / 2
    for x in np.arange(1.5, L - 1.0, 2.5):
        for y in (m, H / 2, H - m):
            b.lamp(float(x), y)
    for y in np.arange(c + 1.0, H - c - 0.5, 2.5):
        b.lamp(m, float(y), 90.0)
        b.lamp(L - m, float(y), 90.0)
    b.notice_board(24.0, 0.01)
    b.notice_board(44.0, c - 0.01)
    b.notice_board(L - 0.01, 20.0, 90.0)
    b.notice_board(30.0, H - 0.01)
    b.box("box", (L - 0.45, 38.0, 0.225), (0.5, 0.4, 0.45), 5.0)
    b.box("box", (55.0, 0.4, 0.3), (0.8, 0.5, 0.6), 0.0)
    b.person(36.0, H - 0.5, -90.0, arms_raised=True)
    b.person(0.5, 28.0, 0.0, arms_raised=False)
    b.person(62.0, 0.6, 90.0, arms_raised=False)
    walls = [
        [0.0, 0.0, L, 0.0],
        [L, 0.0, L, H],
        [L, H, 0.0, H],
        [0.0, H, 0.0, 0.0],
    ]
    corners = [[0.0, 0.0], [L, 0.0], [L, H], [0.0, H]]
    for y0, y1 in ((c, ys1), (yn0, H - c)):
        ring = [(c, y0), (L - c, y0), (L - c, y1), (c, y1)]
        walls += [[*ring[i], *ring[(i + 1) % 4]] for i in range(4)]
        corners += [list(p) for p in ring]
    return {
        "name": "building_1000m2",
        "description": "An office floor: corridors 3.2 m wide around two 73.6 x 18.2 m "
        "blocks and between them, 1,001 m^2 of floor, ceiling 3.0 m; doors, lamps, boxes, "
        "three people and three NorthStar rooms.",
        "floor_z": 0.0,
        "ceiling_z": ceiling,
        "start": {"x": 10.0, "y": m, "theta_deg": 0.0},
        "solids": b.solids,
        "northstar": [
            {"room": r, "x": x, "y": y, "theta_deg": 25.0, "ceiling_m": ceiling, "reach_m": 5.0}
            for r, (x, y) in ((3, (10.0, m)), (4, (L - m, H / 2)), (5, (40.0, H - m)))
        ],
        "landmarks": {"walls": walls, "corners": corners},
        "routes": {
            "loop": {
                "waypoints": [
                    [10.0, m],
                    [L - m, m],
                    [L - m, H - m],
                    [m, H - m],
                    [m, m],
                    [17.0, m],
                ],
                "second_pass_from": 4,
            }
        },
    }


def main() -> None:
    for world in (fiee_corridor(), loop_200m2(), dead_end(), building_1000m2()):
        path = HERE / f"{world['name']}.json"
        path.write_text(json.dumps(world, indent=1) + "\n")
        print(f"{path}: {len(world['solids'])} solids")


if __name__ == "__main__":
    main()

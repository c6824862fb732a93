"""Generated buildings (``random:N``): reproducible, and built as drivers/sim/random_world.py
documents. Checked on worlds 7000-7011, neither the reported set nor the development set."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from drivers.sim.random_world import DEVELOPMENT_WORLDS, REPORTED_WORLDS, random_world
from drivers.sim.robot import CHASSIS_RADIUS_M, CHASSIS_Z
from drivers.sim.world import HIT_NONE, WorldError, load_world
from server.app.cli.evaluate import main_argv as main_evaluate
from server.core.params import Params
from server.sim.evaluate import passed_corners
from server.sim.landmark_eval import visible_corners
from server.sim.simulation import LockstepSimulation

CHECKED = range(7000, 7012)


@pytest.fixture(scope="module")
def worlds() -> dict:
    return {n: load_world(f"random:{n}") for n in CHECKED}


def _samples(a: tuple[float, float], b: tuple[float, float], step: float = 0.25) -> np.ndarray:
    n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / step))
    u = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(a) + u * (np.asarray(b) - np.asarray(a))


def test_same_number_same_world_and_sets_kept_apart() -> None:
    assert random_world(7003) == random_world(7003)
    assert random_world(7003) != random_world(7004)
    assert not set(REPORTED_WORLDS) & set(DEVELOPMENT_WORLDS)
    assert len(REPORTED_WORLDS) == 20
    with pytest.raises(WorldError, match="integer"):
        load_world("random:seven")


def test_routes_are_drivable_and_corridors_in_range(worlds: dict) -> None:
    for n, w in worlds.items():
        assert set(w.routes) == {"two-pass", "loop"}
        for name, route in w.routes.items():
            wp = route.waypoints
            assert math.hypot(wp[0][0] - w.start[0], wp[0][1] - w.start[1]) < 1e-3
            for a, b in itertools.pairwise(wp):
                pts = _samples(a, b)
                clear, _ = w.footprint_distance(pts, *CHASSIS_Z)
                assert clear.min() > CHASSIS_RADIUS_M + 0.1, (n, name, a, b)
                # corridor width across the leg, at 1.2 m height: the widest cross-section
                # (cabinets and pillars only narrow it; glass gives no echo)
                ux, uy = (b[0] - a[0]), (b[1] - a[1])
                norm = math.hypot(ux, uy)
                left = np.array([-uy / norm, ux / norm, 0.0])
                o = np.column_stack([pts, np.full(len(pts), 1.2)])
                rl, _ = w.raycast(o, np.tile(left, (len(o), 1)))
                rr, _ = w.raycast(o, np.tile(-left, (len(o), 1)))
                width = rl + rr
                width = width[np.isfinite(width) & (width < 6.0)]
                assert len(width) and 1.8 - 1e-6 <= np.median(width) <= 3.5 + 1e-6, (n, a, b)
        loop = w.routes["loop"].waypoints
        # the loop comes back to its start (and on past it)
        assert any(math.hypot(p[0] - loop[0][0], p[1] - loop[0][1]) < 1e-3 for p in loop[1:])


def test_building_has_junctions_glass_furniture_and_a_long_featureless_corridor(worlds) -> None:
    angles, rooms = [], []
    for n, w in worlds.items():
        kinds = set(w.kinds)
        assert {"glass", "pillar", "cabinet", "wall", "lamp"} <= kinds, n
        # ring: 4 outer + 4 block corners (L), two spurs: 2 junction + 2 end corners each (T)
        assert len(w.corners) == 16
        angles.append(math.degrees(w.start[2]) % 360.0)
        rooms.append(len(w.northstar))
        # glass returns nothing
        g = int(np.flatnonzero(w.kinds == "glass")[0])
        c = w.centers[g]
        if w.half[g, 0] < w.half[g, 1]:  # the pane's thin axis
            normal = np.array([w.cos[g], w.sin[g], 0.0])
        else:
            normal = np.array([-w.sin[g], w.cos[g], 0.0])
        for sign in (1.0, -1.0):  # from either side, straight through the pane: no echo
            r, idx = w.raycast((c + sign * 0.5 * normal)[None, :], -sign * normal[None, :])
            assert idx[0] == HIT_NONE and not np.isfinite(r[0])
        # the longest loop leg is a stretch of >= 40 m with nothing but walls within reach
        loop = w.routes["loop"].waypoints
        legs = list(itertools.pairwise(loop))
        a, b = max(legs, key=lambda ab: math.dist(*ab))
        assert math.dist(a, b) >= 40.0
        pts = _samples(a, b, 0.5)
        inner = pts[
            (np.linalg.norm(pts - a, axis=1) > 4.0) & (np.linalg.norm(pts - b, axis=1) > 4.0)
        ]
        assert len(inner) * 0.5 >= 36.0 - 1.0
        d = np.linalg.norm(w.centers[None, :, :2] - inner[:, None, :], axis=2) - w.radius[None]
        near = np.unique(np.nonzero(d < 2.5)[1])
        assert set(w.kinds[near]) <= {"wall"}, (n, set(w.kinds[near]))
    # rotated by any angle, not by right angles; NorthStar rooms sparse or absent
    assert any(abs(((a + 45.0) % 90.0) - 45.0) > 10.0 for a in angles)
    assert len({int(a // 90) for a in angles}) >= 3
    assert min(rooms) == 0 and max(rooms) <= 2 and max(rooms) >= 1


def test_evaluate_takes_a_random_world(capsys) -> None:
    assert main_evaluate(["--world", "random:x", "--mode", "odometry"]) == 2
    assert "random:N" in capsys.readouterr().err


def test_corners_of_t_junctions_the_route_crosses_are_not_scored() -> None:
    """random:7000 two-pass: the scan plane sweeps both spurs' junction corners, but the
    spurs' side walls run parallel to it and are never traced, so those four corners are
    not among the passed ones; the ring's corners where the route turns are."""
    run = LockstepSimulation(f"random:{CHECKED[0]}", "two-pass", 1, noise_free=True).run()
    corners = np.asarray(run.world.corners, dtype=float)
    swept = visible_corners(corners, run.poses, mask=True)
    passed, untraced = passed_corners(run, Params())
    junctions = [8, 9, 12, 13]  # random_world's corner order: ring, block, spurs
    assert swept[junctions].all() and not passed[junctions].any()
    assert passed[[0, 4]].all()  # the south-west outer and block corners (the first turn)
    assert untraced == int((swept & ~passed).sum()) >= len(junctions)

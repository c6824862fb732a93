"""The simulated world: file format, shipped worlds and the ray caster against analytic cases."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from drivers.sim.laser import BEAM_DIRS, push_broom_mount
from drivers.sim.world import (
    HIT_CEILING,
    HIT_FLOOR,
    HIT_NONE,
    World,
    WorldError,
    load_world,
    world_from_json,
)


def box_world(solids: list[dict], ceiling: float = 3.0) -> World:
    return world_from_json({"name": "t", "ceiling_z": ceiling, "solids": solids})


ONE_BOX = [{"kind": "box", "center": [5.0, 0.0, 1.0], "size": [2.0, 2.0, 2.0]}]


def test_axis_aligned_box_is_hit_at_its_face() -> None:
    w = box_world(ONE_BOX)
    r, k = w.raycast(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert r[0] == pytest.approx(4.0) and k[0] == 0


def test_rotated_box_distance_matches_geometry() -> None:
    # A 2 m cube yawed 45 deg: its corner points at the ray, sqrt(2) from the centre.
    w = box_world([{**ONE_BOX[0], "yaw_deg": 45.0}])
    r, k = w.raycast(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert r[0] == pytest.approx(5.0 - math.sqrt(2.0)) and k[0] == 0
    # An oblique ray from (0, 3) towards the face centre of the rotated cube.
    face = np.array([5.0 - math.cos(math.pi / 4), math.sin(math.pi / 4), 1.0])
    o = face + 3.0 * np.array([-math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0])
    r, _ = w.raycast(o[None], (face - o)[None])
    assert r[0] == pytest.approx(3.0)


def test_floor_ceiling_and_nothing() -> None:
    w = box_world([], ceiling=2.5)
    o = np.array([[0.0, 0.0, 1.0]] * 3)
    d = np.array([[0.0, 0.6, -0.8], [0.6, 0.0, 0.8], [1.0, 0.0, 0.0]])
    r, k = w.raycast(o, d)
    assert r[0] == pytest.approx(1.0 / 0.8) and k[0] == HIT_FLOOR
    assert r[1] == pytest.approx(1.5 / 0.8) and k[1] == HIT_CEILING
    assert math.isinf(r[2]) and k[2] == HIT_NONE


def test_recessed_lamp_cuts_the_ceiling() -> None:
    lamp = {"kind": "lamp", "center": [0.0, 0.0, 3.13], "size": [1.2, 0.3, 0.1], "recessed": True}
    w = box_world([lamp])
    o = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    r, k = w.raycast(o, np.array([[0.0, 0.0, 1.0]] * 2))
    assert r[0] == pytest.approx(2.08) and k[0] == 0  # into the recess, onto the lamp
    assert r[1] == pytest.approx(2.0) and k[1] == HIT_CEILING


def test_nearest_of_several_and_inside_box_ignored() -> None:
    w = box_world([*ONE_BOX, {"kind": "wall", "center": [2.0, 0.0, 1.0], "size": [0.2, 4, 2]}])
    r, k = w.raycast(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert r[0] == pytest.approx(1.9) and k[0] == 1
    r, k = w.raycast(np.array([[5.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert k[0] != 0  # the ray starts inside box 0


def test_cull_keeps_results_for_a_scan_in_a_shipped_world() -> None:
    w = load_world("loop_200m2")
    m = push_broom_mount()
    rng = np.random.default_rng(3)
    for x, y, th in [(5.0, 1.2, 0.0), (24.8, 10.0, 1.57), (12.0, 19.3, 3.1)]:
        d = BEAM_DIRS @ m[:3, :3].T
        c, s = math.cos(th), math.sin(th)
        dirs = np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]])
        o = np.array([x, y, 0.45]) + rng.normal(0, 0.01, (len(d), 3))
        r_all, k_all = w.raycast(o, dirs)
        r_cull, k_cull = w.raycast(o, dirs, max_range=6.0)
        near = r_all <= 6.0
        np.testing.assert_allclose(r_cull[near], r_all[near])
        np.testing.assert_array_equal(k_cull[near], k_all[near])


def test_surface_distance() -> None:
    w = box_world(ONE_BOX)
    p = np.array([[4.0, 0.0, 1.0], [3.9, 0.0, 1.0], [5.0, 0.0, 1.5], [1.0, 1.0, 0.3]])
    idx = np.array([0, 0, 0, HIT_FLOOR])
    np.testing.assert_allclose(w.surface_distance(p, idx), [0.0, 0.1, 0.5, 0.3], atol=1e-12)


def test_bad_input_raises_world_error(tmp_path) -> None:
    w = box_world(ONE_BOX)
    with pytest.raises(WorldError):
        w.raycast(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(WorldError):
        w.raycast(np.zeros((2, 2)), np.ones((2, 2)))
    with pytest.raises(WorldError, match="unknown kind"):
        box_world([{**ONE_BOX[0], "kind": "sofa"}])
    with pytest.raises(WorldError, match="no world"):
        load_world("atlantis")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "b", "solids": []}))
    with pytest.raises(WorldError, match="malformed"):
        load_world(bad)


def test_fiee_corridor_is_the_seeds_corridor() -> None:
    w = load_world("fiee_corridor")
    assert w.ceiling_z == 3.0 and w.start == (0.0, 0.0, 0.0)
    kinds = set(w.kinds)
    for k in ("wall", "door_closed", "door_open", "door_recess", "lamp", "notice_board", "box",
              "person_torso", "person_head", "person_arm", "stair_riser"):  # fmt: skip
        assert k in kinds, k
    # 2.4 m wide everywhere between the doors; 20 m of corridor before the stairs.
    for x in (1.0, 7.0, 12.0, 19.0):
        o = np.array([[x, 0.0, 1.0]] * 2)
        r, _ = w.raycast(o, np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]))
        assert r.sum() == pytest.approx(2.4)
    r, k = w.raycast(np.array([[0.0, 0.0, 0.1]]), np.array([[1.0, 0.0, 0.0]]))
    assert w.kinds[k[0]] == "stair_riser" and r[0] == pytest.approx(20.0)
    # One person has raised arms: the arm tops are above the head.
    arms = w.centers[w.kinds == "person_arm"] + w.half[w.kinds == "person_arm"]
    heads = w.centers[w.kinds == "person_head"] + w.half[w.kinds == "person_head"]
    assert (arms[:, 2] > heads[:, 2].max()).sum() == 2
    assert len(w.northstar) == 3 and w.routes["two-pass"].second_pass_from == 1


def test_loop_has_200_m2_of_floor() -> None:
    w = load_world("loop_200m2")
    xs, ys = np.meshgrid(np.arange(0.05, 26.0, 0.1), np.arange(0.05, 20.5, 0.1))
    xy = np.column_stack([xs.ravel(), ys.ravel()])
    free = w.footprint_distance(xy, 0.02, 0.25)[0] > 0.0
    block = (xy[:, 0] > 2.4) & (xy[:, 0] < 23.6) & (xy[:, 1] > 2.4) & (xy[:, 1] < 18.1)
    area = (free & ~block).sum() * 0.01
    assert 195.0 < area < 205.0
    wp = w.routes["loop"].waypoints
    assert wp[4] == (1.2, 1.2) and wp[0][1] == wp[-1][1]  # the lap closes on its first leg


def test_the_large_building_has_1000_m2_of_floor_and_its_loop_stays_in_the_corridors() -> None:
    w = load_world("building_1000m2")
    xs, ys = np.meshgrid(np.arange(0.05, 80.0, 0.1), np.arange(0.05, 46.0, 0.1))
    xy = np.column_stack([xs.ravel(), ys.ravel()])
    free = w.footprint_distance(xy, 0.02, 0.25)[0] > 0.0
    blocks = (xy[:, 0] > 3.2) & (xy[:, 0] < 76.8)
    blocks &= ((xy[:, 1] > 3.2) & (xy[:, 1] < 21.4)) | ((xy[:, 1] > 24.6) & (xy[:, 1] < 42.8))
    area = (free & ~blocks).sum() * 0.01
    assert 990.0 < area < 1005.0  # 1,001 m^2 less the boxes and people standing in it
    route = w.routes["loop"]
    wp = np.array(route.waypoints)
    legs = [a + (b - a) * u for a, b in itertools.pairwise(wp) for u in np.linspace(0, 1, 200)]
    # every point of the route keeps clear of everything: 1.6 m from the walls (corridors
    # 3.2 m wide), some 0.9 m from the boxes and people standing at them
    assert w.footprint_distance(np.array(legs), 0.02, 0.25)[0].min() > 0.8
    assert route.second_pass_from == 4 and wp[0][1] == wp[-1][1]
    assert len(w.northstar) == 3 and len(w.corners) == 12

"""Along-track features: edges of surfaces crossing the scan plane tie the passes along the
corridor, where the walls along it cannot."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import E

from drivers.omnidrive import PRESETS
from server.core.estimation.smoother import Smoother
from server.core.estimation.smoother_edges import EdgeSource
from server.core.estimation.smoother_sources import make_smoother
from server.core.kinematics import wrap_angle
from server.core.params import FilterParams, Params, SmootherParams
from server.core.pipeline import Pipeline
from server.sim.metrics import start_to_world
from server.sim.simulation import LockstepSimulation
from server.sim.synthetic_corridor import drifting_increments, drive, observations

DRIVE = PRESETS["robotino2"]
ROUTE = [("forward", 20.0), ("turn", math.pi), ("forward", 20.0)]
#: A 2 m corridor along x, open past x = 25 (so that the scan plane sweeping round at the
#: turn meets no end wall): door recesses 0.15 m deep in the left wall (x 4-5, 12-13) and
#: the right (x 8-9.2), a cabinet 0.4 m deep in front of the right wall (x 15-16).
WALLS = np.array(
    [
        [-1.0, 1.0, 4.0, 1.0],
        [4.0, 1.0, 4.0, 1.15],
        [4.0, 1.15, 5.0, 1.15],
        [5.0, 1.15, 5.0, 1.0],
        [5.0, 1.0, 12.0, 1.0],
        [12.0, 1.0, 12.0, 1.15],
        [12.0, 1.15, 13.0, 1.15],
        [13.0, 1.15, 13.0, 1.0],
        [13.0, 1.0, 30.0, 1.0],
        [-1.0, -1.0, 8.0, -1.0],
        [8.0, -1.0, 8.0, -1.15],
        [8.0, -1.15, 9.2, -1.15],
        [9.2, -1.15, 9.2, -1.0],
        [9.2, -1.0, 15.0, -1.0],
        [15.0, -1.0, 15.0, -0.6],
        [15.0, -0.6, 16.0, -0.6],
        [16.0, -0.6, 16.0, -1.0],
        [16.0, -1.0, 30.0, -1.0],
    ]
)
#: The corners of the nearer surface at each step, and the step's depth [m].
TRUE_EDGES = np.array(
    [
        [4.0, 1.0, 0.15],
        [5.0, 1.0, 0.15],
        [12.0, 1.0, 0.15],
        [13.0, 1.0, 0.15],
        [8.0, -1.0, 0.15],
        [9.2, -1.0, 0.15],
        [15.0, -0.6, 0.4],
        [16.0, -0.6, 0.4],
    ]
)
#: Turning on the spot at the far end, the robot slides 0.15 m along the corridor (it turns
#: about a point off its centre), which the odometry does not see and no wall along the
#: corridor shows; the smoother is told the wheels slip in turns (5 cm per radian).
SLIDE_M = 0.15
SLIP_PARAMS = {"turn_slip_m_per_rad": 0.05}


def _sliding_run() -> tuple[np.ndarray, np.ndarray]:
    """True poses (the slide in the turn) and the odometry of the planned route."""
    planned = drive((0.0, 0.0, 0.0), ROUTE)
    odo = [np.zeros(3)]
    for dx, dy, dth in drifting_increments(planned, length_scale=1.0):
        x, y, th = odo[-1]
        m = th + 0.5 * dth
        c, s = math.cos(m), math.sin(m)
        odo.append(np.array([x + c * dx - s * dy, y + s * dx + c * dy, wrap_angle(th + dth)]))
    true = planned.copy()
    turned = np.clip(np.unwrap(planned[:, 2]) / math.pi, 0.0, 1.0)
    true[:, 0] += SLIDE_M * turned
    return true, np.array(odo)


def _run(edge_sigma_m: float, walls: np.ndarray = WALLS) -> tuple[Smoother, np.ndarray, np.ndarray]:
    """The sliding two-pass run through a smoother with walls and edges (``edge_sigma_m``
    0: none); returns it, the times and the true poses."""
    poses, odo = _sliding_run()
    params = SmootherParams(edge_sigma_m=edge_sigma_m, **SLIP_PARAMS)
    sm = make_smoother(params, FilterParams(), DRIVE)
    obs = observations(poses, walls)
    t = np.arange(len(poses)) * 0.05  # 0.02 m steps at 0.4 m/s
    for k in range(len(poses)):
        sm.add_odometry(float(t[k]), tuple(odo[k]))
        for p, side in zip(*obs[k], strict=True):
            sm.observe("walls", float(t[k]), (p, int(side)))
            sm.observe("edges", float(t[k]), (p, int(side), odo[k]))
    sm.flush()
    return sm, t, poses


@pytest.fixture(scope="module")
def with_edges() -> tuple[Smoother, np.ndarray, np.ndarray]:
    return _run(SmootherParams().edge_sigma_m)


def _along_error(sm: Smoother, t: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """|x error| [m] of the smoothed poses (the corridor runs along x)."""
    return np.abs(sm.poses_at(t)[:, 0] - poses[:, 0])


def test_the_edges_found_are_the_true_corners_each_seen_on_both_passes(with_edges):
    sm, _, _ = with_edges
    src = sm.sources["edges"]
    assert isinstance(src, EdgeSource)
    est = src.edges(sm)
    assert len(est) == len(TRUE_EDGES)  # one landmark per edge: the return pass found them
    for x, y, depth in TRUE_EDGES:
        j = int(np.argmin(np.hypot(est[:, 0] - x, est[:, 1] - y)))
        assert abs(est[j, 0] - x) < 0.02, (x, y, est[j])  # along the corridor
        # across it, the heading's random walk of the first metres (the walls are turned
        # by 2 mrad: test_smoother.py's two-pass test)
        assert abs(est[j, 1] - y) < 0.04, (x, y, est[j])
        assert est[j, 2] == pytest.approx(depth, abs=0.02)
        assert est[j, 3] == 2  # seen on the way out and on the way back
    assert src.revisits == len(TRUE_EDGES)
    assert src.dropped == 0
    assert sm.stats.factors["edges"] == 2 * len(TRUE_EDGES)


def test_edges_seen_again_take_out_a_slide_the_walls_cannot_see(with_edges):
    sm, t, poses = with_edges
    plain, _, _ = _run(0.0)
    back = poses[:, 2] > 3.0  # the return pass
    assert plain.sources["edges"].n_edges == 0
    without = _along_error(plain, t, poses)[back]
    assert np.median(without) > 0.1  # the slide stays in the map: walls along x miss it
    along = _along_error(sm, t, poses)
    assert np.median(along[back]) < 0.03
    assert along[back].max() < 0.05
    assert along[~back].max() < 0.03  # the way out stays where it was


def test_an_edge_factor_holds_its_edge_along_the_track(with_edges):
    """At the optimum every edge factor is within a few s.d.; an edge moved 0.1 m along
    the corridor costs each of its two factors (one per pass, each from a keyframe beside
    the edge) the Huber's loss of 0.1 m / edge_sigma_m."""
    sm, _, _ = with_edges
    p = SmootherParams()
    graph = sm.isam.getFactorsUnsafe()
    est = sm.isam.calculateEstimate()
    mine = [
        graph.at(i)
        for i in range(graph.size())
        if graph.exists(i) and isinstance(graph.at(i), gtsam.BearingRangeFactor2D)
    ]
    assert len(mine) == 2 * len(TRUE_EDGES)
    assert max(f.error(est) for f in mine) < 2.0
    moved = gtsam.Values(est)
    xy = np.asarray(moved.atPoint2(E(0)))
    moved.update(E(0), gtsam.Point2(xy[0] + 0.1, xy[1]))
    on_edge = [f for f in mine if E(0) in list(f.keys())]
    assert len(on_edge) == 2
    rise = sum(f.error(moved) - f.error(est) for f in on_edge)
    u, k = 0.1 / p.edge_sigma_m, p.huber_k
    huber = 0.5 * u**2 if u <= k else k * u - 0.5 * k**2
    assert rise == pytest.approx(2 * huber, rel=0.3)


def _recess(x0: float, x1: float) -> list[list[float]]:
    """A recess 0.15 m deep in the left wall (y = 1) from x0 to x1 [m]."""
    return [[x0, 1.0, x0, 1.15], [x0, 1.15, x1, 1.15], [x1, 1.15, x1, 1.0]]


def test_edges_in_a_row_closer_than_the_drift_are_left_out_not_mismatched():
    """Two recesses 0.1 m apart are the first thing the return pass meets after the slide:
    edges of the pair are predicted 0.15 m off, as near one edge of it as another, so
    those observations are dropped, and every edge seen again is a true one."""
    left = [[13.0, 1.0, 17.0, 1.0], *_recess(17.0, 17.2), [17.2, 1.0, 17.3, 1.0]]
    left += [*_recess(17.3, 17.5), [17.5, 1.0, 30.0, 1.0]]
    walls = np.vstack([WALLS[WALLS[:, 0] != 13.0], left])
    truth = np.vstack([TRUE_EDGES[:, :2], [[17.0, 1.0], [17.2, 1.0], [17.3, 1.0], [17.5, 1.0]]])
    sm, t, poses = _run(SmootherParams().edge_sigma_m, walls)
    src = sm.sources["edges"]
    assert src.dropped >= 2
    # taken for each other, the pair pulls the return pass 0.085 m along the track
    assert _along_error(sm, t, poses).max() < 0.03  # measured 0.015
    est = src.edges(sm)
    again = est[est[:, 3] >= 2]
    assert len(again) >= len(TRUE_EDGES)  # the edges met after the slide was taken out
    for x, y, _, _ in again:
        assert np.hypot(truth[:, 0] - x, truth[:, 1] - y).min() < 0.04, (x, y)


def _feed(src: EdgeSource, run: list[tuple[float, float, float]]) -> None:
    """Left-side points (x along, lateral, heading [rad]) of one keyframe at the origin:
    the odometry and the motion from the keyframe are the same pose."""
    for i, (x, lat, th) in enumerate(run):
        pose = np.array([x, 0.0, th])
        src.add(0, pose, 0.05 * i, ((0.0, lat), 1, pose))


def test_a_step_while_turning_or_across_a_gap_is_no_edge():
    """The scan plane sweeping round at a turn draws steps, and so does a run broken by a
    gap; neither is an edge. Straight and unbroken, the step is one, at the corner of the
    nearer surface half-way between the scans."""
    step = [(0.02 * i, 1.0 if i < 3 else 1.3, 0.0) for i in range(6)]
    gap = [(x + (0.5 if i >= 3 else 0.0), lat, th) for i, (x, lat, th) in enumerate(step)]
    turning = [(x, lat, math.radians(i)) for i, (x, lat, _) in enumerate(step)]
    for run in (gap, turning):
        src = EdgeSource(SmootherParams())
        _feed(src, run)
        assert src._pending == {}
    src = EdgeSource(SmootherParams())
    _feed(src, step)
    (obs,) = src._pending[0]
    assert obs.q == pytest.approx([0.05, 1.0])
    assert obs.depth == pytest.approx(0.3)
    assert obs.normal == pytest.approx(-math.pi / 2)  # the wall's normal towards the robot
    assert abs(obs.solid) == pytest.approx(math.pi)  # the nearer surface lies behind
    src = EdgeSource(SmootherParams())
    _feed(src, [(x, 1.3 if i < 3 else 1.0, th) for i, (x, _, th) in enumerate(step)])
    (obs,) = src._pending[0]
    assert obs.q == pytest.approx([0.05, 1.0])  # stepping in: the nearer surface ahead
    assert obs.solid == pytest.approx(0.0)
    bumpy = [(x, lat + (0.03 if i == 1 else 0.0), th) for i, (x, lat, th) in enumerate(step)]
    src = EdgeSource(SmootherParams())
    _feed(src, bumpy)
    assert src._pending == {}  # a surface not flat to edge_flat_m beside the step


def test_edges_are_off_at_sigma_zero_and_refuse_a_bad_side():
    src = EdgeSource(SmootherParams(edge_sigma_m=0.0))
    _feed(src, [(0.02 * i, 1.0 if i < 3 else 1.3, 0.0) for i in range(6)])
    assert src._pending == {}
    with pytest.raises(ValueError, match="side code"):
        EdgeSource(SmootherParams()).add(0, np.zeros(3), 0.0, ((0.0, 1.0), 0, (0.0, 0.0, 0.0)))


def test_the_simulated_corridor_s_edges_are_its_door_frames_seen_on_both_passes():
    """The whole pipeline on the simulated fiee corridor (two passes, the default
    configuration): every edge seen on both passes is the corner of a solid (a door
    frame, a closed door's leaf, a stair riser), to within the scan spacing."""
    run = LockstepSimulation(
        "fiee_corridor", "two-pass", 2, mount=Params().laser.mount.matrix()
    ).run()
    pipeline = Pipeline(Params())
    for ev in run.events:
        pipeline.step(ev)
    pipeline.flush()
    src = pipeline.smoother.sources["edges"]
    est = src.edges(pipeline.smoother)
    again = est[est[:, 3] >= 2]
    assert len(again) >= 10
    assert src.revisits >= len(again)
    world = start_to_world(run.start, again[:, :2])
    w = run.world
    signs = np.array([(sx, sy) for sx in (-1, 1) for sy in (-1, 1)], dtype=float)
    local = signs[None, :, :] * w.half[:, None, :2]  # each solid's footprint corners
    corners = w.centers[:, None, :2] + np.stack(
        [
            w.cos[:, None] * local[..., 0] - w.sin[:, None] * local[..., 1],
            w.sin[:, None] * local[..., 0] + w.cos[:, None] * local[..., 1],
        ],
        axis=-1,
    )
    corners = corners.reshape(-1, 2)
    d = np.hypot(*(world[:, None, :] - corners[None, :, :]).transpose(2, 0, 1)).min(axis=1)
    assert d.max() < 0.04, d  # measured: 14 edges, 0.007-0.020 m

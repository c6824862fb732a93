"""Along-track features for the smoother: edges of surfaces that cross the scan plane.

The scan plane is vertical and across the direction of travel, so a wall along the
corridor never shows how far the robot has driven: its wall-base point (one per side per
scan, :mod:`server.core.landmarks.wall_base`) keeps its lateral distance however far the
robot goes. A surface that *crosses* the plane does show it: where a door recess, a
cabinet, a pillar or a stair riser begins, the side's lateral distance steps between two
scans, at one place along the corridor. Seen again on a later pass, that place ties the
pose of the later pass to the earlier one along the track, which no wall does.

**Detection** (per side, in the odometry frame; measurement ``(p, side, odometry)``: the
wall-base point (x, y) [m] in the robot frame at its time, its side 1 left / -1 right, and
the odometry pose (x, y, theta) at that time). The side's last ``2 n`` points
(``n = EDGE_SAMPLES``), consecutive points at most ``MAX_SPACING_M`` apart along the track
and turned at most ``MAX_TURN_DEG`` from the first (else the run of points starts again),
hold an edge between the n-th and the next when each half is flat (every lateral distance
``|p_y|`` within ``edge_flat_m`` of its half's median) and the medians differ by a step
``edge_min_step_m <= |step| <= MAX_STEP_M`` (a farther surface, e.g. an open door's room,
is no surface to come back to). The edge is the corner of the nearer surface: its point
``a`` next to the step, moved along the travel direction ``d`` by half the way to the far
surface's point ``b`` (the true edge lies anywhere between the two scans)::

    E = w_a + ((o_b - o_a) . d / 2) d       (w = o (+) p: the point in the odometry frame)

kept in the frame of ``a``'s keyframe with its descriptor: the wall's normal towards the
robot, the direction from the edge to the nearer surface (``-d`` if it came first, ``+d``
if after) and the step's depth ``|step|`` [m].

**Association** (when ``a``'s keyframe closes, the edge put into the start frame with the
keyframe's estimate): a known edge last seen at least ``REVISIT_M`` of travel ago whose
normal and nearer-surface direction are each within ``ANGLE_GATE_DEG`` of the new one's,
whose depth is within ``max(DEPTH_GATE_M, DEPTH_GATE_FRACTION x depth)``, whose offset
along the normal is within ``LATERAL_GATE_M`` and whose offset along the track is within
``edge_gate_m``: the nearest along the track, unless a second one lies within twice its
offset plus ``AMBIGUITY_M`` (then the observation is dropped: doors in a row look alike).
Otherwise the edge is a new landmark ``E_j`` (gtsam ``Point2``, the start frame), its
initial value the observation.

**Factor**: the edge as seen from keyframe ``X_k``, gtsam's bearing-range factor (pose to
point) with the measured ``q`` in the keyframe's frame::

    bearing = atan2(q_y, q_x),  range = |q|,
    s.d. (edge_sigma_m / range [rad], edge_sigma_m [m]) behind a Huber (huber_k)

so ``edge_sigma_m`` is the s.d. both along the track and across it. A new edge's first
factor only places it; every later one moves the poses of both passes towards each other
along the track (and the Huber's linear pull bounds what a wrong association can do).
A revisit after ``loop_min_m`` of travel counts as a loop closure
(:meth:`server.core.estimation.smoother.Smoother.note_loop_closure`).

What edges cannot do: a forward scale error that is the same on every pass stretches both
passes alike (driven out s x and back s (L - x) from s L, the edge is at s x both times),
so revisits see no disagreement; the scale comes from the NorthStar's x/y, the scan plane
sweeping round at corners, and ``robotino-slam calibrate``. Edges take out what differs
between passes: slip, the lateral slip of turns, heading errors that shift a return.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import E

from server.core.estimation.smoother import Keyframe, Smoother, compose, inverse
from server.core.kinematics import wrap_angle
from server.core.landmarks.wall_base import LEFT, RIGHT
from server.core.params import FilterParams, SmootherParams

#: Points on each side of a step that must be flat [-].
EDGE_SAMPLES = 3
#: Consecutive points of a run at most this far apart along the track [m] (a gap: a run
#: starts again).
MAX_SPACING_M = 0.1
#: ... and the robot turned at most this much across the run [deg] (the scan plane sweeping
#: round at a turn draws steps that are no edge).
MAX_TURN_DEG = 3.0
#: The largest step that is an edge [m].
MAX_STEP_M = 1.0
#: A known edge is a candidate only if last seen at least this much travel ago [m] (the
#: same pass does not see one edge twice; a second edge close by is another edge).
REVISIT_M = 2.0
#: Gates of an edge seen again: normal and nearer-surface direction [deg], depth [m] or
#: fraction of it, offset along the normal [m]; a second candidate within twice the best
#: one's offset along the track plus this [m] makes the observation ambiguous.
ANGLE_GATE_DEG = 30.0
DEPTH_GATE_M = 0.04
DEPTH_GATE_FRACTION = 0.25
LATERAL_GATE_M = 0.15
AMBIGUITY_M = 0.1
#: The coarse pass over every edge's last refreshed estimate widens the position gates by
#: this factor; its candidates are then refreshed and gated exactly.
COARSE_SLACK = 2.0
#: :meth:`EdgeSource._associate`'s answers besides an edge's index.
NEW_EDGE = -1
AMBIGUOUS = -2


@dataclass(frozen=True)
class EdgeObservation:
    """An edge in the frame of keyframe ``k``: position ``q`` (x, y) [m], the wall's
    normal towards the robot ``normal`` and the direction to the nearer surface ``solid``
    [rad, keyframe frame], the step's ``depth`` [m]."""

    k: int
    q: np.ndarray
    normal: float
    solid: float
    depth: float


@dataclass
class _Sample:
    """A wall-base point of one side: its keyframe ``k``, the motion from the keyframe
    ``relative``, the odometry pose at its time, the point ``p`` (robot frame) [m]."""

    k: int
    relative: np.ndarray
    odometry: np.ndarray
    p: np.ndarray

    @property
    def lateral(self) -> float:
        return abs(float(self.p[1]))


@dataclass
class _Edges:
    """The edges in the graph: positions as of their last refresh [m], descriptor angles
    [rad, start frame], depth [m], the distance driven when each was last seen [m]."""

    xy: list[np.ndarray] = field(default_factory=list)
    normal: list[float] = field(default_factory=list)
    solid: list[float] = field(default_factory=list)
    depth: list[float] = field(default_factory=list)
    seen_at_m: list[float] = field(default_factory=list)
    #: observations of each edge
    hits: list[int] = field(default_factory=list)


def _detect_edge(run: list[_Sample], params: SmootherParams) -> EdgeObservation | None:
    """The edge between the halves of ``run`` (2 EDGE_SAMPLES points of one side, in
    order), or None (module docstring, *Detection*)."""
    n = len(run) // 2
    lateral = [s.lateral for s in run]  # plain floats: called for every point of a side
    before, after = lateral[:n], lateral[n:]
    mb, ma = _median(before), _median(after)
    step = ma - mb
    if not params.edge_min_step_m <= abs(step) <= MAX_STEP_M:
        return None
    flat = params.edge_flat_m
    if max(abs(x - mb) for x in before) > flat or max(abs(x - ma) for x in after) > flat:
        return None
    a, b = (run[n - 1], run[n]) if step > 0 else (run[n], run[n - 1])
    th = float(a.odometry[2])
    d = np.array([math.cos(th), math.sin(th)])
    w = compose(a.odometry, np.array([a.p[0], a.p[1], 0.0]))[:2]
    edge = w + 0.5 * float((b.odometry[:2] - a.odometry[:2]) @ d) * d
    local = compose(inverse(a.odometry), np.array([edge[0], edge[1], 0.0]))
    q = compose(a.relative, local)[:2]
    heading = float(a.relative[2])  # the robot's heading in the keyframe's frame
    normal = heading - math.pi / 2 if a.p[1] > 0 else heading + math.pi / 2
    solid = heading + math.pi if step > 0 else heading
    return EdgeObservation(a.k, q, float(wrap_angle(normal)), float(wrap_angle(solid)), abs(step))


def _median(values: list[float]) -> float:
    """The median of a few floats (numpy's: the mean of the two middle ones if even)."""
    v = sorted(values)
    m = len(v) // 2
    return v[m] if len(v) % 2 else 0.5 * (v[m - 1] + v[m])


class EdgeSource:
    """Edges of surfaces crossing the scan plane as point landmarks (module docstring)."""

    name = "edges"

    def __init__(self, params: SmootherParams) -> None:
        self.params = params
        self._runs: dict[int, deque[_Sample]] = {
            LEFT: deque(maxlen=2 * EDGE_SAMPLES),
            RIGHT: deque(maxlen=2 * EDGE_SAMPLES),
        }
        self._pending: dict[int, list[EdgeObservation]] = {}
        self._closed = -1
        self._edges = _Edges()
        #: observations of an edge seen before (the ones that tie passes)
        self.revisits = 0
        #: observations dropped as ambiguous, or whose keyframe had closed
        self.dropped = 0

    def set_params(self, params: SmootherParams, ekf: FilterParams) -> None:
        """New gates and noise from the next closed keyframe on."""
        self.params = params

    @property
    def n_edges(self) -> int:
        """Edges in the graph."""
        return len(self._edges.xy)

    def edges(self, smoother: Smoother) -> np.ndarray:
        """(M, 4) x, y [m], depth [m], observations: the smoothed edges (start frame)."""
        out = np.zeros((self.n_edges, 4))
        for j in range(self.n_edges):
            out[j, :2] = smoother.estimate_vector(E(j))
        out[:, 2], out[:, 3] = self._edges.depth, self._edges.hits
        return out

    def add(self, k: int, relative: np.ndarray, t: float, measurement: tuple) -> None:
        """A wall-base point ``(p, side, odometry)`` (module docstring)."""
        if self.params.edge_sigma_m <= 0.0:
            return
        p, side, odometry = measurement
        if side not in (LEFT, RIGHT):
            raise ValueError(f"side code must be {LEFT} or {RIGHT}, got {side}")
        p = np.asarray(p, dtype=float)[:2]
        odometry = np.asarray(odometry, dtype=float)[:3]
        if not (np.isfinite(p).all() and np.isfinite(odometry).all()):
            return
        run = self._runs[side]
        sample = _Sample(k, np.asarray(relative, dtype=float), odometry, p)
        if run and not self._continues(run, sample):
            run.clear()
        run.append(sample)
        if len(run) < run.maxlen:
            return
        found = _detect_edge(list(run), self.params)
        if found is None:
            return
        if found.k <= self._closed:
            self.dropped += 1
            return
        self._pending.setdefault(found.k, []).append(found)

    @staticmethod
    def _continues(run: deque[_Sample], sample: _Sample) -> bool:
        """Whether ``sample`` extends ``run`` (spacing along the track, turn)."""
        last, first = run[-1].odometry, run[0].odometry
        th = float(last[2])
        ahead = (sample.odometry[0] - last[0]) * math.cos(th) + (
            sample.odometry[1] - last[1]
        ) * math.sin(th)
        turn = abs(float(wrap_angle(sample.odometry[2] - first[2])))
        return abs(ahead) <= MAX_SPACING_M and turn <= math.radians(MAX_TURN_DEG)

    def close(
        self,
        frame: Keyframe,
        smoother: Smoother,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> None:
        self._closed = frame.k
        found = self._pending.pop(frame.k, None)
        if not found:
            return
        p = self.params
        noise_k = gtsam.noiseModel.mEstimator.Huber.Create(p.huber_k)
        for obs in found:
            world = compose(frame.pose, np.array([obs.q[0], obs.q[1], 0.0]))[:2]
            normal = float(wrap_angle(obs.normal + frame.pose[2]))
            solid = float(wrap_angle(obs.solid + frame.pose[2]))
            j = self._associate(world, normal, solid, obs.depth, frame.odometry_m, smoother)
            if j == AMBIGUOUS:
                self.dropped += 1
                continue
            if j == NEW_EDGE:
                j = self._new_edge(world, normal, solid, obs.depth, values)
            else:
                self.revisits += 1
                if frame.odometry_m - self._edges.seen_at_m[j] >= p.loop_min_m:
                    smoother.note_loop_closure()
            self._edges.seen_at_m[j] = frame.odometry_m
            self._edges.hits[j] += 1
            rng = float(np.hypot(obs.q[0], obs.q[1]))
            sigmas = np.array([p.edge_sigma_m / max(rng, 1e-3), p.edge_sigma_m])
            noise = gtsam.noiseModel.Robust.Create(
                noise_k, gtsam.noiseModel.Diagonal.Sigmas(sigmas)
            )
            bearing = gtsam.Rot2(math.atan2(obs.q[1], obs.q[0]))
            graph.add(gtsam.BearingRangeFactor2D(frame.key, E(j), bearing, rng, noise))

    def _new_edge(
        self, world: np.ndarray, normal: float, solid: float, depth: float, values: gtsam.Values
    ) -> int:
        e = self._edges
        j = len(e.xy)
        e.xy.append(world)
        e.normal.append(normal)
        e.solid.append(solid)
        e.depth.append(depth)
        e.seen_at_m.append(-math.inf)
        e.hits.append(0)
        values.insert(E(j), gtsam.Point2(float(world[0]), float(world[1])))
        return j

    def _associate(
        self,
        world: np.ndarray,
        normal: float,
        solid: float,
        depth: float,
        odometry_m: float,
        smoother: Smoother,
    ) -> int:
        """The known edge seen again (module docstring, *Association*): its index,
        NEW_EDGE for none, AMBIGUOUS for an observation two edges could explain."""
        e = self._edges
        if not e.xy:
            return NEW_EDGE
        ok = (
            (np.abs(wrap_angle(np.array(e.normal) - normal)) <= math.radians(ANGLE_GATE_DEG))
            & (np.abs(wrap_angle(np.array(e.solid) - solid)) <= math.radians(ANGLE_GATE_DEG))
            & (np.abs(np.array(e.depth) - depth) <= max(DEPTH_GATE_M, DEPTH_GATE_FRACTION * depth))
            & (odometry_m - np.array(e.seen_at_m) >= REVISIT_M)
        )
        cand = np.flatnonzero(ok)
        if cand.size == 0:
            return NEW_EDGE
        along, across = self._offsets(np.array([e.xy[j] for j in cand]), world, solid)
        near = (along <= COARSE_SLACK * self.params.edge_gate_m) & (
            across <= COARSE_SLACK * LATERAL_GATE_M
        )
        cand = cand[near]
        if cand.size == 0:
            return NEW_EDGE
        for j in cand.tolist():
            e.xy[j] = smoother.estimate_vector(E(j))
        along, across = self._offsets(np.array([e.xy[j] for j in cand]), world, solid)
        inside = (along <= self.params.edge_gate_m) & (across <= LATERAL_GATE_M)
        if not inside.any():
            return NEW_EDGE
        order = np.argsort(np.where(inside, along, np.inf))
        best = order[0]
        if inside.sum() > 1 and along[order[1]] <= 2.0 * along[best] + AMBIGUITY_M:
            return AMBIGUOUS
        return int(cand[best])

    @staticmethod
    def _offsets(xy: np.ndarray, world: np.ndarray, solid: float) -> tuple[np.ndarray, np.ndarray]:
        """|offset| along the track (``solid``'s direction) and across it [m] of the edges
        ``xy`` (M, 2) from ``world``."""
        d = xy - world
        c, s = math.cos(solid), math.sin(solid)
        return np.abs(d[:, 0] * c + d[:, 1] * s), np.abs(-d[:, 0] * s + d[:, 1] * c)

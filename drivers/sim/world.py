"""The simulated world: a floor, a ceiling and oriented boxes, and a vectorized ray caster.

World file format (JSON, one object; every length in metres, angles in degrees):

```
{
  "name": "fiee_corridor",
  "description": "free text",
  "floor_z": 0.0,                       # height of the floor plane
  "ceiling_z": 3.0,                     # height of the ceiling plane
  "start": {"x": 1.0, "y": 0.0, "theta_deg": 0.0},      # the robot's start pose
  "solids": [                           # oriented boxes: yawed about the vertical axis
    {"kind": "wall", "name": "wall_left_0",
     "center": [x, y, z], "size": [lx, ly, lz], "yaw_deg": 0.0,
     "recessed": false},                # lamps only: the ceiling is cut above the footprint
    ...
  ],
  "northstar": [                        # NorthStar 2 projector rooms (drivers.sim.northstar_model)
    {"room": 1, "x": 5.0, "y": 0.0, "theta_deg": 30.0, "ceiling_m": 3.0, "reach_m": 5.0}
  ],
  "landmarks": {                        # the true walls and corners (landmark evaluation)
    "walls": [[x0, y0, x1, y1], ...],   # wall faces as floor-plan segments
    "corners": [[x, y], ...]            # where two wall faces meet
  },
  "routes": {                           # waypoint routes an operator drives
    "two-pass": {"waypoints": [[x, y], ...], "second_pass_from": 2}
  }
}
```

Kinds: ``wall``, ``door_closed``, ``door_open`` (a leaf rotated open about its hinge),
``door_recess`` (door frame and reveal), ``lamp``, ``notice_board``, ``box``, ``person_torso``,
``person_head``, ``person_arm``, ``person_leg``, ``stair_riser``, ``cabinet``, ``pillar``,
``glass`` (a pane that returns nothing: a beam that meets it gives no echo, as a Hokuyo's
beam on clear glass mostly does; the chassis still cannot pass it).

A world name ``random:N`` (N an integer) is a generated building
(:func:`drivers.sim.random_world.random_world`): the same N, the same world.

A box is ``center`` + half sizes ``size / 2`` in its own frame, rotated by ``yaw`` about
+z: a world point p lies in the box when |R(-yaw) (p - center)| <= size / 2 per axis.
A ``recessed`` lamp cuts its footprint out of the ceiling plane, so a ray going up there
passes the ceiling plane and meets the lamp's bottom face above it (a recess, as in the
original system's maps: docs/original-system.md).

Frames: world frame x, y horizontal, z up; the ray caster works in world coordinates.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drivers.sim.random_world import random_world

#: Folder of the shipped world files.
WORLDS_DIR = Path(__file__).with_name("worlds")

#: Solid kinds a world file may use.
KINDS = (
    "wall",
    "door_closed",
    "door_open",
    "door_recess",
    "lamp",
    "notice_board",
    "box",
    "person_torso",
    "person_head",
    "person_arm",
    "person_leg",
    "stair_riser",
    "cabinet",
    "pillar",
    "glass",
)

#: ``solid_index`` codes of :meth:`World.raycast` for the planes and for no hit.
HIT_FLOOR, HIT_CEILING, HIT_NONE = -1, -2, -3
#: Hits farther than this [m] (rays grazing a plane) count as no hit.
FAR_M = 1.0e4


class WorldError(ValueError):
    """A world file or a ray-casting request is malformed."""


@dataclass(frozen=True)
class Solid:
    """One oriented box: ``center`` [m], full ``size`` [m], ``yaw`` [rad] about +z."""

    kind: str
    name: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    recessed: bool = False


@dataclass(frozen=True)
class Route:
    """Floor-plan waypoints (x, y) [m]; the second pass starts at ``second_pass_from``."""

    waypoints: tuple[tuple[float, float], ...]
    second_pass_from: int | None = None


@dataclass
class World:
    """Floor and ceiling planes plus oriented boxes; see the module docstring for the format.

    Arrays (M = number of solids): ``centers`` (M, 3), ``half`` (M, 3) half sizes, ``cos``
    and ``sin`` (M,) of each yaw, ``radius`` (M,) the horizontal bounding radius.
    """

    name: str
    floor_z: float
    ceiling_z: float
    solids: list[Solid]
    start: tuple[float, float, float]
    northstar: list[dict] = field(default_factory=list)
    walls: list[tuple[float, float, float, float]] = field(default_factory=list)
    corners: list[tuple[float, float]] = field(default_factory=list)
    routes: dict[str, Route] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        if not self.ceiling_z > self.floor_z:
            raise WorldError(f"ceiling_z {self.ceiling_z} must be above floor_z {self.floor_z}")
        for s in self.solids:
            if s.kind not in KINDS:
                raise WorldError(f"solid {s.name!r}: unknown kind {s.kind!r}; one of {KINDS}")
            if min(s.size) <= 0:
                raise WorldError(f"solid {s.name!r}: sizes must be > 0, got {s.size}")
        m = len(self.solids)
        self.centers = np.array([s.center for s in self.solids], dtype=float).reshape(m, 3)
        self.half = np.array([s.size for s in self.solids], dtype=float).reshape(m, 3) / 2.0
        yaw = np.array([s.yaw for s in self.solids], dtype=float)
        self.cos, self.sin = np.cos(yaw), np.sin(yaw)
        self.radius = np.hypot(self.half[:, 0], self.half[:, 1])
        self.radius3 = np.linalg.norm(self.half, axis=1)
        self.kinds = np.array([s.kind for s in self.solids])
        self._recess = np.array([i for i, s in enumerate(self.solids) if s.recessed], dtype=int)
        self._glass = np.flatnonzero(self.kinds == "glass")

    # -- geometry ---------------------------------------------------------------------------

    def to_local(self, points: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the frames of solids ``index`` (N,): R(-yaw) (p - center)."""
        d = points - self.centers[index]
        c, s = self.cos[index], self.sin[index]
        return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])

    def surface_distance(self, points: np.ndarray, index: np.ndarray) -> np.ndarray:
        """Unsigned distance [m] from each point (N, 3) to the surface it belongs to.

        ``index`` (N,) holds a solid index (distance to that box's surface), HIT_FLOOR or
        HIT_CEILING (distance to the plane; a recessed lamp's footprint still counts as the
        ceiling plane's height). Entries with HIT_NONE give NaN.
        """
        points = np.asarray(points, dtype=float)
        index = np.asarray(index)
        out = np.full(len(points), np.nan)
        floor, ceil = index == HIT_FLOOR, index == HIT_CEILING
        out[floor] = np.abs(points[floor, 2] - self.floor_z)
        out[ceil] = np.abs(points[ceil, 2] - self.ceiling_z)
        box = index >= 0
        if box.any():
            q = np.abs(self.to_local(points[box], index[box])) - self.half[index[box]]
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
            inside = np.minimum(q.max(axis=1), 0.0)
            out[box] = np.abs(outside + inside)
        return out

    def in_recess(self, xy: np.ndarray, lamps: np.ndarray | None = None) -> np.ndarray:
        """True where floor-plan points (N, 2) lie under a recessed lamp's footprint.

        ``lamps`` restricts the test to those solid indices (all recessed lamps if None).
        """
        lamps = np.asarray(self._recess if lamps is None else lamps, dtype=np.int64)
        if len(lamps) == 0 or len(xy) == 0:
            return np.zeros(len(xy), dtype=bool)
        d = xy[:, None, :] - self.centers[None, lamps, :2]
        c, s = self.cos[lamps], self.sin[lamps]
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        half = self.half[lamps]
        return ((np.abs(lx) <= half[:, 0]) & (np.abs(ly) <= half[:, 1])).any(axis=1)

    def raycast(
        self, origins: np.ndarray, dirs: np.ndarray, max_range: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cast rays; return ``(ranges (N,), solid_index (N,))``.

        ``origins`` (N, 3) [m] and ``dirs`` (N, 3) (normalised here) in the world frame.
        ``ranges`` is the distance to the first surface (inf when nothing is hit);
        ``solid_index`` is the solid hit, HIT_FLOOR (-1), HIT_CEILING (-2) or HIT_NONE (-3).
        With ``max_range`` [m] only solids that can lie within it are tested: those near the
        origins and, for a fan of rays in (nearly) one plane such as a laser scan, near that
        plane (see :meth:`_plane_cull`); solids beyond ``max_range`` may then be missed.

        Slab method per box, all rays against all boxes at once: in the box frame
        (o', d' = R(-yaw) (o - c), R(-yaw) d) the ray is inside slab k for
        t in [(-h_k - o'_k)/d'_k, (h_k - o'_k)/d'_k] (sorted); the entry t_in is the largest
        lower end, the exit t_out the smallest upper end, and the box is hit at t_in when
        0 <= t_in <= t_out (a ray parallel to a slab has 1/d' = inf and is inside it for all t
        or for none). A ray starting inside a box does not see that box. A ray whose first
        surface is ``glass`` hits nothing (inf, HIT_NONE).
        Planes: t = (z_plane - o_z) / d_z for d_z < 0 (floor) and d_z > 0 (ceiling, unless
        the point lies under a recessed lamp's footprint).
        """
        o = np.asarray(origins, dtype=float)
        d = np.asarray(dirs, dtype=float)
        if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
            raise WorldError(f"raycast needs origins and dirs of shape (N, 3), got {o.shape}")
        norm = np.linalg.norm(d, axis=1)
        if np.any(norm == 0) or not np.all(np.isfinite(norm)):
            raise WorldError("raycast directions must be finite and non-zero")
        d = d / norm[:, None]
        n = len(o)
        best = np.full(n, np.inf)
        index = np.full(n, HIT_NONE, dtype=np.int64)

        # Candidate boxes, culled to those within reach of the rays' origins.
        sel = np.arange(len(self.solids))
        if max_range is not None and len(sel):
            mid = o[:, :2].mean(axis=0)
            spread = np.max(np.linalg.norm(o[:, :2] - mid, axis=1))
            dist = np.linalg.norm(self.centers[:, :2] - mid, axis=1) - self.radius
            sel = np.flatnonzero(dist <= max_range + spread)
            sel = self._plane_cull(o, d, sel, max_range, spread)

        # Floor and ceiling planes.
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = np.where(dz < 0, (self.floor_z - o[:, 2]) / dz, np.inf)
            tc = np.where(dz > 0, (self.ceiling_z - o[:, 2]) / dz, np.inf)
        tf[tf < 0] = np.inf
        tc[tc < 0] = np.inf
        if len(self._recess):
            up = np.isfinite(tc)
            hit_xy = o[up, :2] + tc[up, None] * d[up, :2]
            cut = self.in_recess(hit_xy, np.intersect1d(sel, self._recess))
            tc[np.flatnonzero(up)[cut]] = np.inf
        floor = tf < best
        best[floor], index[floor] = tf[floor], HIT_FLOOR
        ceil = tc < best
        best[ceil], index[ceil] = tc[ceil], HIT_CEILING

        # Boxes.
        if len(sel):
            c, s = self.cos[sel], self.sin[sel]
            h = self.half[sel]
            px = o[:, 0:1] - self.centers[sel, 0]
            py = o[:, 1:2] - self.centers[sel, 1]
            pz = o[:, 2:3] - self.centers[sel, 2]
            dx, dy = d[:, 0:1], d[:, 1:2]
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                # (lo, 1/ld) per axis in the box frame; the z slab needs no rotation.
                axes = (
                    (c * px + s * py, 1.0 / (c * dx + s * dy), h[:, 0]),
                    (c * py - s * px, 1.0 / (c * dy - s * dx), h[:, 1]),
                    (pz, 1.0 / d[:, 2:3], h[:, 2]),
                )
                t_in = t_out = None
                for lo, inv, hk in axes:
                    t1 = (-hk - lo) * inv
                    t2 = (hk - lo) * inv
                    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
                    t_in = near if t_in is None else np.maximum(t_in, near)
                    t_out = far if t_out is None else np.minimum(t_out, far)
            t_hit = np.where((t_in >= 0) & (t_in <= t_out), t_in, np.inf)
            k = np.argmin(t_hit, axis=1)
            tk = t_hit[np.arange(n), k]
            closer = tk < best
            best[closer] = tk[closer]
            index[closer] = sel[k[closer]]
        far = best > FAR_M
        if len(self._glass):
            far |= np.isin(index, self._glass)
        best[far], index[far] = np.inf, HIT_NONE
        return best, index

    def _plane_cull(
        self, o: np.ndarray, d: np.ndarray, sel: np.ndarray, max_range: float, spread: float
    ) -> np.ndarray:
        """Drop boxes that cannot meet rays whose directions (nearly) share a plane.

        With n the normal of the plane the directions fit best (the eigenvector of the
        smallest eigenvalue of d^T d) and eps = max |d . n|, a ray's points within
        ``max_range`` lie within spread' + eps max_range of the plane through the origins'
        mean (spread' the origins' largest offset along n), so a box whose bounding sphere
        is farther than that is skipped. A single laser scan is such a fan of rays.
        """
        if len(d) < 3 or len(sel) == 0:
            return sel
        _, vecs = np.linalg.eigh(d.T @ d)
        n = vecs[:, 0]
        eps = float(np.max(np.abs(d @ n)))
        mid = o.mean(axis=0)
        off = float(np.max(np.abs((o - mid) @ n)))
        gap = np.abs((self.centers[sel] - mid) @ n) - self.radius3[sel]
        return sel[gap <= off + eps * max_range + 1e-9]

    # -- floor-plan queries -----------------------------------------------------------------

    def footprint_distance(
        self, xy: np.ndarray, z_low: float, z_high: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal distance [m] from floor-plan points (N, 2) to the nearest solid.

        Only solids overlapping the height band [z_low, z_high] count. Returns
        ``(distance (N,), solid index (N,))`` (inf and -3 when there is none); a point
        inside a footprint has distance 0.
        """
        xy = np.atleast_2d(np.asarray(xy, dtype=float))
        lo = self.centers[:, 2] - self.half[:, 2]
        hi = self.centers[:, 2] + self.half[:, 2]
        sel = np.flatnonzero((hi >= z_low) & (lo <= z_high))
        if len(sel) == 0:
            return np.full(len(xy), np.inf), np.full(len(xy), HIT_NONE)
        d = xy[:, None, :] - self.centers[None, sel, :2]
        c, s = self.cos[sel], self.sin[sel]
        lx = np.abs(c * d[..., 0] + s * d[..., 1]) - self.half[sel, 0]
        ly = np.abs(-s * d[..., 0] + c * d[..., 1]) - self.half[sel, 1]
        dist = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
        k = np.argmin(dist, axis=1)
        return dist[np.arange(len(xy)), k], sel[k]


def _solid_from_json(i: int, obj: dict) -> Solid:
    try:
        center = tuple(float(v) for v in obj["center"])
        size = tuple(float(v) for v in obj["size"])
        if len(center) != 3 or len(size) != 3:
            raise WorldError(f"solid {i}: center and size need 3 values")
        return Solid(
            kind=str(obj["kind"]),
            name=str(obj.get("name", f"solid_{i}")),
            center=center,  # type: ignore[arg-type]
            size=size,  # type: ignore[arg-type]
            yaw=math.radians(float(obj.get("yaw_deg", 0.0))),
            recessed=bool(obj.get("recessed", False)),
        )
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, WorldError):
            raise
        raise WorldError(f"solid {i} is malformed: {exc!r}") from exc


def world_from_json(obj: dict) -> World:
    """Build a :class:`World` from the parsed JSON object (format: module docstring)."""
    try:
        start = obj.get("start", {})
        routes = {
            name: Route(
                waypoints=tuple((float(p[0]), float(p[1])) for p in r["waypoints"]),
                second_pass_from=r.get("second_pass_from"),
            )
            for name, r in obj.get("routes", {}).items()
        }
        marks = obj.get("landmarks", {})
        return World(
            name=str(obj["name"]),
            description=str(obj.get("description", "")),
            floor_z=float(obj.get("floor_z", 0.0)),
            ceiling_z=float(obj["ceiling_z"]),
            solids=[_solid_from_json(i, s) for i, s in enumerate(obj["solids"])],
            start=(
                float(start.get("x", 0.0)),
                float(start.get("y", 0.0)),
                math.radians(float(start.get("theta_deg", 0.0))),
            ),
            northstar=list(obj.get("northstar", [])),
            walls=[tuple(float(v) for v in w) for w in marks.get("walls", [])],  # type: ignore[misc]
            corners=[tuple(float(v) for v in c) for c in marks.get("corners", [])],  # type: ignore[misc]
            routes=routes,
        )
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        if isinstance(exc, WorldError):
            raise
        raise WorldError(f"world file is malformed: {exc!r}") from exc


RANDOM_PREFIX = "random:"


def load_world(name_or_path: str | Path) -> World:
    """Load a shipped world by name (``fiee_corridor``, ``loop_200m2``), a generated one
    (``random:N``) or a JSON file path."""
    if isinstance(name_or_path, str) and name_or_path.startswith(RANDOM_PREFIX):
        text = name_or_path[len(RANDOM_PREFIX) :]
        try:
            n = int(text)
        except ValueError:
            raise WorldError(f"random world needs an integer: 'random:N', got {text!r}") from None
        return world_from_json(random_world(n))
    path = Path(name_or_path)
    if not path.suffix:
        path = WORLDS_DIR / f"{name_or_path}.json"
    if not path.is_file():
        shipped = sorted(p.stem for p in WORLDS_DIR.glob("*.json"))
        raise WorldError(f"no world {str(name_or_path)!r}; shipped worlds: {shipped}")
    try:
        obj = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise WorldError(f"{path}: not valid JSON: {exc}") from exc
    return world_from_json(obj)

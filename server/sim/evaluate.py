"""Accuracy evaluation: run the pipeline on a simulated route and compare it with the truth.

``evaluate(world, route, seed, mode)`` simulates ``route`` in ``world`` with every random
element from ``seed`` (:class:`server.sim.simulation.LockstepSimulation`, laser on
``params.laser.mount``), feeds the events to a :class:`server.core.pipeline.Pipeline` per EKF
mode and returns the JSON contract of the evaluate command::

    {"world", "route", "seed", "profile", "robot_errors", "elapsed_s", "realtime_factor",
     "sim_duration_s",
     "modes": {"<mode>": {"trajectory": {"ekf": {"rms_m", "max_m", "rms_deg"},
                                         "odometry": {...}, "northstar": {...}},
                          "map": {"median_m", "p90_m", "rms_m",
                                  "surface": {"median_m", "p90_m", "rms_m"},
                                  "position": {"median_m", "p90_m", "rms_m"},
                                  "along_track_p90_m"},
                          "map_true_trajectory": {"surface": {...}, "position": {...},
                                                  "along_track_p90_m"},
                          "two_pass_lateral_offset_m"}}}

``mode``: one of the pipeline's EKF modes (``thesis``, ``increment``, ``odometry``,
``slam``), ``both`` (thesis and increment) or ``all`` (thesis, increment, odometry).
For the operator routes (``two-pass``, ``loop``) the events do not depend on the estimate,
so one simulation feeds every mode; ``autonomous`` runs one simulation per mode, driven by
that mode's navigator.

Figures (:mod:`server.sim.metrics`), all in the world frame (the pipeline's frame is the
start pose's):

- trajectory ``ekf`` / ``odometry``: every pose of ``pipeline.trajectory`` /
  ``pipeline.odometry_trajectory`` against the true pose at its time: position RMS and
  max [m], heading RMS [deg].
- trajectory ``northstar``: the NorthStar readings after the best rigid 2-D alignment of
  each projector room's frame to the world (:func:`northstar_figures`): the sensor's own
  error, the same in every mode.
- ``map.surface`` (and, for old scripts, the same three keys directly under ``map``): each
  map point's distance to the true surface its beam hit. Blind along that surface: a map
  stretched along a corridor scores as well as a correct one.
- ``map.position``: each map point's distance to the true point its beam hit (the
  simulator casts every beam from the true pose and keeps the hit), and
  ``map.along_track_p90_m`` its component along the direction of travel
  (:func:`server.sim.metrics.position_error`).
- ``map_true_trajectory``: the same map's scans projected with the true trajectory
  (:func:`true_trajectory_map_figures`), scored as ``map``: what the laser's noise, the
  mount's error left after calibration and the floor's tilt leave with a perfect
  trajectory, the least any estimator's map can score. ``map`` less this is the error
  the estimate of the trajectory adds.
- ``two_pass_lateral_offset_m``: the sideways shift between the same wall seen on the
  first and on the second pass (:func:`server.sim.metrics.two_pass_lateral_offset`);
  null for a route without a second pass.
- ``landmarks``: the walls and corners detected over the wall-base points as the filter
  placed them (:func:`server.core.landmarks.detection.detect`) against the
  world's true walls and the true corners the route passes (:mod:`server.sim.landmark_eval`:
  the scan plane sweeps the corner and the laser's wall-base beams, from the true poses,
  trace both of its walls near it), in the start frame; ``corners_passed`` counts those
  true corners (so missed / passed is the fraction missed), ``corners_untraced`` the
  corners the scan plane sweeps but whose walls the laser does not trace (a T junction
  passed across, a glass gap or a cabinet at the corner), which are not scored.
- ``navigation`` (route ``autonomous`` only): ``stuck_s_max``, ``distance_m``, ``done``,
  ``done_t_s``, ``done_error_m``, ``transitions``, ``states``
  (:func:`navigation_figures`); the run ends 1 s after the navigator says it is done.
- ``smoothed`` (the modes in ``smoothed_modes``, default ``slam``): the smoother's
  (:mod:`server.core.estimation.smoother`) ``trajectory`` (as ``ekf``), ``map`` (the
  map's scans projected with it), ``landmarks`` (as above, the wall-base points re-placed
  with its trajectory: :meth:`Pipeline.landmarks`, what the viewer, REST and exports show
  with the smoother on), ``loop_closure_error_m`` (route ``loop``), ``loop_closures``
  (walls and edges it saw again after a long way), ``edges`` (along-track features:
  edges of surfaces crossing the scan plane, :mod:`server.core.estimation.smoother_edges`)
  and ``edges_seen_again`` (their observations on a later pass).
- ``loop_closure_error_m`` (route ``loop`` only): how far the estimated end of the lap
  (where the route's overlap past the start begins) is from the true end, both relative
  to the start (:func:`server.sim.metrics.loop_closure_error`), after the last lap;
  ``loop_closure_per_lap_m`` the same after each of the ``laps``
  (:func:`loop_closure_figures`).

``elapsed_s`` is the wall time of the whole evaluation, ``sim_duration_s`` the simulated
time of one run and ``realtime_factor`` = sim_duration_s * runs / elapsed_s, where runs is
the number of modes (each mode processes the whole run once).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from drivers.angles import wrap_angle
from drivers.sim.error_profile import draw_profile
from drivers.sim.laser import ANGLES
from drivers.sim.world import World, load_world
from server.core.estimation.estimator import ESTIMATORS
from server.core.estimation.smoother_edges import EdgeSource
from server.core.events import Event
from server.core.landmarks.detection import Landmarks, detect
from server.core.mapping.mapstore import Points
from server.core.mapping.projection import BeamGeometry
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.sim import metrics
from server.sim.calibrate import calibrate_simulated
from server.sim.landmark_eval import (
    band_beams,
    evaluate_landmarks,
    traced_corners,
    true_wall_base,
    visible_corners,
)
from server.sim.simulation import ROUTES, LockstepSimulation, SimulationRun

#: The modes whose run also feeds the smoother by default (the back end is the same for
#: every front end but for the NorthStar alignment; one is enough, and it costs).
SMOOTHED_MODES = ("slam",)
#: ``navigation.stuck_s_max`` counts stays within this radius of one spot [m].
STUCK_RADIUS_M = 0.5
#: Every EKF mode the pipeline has (one estimator each: ``ESTIMATORS``).
PIPELINE_MODES = tuple(ESTIMATORS)
MODE_SETS = {"both": ("thesis", "increment"), "all": PIPELINE_MODES}


class EvaluationError(ValueError):
    """An evaluation was asked for an unknown mode, route or world."""


def expand_modes(mode: str) -> tuple[str, ...]:
    """The pipeline modes ``mode`` stands for (``both``, ``all`` or one mode)."""
    if mode in MODE_SETS:
        return MODE_SETS[mode]
    if mode in PIPELINE_MODES:
        return (mode,)
    raise EvaluationError(f"unknown mode {mode!r}; choose one of {[*PIPELINE_MODES, *MODE_SETS]}")


def _feed(pipeline: Pipeline, events: Sequence[Event]) -> None:
    """A finished run's events through ``pipeline``, then its end; nobody reads the map
    before, so it catches up (:meth:`Pipeline.catch_up`: the same map after the end)."""
    pipeline.catch_up(True)
    for ev in events:
        pipeline.step(ev)
    pipeline.flush()


def _trajectory_figures(run: SimulationRun, traj: np.ndarray) -> dict:
    """Errors of a (N, 4) [t, x, y, theta] start-frame trajectory against the truth."""
    t = traj[:, 0]
    xy = metrics.start_to_world(run.start, traj[:, 1:3])
    theta = wrap_angle(traj[:, 3] + run.start[2])
    return metrics.world_trajectory_error(t, xy, theta, run.pose_at(t) if len(t) else None)


def northstar_figures(run: SimulationRun) -> dict:
    """Errors of the valid NorthStar readings, each room's frame best-fit aligned to the world.

    Every projector room has a frame of its own; the readings of each room are mapped onto
    the world by :func:`server.sim.metrics.align_rigid_2d` against the true poses, and the
    errors of all rooms are pooled.
    """
    ns = run.northstar
    if len(ns) == 0:
        return metrics.world_trajectory_error(ns[:, 0], ns[:, 1:3], ns[:, 3], None)
    truth = run.pose_at(ns[:, 0])
    xy, theta = np.zeros((len(ns), 2)), np.zeros(len(ns))
    for room in np.unique(ns[:, 4]):
        r = ns[:, 4] == room
        xy[r], theta[r] = metrics.align_rigid_2d(ns[r, 1:3], ns[r, 3], truth[r, :2], truth[r, 2])
    return metrics.world_trajectory_error(ns[:, 0], xy, theta, truth)


def map_truth(
    run: SimulationRun, point_t: np.ndarray, beam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The solid (World.raycast code) and the true point (world frame, NaN for none) each
    map point's beam hit.

    A point is matched to its scan by its beam time (scans do not overlap in time: each
    covers 66.6 ms of every 100 ms) and to the beam by its index.
    """
    firsts = np.array([s.beam_times[0] for s in run.scans])
    k = np.clip(np.searchsorted(firsts, point_t + 1e-9, side="right") - 1, 0, len(firsts) - 1)
    b = beam.astype(np.int64)
    solids = np.stack([s.solid for s in run.scans])
    hits = np.stack([s.hit_points for s in run.scans])
    return solids[k, b], hits[k, b].astype(float)


def mode_figures(run: SimulationRun, pipeline: Pipeline) -> dict:
    """The contract's figures of one mode's pipeline after it consumed ``run``; ``map``
    is the map's scans projected with the filter's trajectory (the smoother's has its
    own figures)."""
    map_fig, offset = map_figures(
        run, pipeline.map.project(poses_at=pipeline.trajectory.interpolate)
    )
    out = {
        "trajectory": {
            "ekf": _trajectory_figures(run, pipeline.trajectory.array),
            "odometry": _trajectory_figures(run, pipeline.odometry_trajectory.array),
            "northstar": northstar_figures(run),
        },
        "map": map_fig,
        "map_true_trajectory": true_trajectory_map_figures(run, pipeline),
        "two_pass_lateral_offset_m": offset,
        "landmarks": landmark_figures(
            run, pipeline.params, detect(pipeline.wall_base, pipeline.params.landmarks)
        ),
        **(
            loop_closure_figures(run, pipeline.trajectory.interpolate, pipeline.trajectory.last_t)
            if len(pipeline.trajectory)
            else {}
        ),
        **({"navigation": navigation_figures(run, pipeline)} if run.route == "autonomous" else {}),
    }
    if pipeline.smoother is not None:
        out.update(_smoothed_figures(run, pipeline))
    return out


def navigation_figures(run: SimulationRun, pipeline: Pipeline) -> dict:
    """How the navigator drove, from the true poses up to the moment it said it was done
    (or the run's end): ``stuck_s_max`` the longest stay within STUCK_RADIUS_M of one spot
    [s] (:func:`server.sim.metrics.longest_stay`), ``distance_m`` the path driven [m],
    ``done`` / ``done_t_s`` whether and when [s] it said so, ``done_error_m`` the true
    distance from the start then [m], ``transitions`` the number of state changes and
    ``states`` the seconds spent in each state."""
    nav = pipeline.navigator
    t_end = nav.done_t if nav.done_t is not None else run.duration_s
    keep = run.times <= t_end + 1e-9
    xy = run.poses[keep, :2]
    states: dict[str, float] = {}
    log = list(nav.transitions)
    for a, b in zip(log, [*log[1:], None], strict=True):
        until = b.t if b is not None else run.duration_s
        states[a.target.value] = round(states.get(a.target.value, 0.0) + until - a.t, 2)
    return {
        "stuck_s_max": round(metrics.longest_stay(run.times[keep], xy, STUCK_RADIUS_M), 2),
        "distance_m": round(metrics.path_length(xy), 2),
        "done": nav.done,
        "done_t_s": None if nav.done_t is None else round(nav.done_t, 2),
        "done_error_m": None if nav.done_t is None else round(math.dist(xy[-1], run.start[:2]), 3),
        "transitions": nav.transition_count,
        "states": states,
    }


def map_figures(
    run: SimulationRun, projected: Points, lateral_offset: bool = True
) -> tuple[dict, float | None]:
    """The ``map`` figures of the map ``projected`` with one trajectory (start frame), and
    its ``two_pass_lateral_offset_m`` (None without a second pass or without points, or
    when ``lateral_offset`` is false: not asked for)."""
    if not len(projected):
        nan = {"median_m": math.nan, "p90_m": math.nan, "rms_m": math.nan}
        return {**nan, "surface": nan, "position": nan, "along_track_p90_m": math.nan}, None
    point_t = projected.t
    points = metrics.start_to_world(run.start, projected.xyz.astype(float))
    solid, true_points = map_truth(run, point_t, projected.beam)
    surface = metrics.map_error(run.world, points, solid)
    heading = run.pose_at(point_t)[:, 2]
    figures = {
        **surface,
        "surface": surface,
        **metrics.position_error(points, true_points, heading),
    }
    if not lateral_offset:
        return figures, None
    offset = metrics.two_pass_lateral_offset(run.world, points, solid, point_t, run.second_pass_t)
    return figures, offset


def true_trajectory_map_figures(run: SimulationRun, pipeline: Pipeline) -> dict:
    """``surface``, ``position`` and ``along_track_p90_m`` (as :func:`map_figures`) of the
    pipeline's scans projected with the true trajectory instead of an estimate, with the
    pipeline's own mount and geometry: the true pose (x, y, theta) in the world frame
    taken into the start frame, the pipeline's, as ``(R(-theta_s) (p - p_s), theta -
    theta_s)`` with (p_s, theta_s) the start pose."""

    def true_poses(t: np.ndarray) -> np.ndarray:
        return metrics.poses_to_start(run.start, run.pose_at(t))

    fig, _ = map_figures(run, pipeline.map.project(poses_at=true_poses), lateral_offset=False)
    return {k: fig[k] for k in ("surface", "position", "along_track_p90_m")}


def _smoothed_figures(run: SimulationRun, pipeline: Pipeline) -> dict:
    """The smoother's trajectory, map and (route ``loop``) loop closure, as the filter's."""
    sm = pipeline.smoother
    out: dict = {"smoothed": {"trajectory": _trajectory_figures(run, sm.trajectory())}}
    projected = pipeline.map.project(poses_at=sm.poses_at)
    if len(projected):
        out["smoothed"]["map"] = map_figures(run, projected, lateral_offset=False)[0]
    if sm.n_keyframes:
        out["smoothed"].update(loop_closure_figures(run, sm.poses_at, sm.odometry.last_t))
        out["smoothed"]["landmarks"] = landmark_figures(run, pipeline.params, pipeline.landmarks())
    out["smoothed"]["loop_closures"] = sm.stats.loop_closures
    edges = sm.sources.get("edges")
    if isinstance(edges, EdgeSource):
        out["smoothed"]["edges"] = edges.n_edges
        out["smoothed"]["edges_seen_again"] = edges.revisits
    return out


def passed_corners(run: SimulationRun, params: Params) -> tuple[np.ndarray, int]:
    """The true corners (world frame) the route passes (a boolean mask over
    ``run.world.corners``) and the number the scan plane sweeps but whose walls the laser
    does not trace (:mod:`server.sim.landmark_eval`).

    The true wall-base points use the pipeline's wall-base band, laser window and floor
    clearance, with the beam elevations of the mount the pipeline assumes."""
    world_walls = np.asarray(run.world.walls, dtype=float).reshape(-1, 4)
    corners = np.asarray(run.world.corners, dtype=float).reshape(-1, 2)
    swept = visible_corners(corners, run.poses, params.laser.max_range_m, mask=True)
    if not swept.any() or not run.scans:
        return swept, 0
    geometry = BeamGeometry.of(ANGLES, params.laser.mount.matrix())
    lp = params.landmarks
    band = band_beams(geometry.elevations, geometry.sides, lp.wall_band_deg)
    wall_base = true_wall_base(
        np.stack([s.hit_points[band] for s in run.scans]),
        np.stack([s.true_range_m[band] for s in run.scans]),
        geometry.elevations[band],
        geometry.sides[band],
        lp.wall_band_deg,
        params.laser.max_range_m,
        lp.wall_floor_clearance_m,
    )
    traced = traced_corners(corners, world_walls, wall_base)
    return swept & traced, int((swept & ~traced).sum())


def landmark_figures(run: SimulationRun, params: Params, landmarks: Landmarks) -> dict:
    """Detected landmarks (start frame) against the world's, for a pipeline with
    ``params``."""
    walls = np.asarray(run.world.walls, dtype=float).reshape(-1, 4)
    walls = metrics.world_to_start(run.start, walls.reshape(-1, 2)).reshape(-1, 4)
    passed, untraced = passed_corners(run, params)
    corners = metrics.world_to_start(run.start, np.asarray(run.world.corners, dtype=float))
    found = evaluate_landmarks(landmarks, walls, corners[passed], unscored_corners=corners[~passed])
    return {
        **found,
        "corners_passed": int(passed.sum()),
        "corners_untraced": untraced,
    }


def loop_closure_figures(
    run: SimulationRun, poses_at: Callable[[np.ndarray], np.ndarray], t_last: float
) -> dict:
    """Route ``loop``: ``loop_closure_error_m`` at the end of the last lap and
    ``loop_closure_per_lap_m`` at the end of each (a lap ends where the route's overlap
    past the start begins; a run stopped before it, at ``t_last`` [s]), of the estimated
    poses ``poses_at(t)`` (N, 3, start frame); empty for other routes."""
    if run.route != "loop":
        return {}
    t_end = np.array(run.lap_t or [t_last])
    est, true_end = poses_at(t_end), run.pose_at(t_end)
    per_lap = [
        metrics.loop_closure_error(run.start, e[:2], true)
        for e, true in zip(est, true_end, strict=True)
    ]
    return {"loop_closure_error_m": per_lap[-1], "loop_closure_per_lap_m": per_lap}


def _autonomous_run(
    world: World,
    seed: int,
    params: Params,
    sim_mount: np.ndarray,
    noise_free: bool,
    duration_s: float | None,
    profile: str,
) -> tuple[SimulationRun, Pipeline]:
    pipeline = Pipeline(params)
    pipeline.navigator.start_autonomous(0.0)
    sim = LockstepSimulation(
        world,
        "autonomous",
        seed,
        mount=sim_mount,
        model=params.robot.layout(),
        noise_free=noise_free,
        duration_s=duration_s,
        profile=profile,
    )
    run = sim.run(pipeline.step, finished=lambda: pipeline.navigator.done)
    pipeline.flush()
    return run, pipeline


def evaluate(
    world: str | World,
    route: str,
    seed: int,
    mode: str,
    params: Params | None = None,
    noise_free: bool = False,
    duration_s: float | None = None,
    profile: str = "seed",
    calibrate: bool = False,
    smoothed_modes: Sequence[str] = SMOOTHED_MODES,
    laps: int = 1,
) -> dict:
    """Simulate ``route`` in ``world`` with ``seed`` and return the figures of ``mode``.

    ``params`` are the pipeline's (default ``Params()``); its ``ekf.mode`` is replaced by
    each evaluated mode. ``noise_free`` makes every sensor ideal (all figures ~0).
    ``duration_s`` bounds an autonomous run [s]; ``profile`` is the simulated robot's error
    profile (:mod:`drivers.sim.error_profile`). ``calibrate`` first drives the calibration
    routine on the same simulated robot (:func:`server.sim.calibrate.calibrate_simulated`)
    and runs the route with the pipeline's parameters updated by its result; the robot is
    the same (its laser still sits on the mount ``params`` name, misaligned as its profile
    says). The result is the module's JSON contract, with ``profile``, the robot's drawn
    errors (``robot_errors``) and, when calibrated, ``calibration`` (the estimate) and
    ``calibration_error`` (estimate minus truth) beside it. The modes in
    ``smoothed_modes`` run the smoother beside their filter and add its figures
    (``smoothed``). ``laps``: how many times route ``loop`` goes round (``laps`` in the
    result; the loop closure is scored after each).
    """
    t0 = time.perf_counter()
    modes = expand_modes(mode)
    if route not in ROUTES:
        raise EvaluationError(f"unknown route {route!r}; choose one of {ROUTES}")
    if laps != 1 and route != "loop":
        raise EvaluationError(f"only the loop route has laps, got laps={laps} for {route!r}")
    errors = draw_profile(profile, seed)
    w = world if isinstance(world, World) else load_world(world)
    base = params or Params()
    sim_mount = base.laser.mount.matrix()  # where the simulated laser is (nominally) mounted
    out: dict = {
        "world": w.name,
        "route": route,
        "seed": seed,
        "profile": profile,
        "robot_errors": errors.describe(),
        **({"laps": laps} if route == "loop" else {}),
        "modes": {},
    }
    if calibrate:
        cal = calibrate_simulated(w, seed, profile, base, noise_free)
        base = base.updated(cal.calibration.params_update(base.laser.mount))
        out["calibration"] = cal.calibration.describe()
        out["calibration_error"] = cal.errors()
    shared: SimulationRun | None = None
    duration = 0.0
    for m in modes:
        p = base.updated({"ekf": {"mode": m}, "smoother": {"enabled": m in smoothed_modes}})
        if route == "autonomous":
            run, pipeline = _autonomous_run(w, seed, p, sim_mount, noise_free, duration_s, profile)
        else:
            if shared is None:
                shared = LockstepSimulation(
                    w,
                    route,
                    seed,
                    mount=sim_mount,
                    model=p.robot.layout(),
                    noise_free=noise_free,
                    profile=errors,
                    laps=laps,
                ).run()
            run = shared
            pipeline = Pipeline(p)
            _feed(pipeline, run.events)
        duration = run.duration_s
        out["modes"][m] = mode_figures(run, pipeline)
    elapsed = time.perf_counter() - t0
    out["elapsed_s"] = round(elapsed, 3)
    out["sim_duration_s"] = round(duration, 3)
    out["realtime_factor"] = round(duration * len(modes) / elapsed, 1) if elapsed > 0 else None
    return out


def format_table(result: dict) -> str:
    """A readable table of an :func:`evaluate` result."""
    lines = [
        f"world {result['world']}  route {result['route']}  seed {result['seed']}  "
        f"simulated {result.get('sim_duration_s', float('nan')):.1f} s in "
        f"{result['elapsed_s']:.1f} s ({result['realtime_factor']}x real time)",
        "",
        f"{'mode':<10} {'source':<10} {'rms [m]':>9} {'max [m]':>9} {'rms [deg]':>10}",
    ]
    for m, fig in result["modes"].items():
        rows = [(src, fig["trajectory"][src]) for src in ("ekf", "odometry", "northstar")]
        if "smoothed" in fig:
            rows.append(("smoothed", fig["smoothed"]["trajectory"]))
        for src, e in rows:
            lines.append(
                f"{m:<10} {src:<10} {e['rms_m']:>9.3f} {e['max_m']:>9.3f} {e['rms_deg']:>10.2f}"
            )
    lines += [
        "",
        f"{'mode':<22} {'map median':>11} {'map p90':>9} {'map rms':>9} {'pos p90':>9} "
        f"{'2-pass':>8}",
    ]
    for m, fig in result["modes"].items():
        off = fig["two_pass_lateral_offset_m"]
        rows = [(m, fig["map"], "-" if off is None else f"{off:.3f}")]
        if "map" in fig.get("smoothed", {}):
            rows.append((f"{m} (smoothed)", fig["smoothed"]["map"], ""))
        rows.append((f"{m} (true traj.)", fig["map_true_trajectory"], ""))
        for name, mp, off_s in rows:
            sf, pos = mp["surface"], mp["position"]
            lines.append(
                f"{name:<22} {sf['median_m']:>11.3f} {sf['p90_m']:>9.3f} {sf['rms_m']:>9.3f} "
                f"{pos['p90_m']:>9.3f} {off_s:>8}"
            )
    lines.append("(metres; map = distance to the surface hit, pos = to the point hit;")
    lines.append(" true traj. = the scans projected with the true poses; 2-pass = lateral")
    lines.append(" offset between the passes' walls)")
    lines += ["", f"{'mode':<16} {'corners':>8} {'missed':>7} {'false':>6} {'err max [m]':>12}"]
    for m, fig in result["modes"].items():
        for name, f in ((m, fig), (f"{m} (smoothed)", fig.get("smoothed", {}))):
            lm = f.get("landmarks")
            if lm is not None:
                err = lm["corner_error_max_m"]
                err_s = "-" if err is None else f"{err:.3f}"
                lines.append(
                    f"{name:<16} {lm['corners_passed']:>8} {lm['missed_corners']:>7} "
                    f"{lm['false_corners']:>6} {err_s:>12}"
                )
    lines.append("(corners the route passes, of them missed; detected corners matching none)")
    for m, fig in result["modes"].items():
        for name, f in ((m, fig), (f"{m} (smoothed)", fig.get("smoothed", {}))):
            if "loop_closure_per_lap_m" in f:
                laps = ", ".join(f"{e:.3f}" for e in f["loop_closure_per_lap_m"])
                lines.append(f"{name:<10} loop closure after each lap [m]: {laps}")
    for m, fig in result["modes"].items():
        nav = fig.get("navigation")
        if nav:
            lines.append(
                f"{m:<10} navigation: done {nav['done']} at {nav['done_t_s']} s, "
                f"{nav['distance_m']:.1f} m driven, longest stay {nav['stuck_s_max']:.1f} s"
            )
    return "\n".join(lines)


def json_safe(obj):
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj

"""The evaluate command: its JSON contract, its speed, and ~0 figures with ideal sensors."""

from __future__ import annotations

import json
import time

import pytest

from server.app.cli.evaluate import main_argv as main_evaluate
from server.core.params import Params
from server.sim.evaluate import EvaluationError, evaluate, expand_modes, format_table

FIGURES = {"rms_m", "max_m", "rms_deg"}


@pytest.fixture(scope="module")
def two_pass_all() -> dict:
    c0 = time.process_time()
    result = evaluate("fiee_corridor", "two-pass", 1, "all")
    result["cpu_s"] = time.process_time() - c0
    return result


def test_contract_keys_and_time_budget(two_pass_all: dict) -> None:
    r = two_pass_all
    assert {"world", "route", "seed", "elapsed_s", "realtime_factor", "modes"} <= set(r)
    assert r["profile"] == "seed" and r["robot_errors"]["forward_scale_pct"] == 0.0
    assert (r["world"], r["route"], r["seed"]) == ("fiee_corridor", "two-pass", 1)
    assert set(r["modes"]) == {"thesis", "increment", "odometry", "slam"}
    for fig in r["modes"].values():
        assert set(fig["trajectory"]) == {"ekf", "odometry", "northstar"}
        for src in fig["trajectory"].values():
            assert set(src) == FIGURES
        mp = fig["map"]
        assert set(mp) == {"median_m", "p90_m", "rms_m", "surface", "position", "along_track_p90_m"}
        assert mp["surface"] == {k: mp[k] for k in ("median_m", "p90_m", "rms_m")}
        assert set(mp["position"]) == {"median_m", "p90_m", "rms_m"}
        # a point is at least as far from the true point its beam hit as from that surface
        for k in ("median_m", "p90_m", "rms_m"):
            assert mp["position"][k] >= mp["surface"][k]
        assert 0.0 < mp["along_track_p90_m"] <= mp["position"]["p90_m"]
        assert 0.0 < fig["two_pass_lateral_offset_m"] < 1.0
    # The scans projected with the true poses: the same map whatever the mode estimated,
    # and under profile ``seed`` (the laser exactly on its mount, range noise in the scan
    # plane) nothing along the track; what is left is the laser's range noise.
    true = {m: fig["map_true_trajectory"] for m, fig in r["modes"].items()}
    for t in true.values():
        assert set(t) == {"surface", "position", "along_track_p90_m"}
        assert set(t["position"]) == set(t["surface"]) == {"median_m", "p90_m", "rms_m"}
        assert t["position"]["p90_m"] == pytest.approx(true["slam"]["position"]["p90_m"], abs=1e-4)
        assert t["along_track_p90_m"] < 1e-4
    assert 0.008 < true["slam"]["position"]["p90_m"] < 0.02  # measured 0.0150
    slam = r["modes"]["slam"]
    assert true["slam"]["position"]["p90_m"] < slam["smoothed"]["map"]["position"]["p90_m"]
    assert true["slam"]["position"]["p90_m"] < slam["map"]["position"]["p90_m"]
    # The odometry baseline is the raw odometry, whatever the mode.
    odo = r["modes"]["odometry"]["trajectory"]
    assert odo["ekf"] == odo["odometry"]
    # The NorthStar's aligned heading error is the thesis's s.d. (9.2 deg), not its RMS.
    assert 6.0 < odo["northstar"]["rms_deg"] < 13.0
    assert 0.15 <= r["modes"]["odometry"]["two_pass_lateral_offset_m"] <= 0.40


def test_modes_rank_and_slam_meets_its_targets(two_pass_all: dict) -> None:
    """increment beats thesis, both beat raw odometry (trajectory and map); slam reaches
    centimetre figures (benchmarks/accuracy.py measures every seed)."""
    r = two_pass_all["modes"]
    traj = {mode: r[mode]["trajectory"]["ekf"]["rms_m"] for mode in r}
    maps = {mode: r[mode]["map"]["rms_m"] for mode in r}
    assert traj["increment"] < traj["thesis"] < traj["odometry"]
    assert maps["increment"] < maps["thesis"] < maps["odometry"]
    slam = r["slam"]
    assert slam["map"]["p90_m"] <= 0.05
    assert slam["two_pass_lateral_offset_m"] <= 0.05
    lm = slam["landmarks"]
    assert lm["corner_error_max_m"] is not None and lm["corner_error_max_m"] <= 0.10
    assert lm["false_corners"] == 0 and lm["missed_corners"] == 0
    # both of the corridor's end corners: the scan plane sweeps them, the laser traces both
    # walls of each
    assert lm["corners_passed"] == 2 and lm["corners_untraced"] == 0


def test_the_smoothed_map_is_at_least_30_percent_better_than_the_filtered(
    two_pass_all: dict,
) -> None:
    """The smoother runs beside slam (evaluate's default): every past pose re-estimated
    with every wall seen since."""
    r = two_pass_all["modes"]
    assert [m for m in r if "smoothed" in r[m]] == ["slam"]
    slam = r["slam"]
    sm = slam["smoothed"]
    assert set(sm["trajectory"]) == FIGURES
    assert set(sm["map"]) == set(slam["map"])  # the same figures as the filtered map
    assert sm["map"]["p90_m"] <= 0.7 * slam["map"]["p90_m"]
    assert sm["map"]["position"]["p90_m"] <= 0.7 * slam["map"]["position"]["p90_m"]
    assert sm["trajectory"]["rms_m"] <= slam["trajectory"]["ekf"]["rms_m"]
    assert sm["loop_closures"] >= 1  # the return pass saw the first pass's walls again
    # door frames seen on both passes (measured: 16 edges, 14 observations seen again)
    assert sm["edges"] >= 10 and sm["edges_seen_again"] >= 10
    # the corners detected with the smoothed trajectory are scored as the filter's
    assert set(sm["landmarks"]) == set(slam["landmarks"])
    assert sm["landmarks"]["false_corners"] == 0 and sm["landmarks"]["missed_corners"] == 0
    assert sm["landmarks"]["corner_error_max_m"] <= 0.05  # measured 0.006 (filter 0.012)


def test_noise_free_run_scores_about_zero() -> None:
    r = evaluate("fiee_corridor", "two-pass", 1, "all", noise_free=True)
    for mode in ("increment", "odometry", "slam"):
        fig = r["modes"][mode]
        for src in ("ekf", "odometry", "northstar"):
            assert fig["trajectory"][src]["rms_m"] < 0.01, (mode, src)
            assert fig["trajectory"][src]["rms_deg"] < 0.2, (mode, src)
        assert fig["map"]["p90_m"] < 0.005 and fig["map"]["rms_m"] < 0.005
        assert fig["map"]["position"]["p90_m"] < 0.01
        assert fig["map_true_trajectory"]["position"]["p90_m"] < 0.002
        assert fig["two_pass_lateral_offset_m"] < 0.005
    smoothed = r["modes"]["slam"]["smoothed"]
    assert smoothed["trajectory"]["rms_m"] < 0.01
    assert smoothed["map"]["p90_m"] < 0.005
    # thesis predicts from the commanded motion, which lags the true acceleration, and
    # holds the odometry position only loosely (r_x = r_y = 1 m^2): small, not zero.
    assert r["modes"]["thesis"]["trajectory"]["ekf"]["rms_m"] < 0.2


def test_modes_table_and_cli(capsys) -> None:
    assert expand_modes("both") == ("thesis", "increment")
    assert expand_modes("all") == ("thesis", "increment", "odometry", "slam")
    with pytest.raises(EvaluationError):
        expand_modes("magic")
    with pytest.raises(SystemExit):  # argparse refuses the choice
        main_evaluate(["--mode", "magic"])
    code = main_evaluate(["--world", "atlantis", "--mode", "odometry"])
    assert code == 2 and "no world" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main_evaluate(["--route", "loop", "--laps", "0"])
    assert "laps must be >= 1" in capsys.readouterr().err
    code = main_evaluate(["--route", "two-pass", "--laps", "2", "--mode", "odometry"])
    assert code == 2 and "only the loop route has laps" in capsys.readouterr().err


def test_cli_json_and_table(capsys, two_pass_all: dict) -> None:
    table = format_table(two_pass_all)
    for mode in ("thesis", "increment", "odometry"):
        assert mode in table
    assert "2-pass" in table
    lm = two_pass_all["modes"]["slam"]["smoothed"]["landmarks"]
    row = f"{lm['corners_passed']:>8} {lm['missed_corners']:>7} {lm['false_corners']:>6}"
    assert f"{'slam (smoothed)':<16} {row}" in table  # the smoothed corners have their row
    assert (
        main_evaluate(["--route", "two-pass", "--seed", "2", "--mode", "odometry", "--json"]) == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["seed"] == 2 and list(out["modes"]) == ["odometry"]


def test_slam_closes_the_loop() -> None:
    """loop_200m2: a lap of ~60 m around a block; slam's end of lap is within 0.10 m of
    the truth, relative to the start (benchmarks/accuracy.py measures seeds 1-3)."""
    r = evaluate("loop_200m2", "loop", 1, "slam")["modes"]["slam"]
    assert r["loop_closure_error_m"] <= 0.10
    assert r["landmarks"]["false_corners"] == 0
    assert r["landmarks"]["corner_error_max_m"] <= 0.15
    # the smoother closes the lap tighter and bends the whole map with it
    assert r["smoothed"]["loop_closure_error_m"] <= 0.05
    assert r["smoothed"]["map"]["p90_m"] <= 0.7 * r["map"]["p90_m"]
    assert r["smoothed"]["landmarks"]["false_corners"] == 0
    assert r["smoothed"]["landmarks"]["corner_error_max_m"] <= 0.08  # 0.043 (filter 0.077)


def test_slam_stays_consistent_in_a_world_nobody_tuned_for() -> None:
    """Development world random:1000 (cabinets, pillars, glass, spurs, rotated by a
    non-right angle, no NorthStar room), two-pass: slam's heading stays within a degree.
    Measured 0.47 deg and 0.044 m; before cabinet fronts stopped being fused into the wall
    behind them and floor returns left the wall base, 9.5 deg and 1.71 m."""
    r = evaluate("random:1000", "two-pass", 1, "slam", smoothed_modes=())["modes"]["slam"]
    assert r["trajectory"]["ekf"]["rms_deg"] < 1.0
    assert r["trajectory"]["ekf"]["rms_m"] < 0.15
    assert r["trajectory"]["ekf"]["rms_m"] < 0.5 * r["trajectory"]["odometry"]["rms_m"]


def test_a_calibrated_robot_keeps_its_heading_round_a_random_loop() -> None:
    """Development world random:1002, route loop (four right-angle turns), profile
    realistic, calibrated: the routine's rotation scale is right to hundredths of a percent,
    so the filter's s_turn prior is the calibration's (CALIBRATED_TURN_SCALE_STD, 0.2 %).
    Measured heading RMS 0.55 deg, trajectory RMS 0.26 m, map position p90 0.46 m; with the
    uncalibrated prior (3 %) the filter took the scale from the walls swept in the first
    turn and lost heading at every turn after: 1.20 deg, 0.46 m and 0.91 m."""
    r = evaluate(
        "random:1002", "loop", 1002, "slam", profile="realistic", calibrate=True, smoothed_modes=()
    )
    fig = r["modes"]["slam"]
    assert fig["trajectory"]["ekf"]["rms_deg"] < 0.8
    assert fig["trajectory"]["ekf"]["rms_m"] < 0.35
    assert fig["map"]["position"]["p90_m"] < 0.65


def test_a_northstar_room_measures_the_forward_scale_in_a_world_nobody_tuned_for() -> None:
    """Development world random:1006 (one NorthStar room on the route), two-pass, profile
    realistic (the odometry over-counts distance by 2.2 %): the room's x/y give slam the
    forward scale (``slam.distance_scale_std`` 0.03; 0, the default, leaves them unused).
    Measured along-track p90 0.155 m (filter) and 0.115 m (smoother),
    map position p90 0.160 m; without the NorthStar's distances 0.403, 0.383 and 0.475 m;
    with the true trajectory 0.084 and 0.086 m (the uncalibrated mount)."""
    on = Params().updated({"slam": {"distance_scale_std": 0.03}})
    r = evaluate("random:1006", "two-pass", 1, "slam", params=on, profile="realistic")
    r = r["modes"]["slam"]
    assert r["map"]["along_track_p90_m"] < 0.22
    assert r["map"]["position"]["p90_m"] < 0.25
    assert r["smoothed"]["map"]["along_track_p90_m"] < 0.17
    # Uncalibrated, the laser's mount is 1.3 deg off in yaw and 1.4 deg in pitch: with the
    # true poses the map is still 0.084 m off along the track (measured), the share of
    # the error no trajectory can remove; the rest (0.155 - 0.084) is the filter's.
    true = r["map_true_trajectory"]
    assert 0.05 < true["along_track_p90_m"] < 0.12
    assert true["position"]["p90_m"] < 0.7 * r["map"]["position"]["p90_m"]
    assert true["surface"]["p90_m"] < 0.03  # the walls' planes barely move (0.019)


#: (world, EKF mode, least path [m]): the corridor driven down and back (2 x 19 m), a lap
#: of the loop (~82 m; slam: the done check needs a position estimate that closes the
#: loop), the L with its dead end (9.5 + 6 + 6 + 9 m).
NAVIGATION_RUNS = [
    ("fiee_corridor", "increment", 36.0),
    ("loop_200m2", "slam", 78.0),
    ("dead_end", "increment", 30.0),
]


@pytest.mark.parametrize(("world", "mode", "least_m"), NAVIGATION_RUNS)
def test_autonomous_navigation_covers_the_route_and_never_sticks(world, mode, least_m, capsys):
    """`evaluate --route autonomous --duration 600 --json`: the navigator says it is done
    back near its start, having covered the route, and never stayed within 0.5 m of one
    spot for more than 30 s before that. (The smoother is left out: it is not what drives.)"""
    argv = ["--world", world, "--route", "autonomous", "--duration", "600", "--mode", mode]
    assert main_evaluate([*argv, "--no-smoother", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    fig = r["modes"][mode]
    assert "smoothed" not in fig
    nav = fig["navigation"]
    assert set(nav) >= {"stuck_s_max", "distance_m", "done"}
    assert nav["done"] is True and nav["done_t_s"] < 600.0
    assert r["sim_duration_s"] < 600.0  # the run ends once the navigator is done
    assert nav["stuck_s_max"] <= 30.0
    assert nav["distance_m"] >= least_m
    # it stopped where its position estimate passed closest to the start: the true distance
    # from the start then is within the estimate's own error plus how far the centred path
    # passes beside the start
    assert nav["done_error_m"] <= fig["trajectory"]["ekf"]["max_m"] + 0.5
    assert nav["states"]["cruise"] > 0.8 * nav["done_t_s"]  # it mostly drove, not turned

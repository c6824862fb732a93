"""Two rules of the layout read from the source (beside the import rules of test_layers.py):

- **one angle wrap**: no module of ``server``, ``drivers``, ``web`` or ``benchmarks`` but
  ``drivers/angles.py`` writes out a wrap to (-pi, pi] (``(a + pi) % 2 pi - pi``,
  ``np.mod(.., 2 pi)``, ``atan2(sin a, cos a)``, ``angle(exp(1j a))``, ``remainder(a, 2 pi)``);
- **one filter interface**: the pipeline never asks which EKF mode it runs — it names no
  mode (no string constant equal to a key of ``ESTIMATORS``) and uses no estimator or filter
  class but the interface ``PoseEstimator`` and its factory ``make_estimator`` (so no
  ``isinstance`` on a mode's class).
"""

from __future__ import annotations

import ast
import re
import typing
from pathlib import Path

import pytest

from server.core.estimation.estimator import ESTIMATORS
from server.core.params import FilterParams, Params
from server.core.pipeline import Pipeline
from server.sim.evaluate import MODE_SETS, PIPELINE_MODES

ROOT = Path(__file__).resolve().parents[1]
WRAP_HOME = ROOT / "drivers" / "angles.py"
_TWO_PI = r"(2(\.0)?\s*\*\s*(math\.|np\.)?pi|(math\.|np\.)tau)"
_PI = r"(math\.|np\.)?pi"
#: The ways an angle wrap has been written out (each matched on one source line).
WRAP_IDIOMS = (
    re.compile(r"\+\s*" + _PI + r"\s*\)?\s*%\s*\(?\s*" + _TWO_PI),  # (a + pi) % 2 pi
    re.compile(r"%\s*\(?\s*" + _TWO_PI + r"\s*\)?\s*-\s*" + _PI),  # ... % 2 pi - pi
    re.compile(r"\b(mod|fmod)\(.*\+\s*" + _PI + r"\s*,\s*" + _TWO_PI),  # mod(a + pi, 2 pi)
    re.compile(r"\bremainder\(.*,\s*" + _TWO_PI),
    re.compile(r"\ba(rc)?tan2\(\s*(np\.|math\.)?sin\("),
    re.compile(r"\bangle\(\s*(np\.)?exp\(\s*1j"),
)
#: The estimation modules whose classes the pipeline must not name (but the interface).
ESTIMATION = ("estimator", "ekf", "slam", "pose_filter")
INTERFACE = {"PoseEstimator", "make_estimator"}


def wrap_copies(text: str) -> list[str]:
    """The lines of ``text`` that write out an angle wrap."""
    return [line.strip() for line in text.splitlines() if any(p.search(line) for p in WRAP_IDIOMS)]


def test_one_angle_wrap() -> None:
    found = {
        str(path.relative_to(ROOT)): copies
        for pkg in ("server", "drivers", "web", "benchmarks")
        for path in sorted((ROOT / pkg).rglob("*.py"))
        if path != WRAP_HOME and (copies := wrap_copies(path.read_text()))
    }
    assert found == {}
    assert wrap_copies(WRAP_HOME.read_text())  # the one wrap is still seen where it lives


@pytest.mark.parametrize(
    "line",
    [
        "a = 0.5 * (ref + _median((twice - ref + math.pi) % (2.0 * math.pi) - math.pi))",
        "w = np.mod(a + np.pi, 2 * np.pi) - np.pi",
        "d = np.arctan2(np.sin(th - ref), np.cos(th - ref))",
        "d = math.atan2(math.sin(a), math.cos(a))",
        "d = np.angle(np.exp(1j * a))",
        "d = math.remainder(a, 2 * math.pi)",
        "d = (a + math.pi) % math.tau - math.pi",
    ],
)
def test_the_wrap_check_sees_each_written_out_wrap(line: str) -> None:
    assert wrap_copies(f"x = 1\n{line}\n") == [line]


def test_a_circular_mean_or_a_turn_in_one_direction_is_not_a_wrap() -> None:
    lines = (
        "ref = math.atan2(float(np.sin(twice).sum()), float(np.cos(twice).sum()))\n"
        "phi = math.atan2(np.mean(np.sin(d)), np.mean(np.cos(d)))\n"
        # the rotation a turn in one direction needs, in [0, 2 pi): not a wrap to (-pi, pi]
        "self._turn_needed = (direction * (target - th)) % (2.0 * math.pi)\n"
    )
    assert wrap_copies(lines) == []


def mode_questions(source: str) -> list[str]:
    """Where a module asks which EKF mode runs: a mode's name as a constant, or a name
    imported from the estimation modules other than the interface."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and node.value in ESTIMATORS:
            found.append(f"line {node.lineno}: mode {node.value!r}")
        elif isinstance(node, ast.ImportFrom) and node.module:
            package, _, module = node.module.rpartition(".")
            for a in node.names:
                from_module = package == "server.core.estimation" and module in ESTIMATION
                whole = node.module == "server.core.estimation" and a.name in ESTIMATION
                if (from_module and a.name not in INTERFACE) or whole:
                    found.append(f"line {node.lineno}: imports {a.name}")
    return found


def test_the_pipeline_never_asks_which_mode_it_runs() -> None:
    assert mode_questions((ROOT / "server" / "core" / "pipeline.py").read_text()) == []


def test_the_mode_check_sees_a_mode_string_and_a_mode_class() -> None:
    source = (
        "from server.core.estimation.estimator import PoseEstimator, make_estimator\n"
        "from server.core.estimation.slam import WallSlamEKF\n"
        "from server.core.estimation import ekf\n"
        "def f(p):\n"
        "    if p.params.ekf.mode == 'slam' or isinstance(p.estimator.filter, WallSlamEKF):\n"
        "        pass\n"
    )
    assert mode_questions(source) == [
        "line 2: imports WallSlamEKF",
        "line 3: imports ekf",
        "line 5: mode 'slam'",
    ]


def test_every_mode_the_parameters_allow_is_one_estimator_the_pipeline_runs_and_evaluate_scores():
    modes = typing.get_args(FilterParams.model_fields["mode"].annotation)
    assert set(modes) == set(ESTIMATORS) == set(PIPELINE_MODES) == set(MODE_SETS["all"])
    for mode in modes:
        pipeline = Pipeline(Params().updated({"ekf": {"mode": mode}}))
        assert type(pipeline.estimator) is ESTIMATORS[mode] and ESTIMATORS[mode].mode == mode

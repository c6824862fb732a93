"""TrajectoryLog.interpolate: a scan's few times (Python floats) and many times (np.interp)
give the same poses bit for bit."""

from __future__ import annotations

import math

import numpy as np

from server.core.mapping.trajectory import _FEW_TIMES, TrajectoryLog


def _log(rng: np.random.Generator, n: int = 400) -> TrajectoryLog:
    """Poses with repeated time stamps and headings that cross +-pi."""
    log, t = TrajectoryLog(), 0.0
    for i in range(n):
        t += 0.0 if i % 37 == 0 else float(rng.uniform(0.001, 0.1))
        log.append(
            t, float(rng.normal()), float(rng.normal()), float(rng.uniform(-math.pi, math.pi))
        )
    return log


def test_few_times_match_many_times_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    log = _log(rng)
    t = log.array[:, 0]
    times = np.concatenate([rng.uniform(t[0], t[-1], 4 * _FEW_TIMES), t[::5]])
    many = log.interpolate(times)  # more than _FEW_TIMES: np.interp
    few = np.array([log.interpolate(times[i : i + 1])[0] for i in range(times.size)])
    np.testing.assert_array_equal(few, many)
    # and the values are the log's: an entry's own position at its time (where the time
    # stamp is not repeated: there the last entry of the same time holds)
    at_entries = few[-t[::5].size :]
    unique = np.diff(t, prepend=-1.0)[::5] > 0
    unique &= np.diff(t, append=np.inf)[::5] > 0
    assert unique.sum() > 50
    np.testing.assert_array_equal(at_entries[unique, :2], log.array[::5][unique, 1:3])


def test_few_times_linear_between_entries() -> None:
    log = TrajectoryLog.of(np.array([[0.0, 0.0, 0.0, 3.0], [1.0, 2.0, -4.0, -3.0]]))
    got = log.interpolate(np.array([0.25, 0.5, -1.0, 2.0]))
    # heading along the shorter arc: from 3.0 to -3.0 + 2 pi, wrapped
    mid = 3.0 + 0.5 * (2.0 * math.pi - 6.0)
    np.testing.assert_allclose(got[1], [1.0, -2.0, mid - 2.0 * math.pi if mid > math.pi else mid])
    np.testing.assert_allclose(got[0, :2], [0.5, -1.0])
    np.testing.assert_allclose(got[2], [0.0, 0.0, 3.0])
    np.testing.assert_allclose(got[3, :2], [2.0, -4.0])

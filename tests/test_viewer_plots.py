"""The Plots folder's series: the navigator's state machine as a step plot."""

from __future__ import annotations

import numpy as np

from server.core.navigation import Navigator, NavState
from server.core.params import NavigationParams
from web.controls import NAV_PLOT_TITLE, NAV_STATES
from web.viewer import navigation_steps


def code(state: NavState) -> float:
    return float(NAV_STATES.index(state))


def test_an_idle_navigator_is_one_flat_step() -> None:
    t, y = navigation_steps(Navigator(NavigationParams()))
    assert t.tolist() == [0.0, 0.0]
    assert y.tolist() == [code(NavState.IDLE)] * 2


def test_each_transition_is_a_vertical_step_at_its_time() -> None:
    nav = Navigator(NavigationParams())
    nav.start_manual(1.5)
    nav.on_odometry(4.0)
    nav.stop()  # at the latest event time, 4.0 s
    nav.on_odometry(6.0)
    t, y = navigation_steps(nav)
    assert t.tolist() == [1.5, 1.5, 4.0, 4.0, 6.0]
    idle, manual = code(NavState.IDLE), code(NavState.MANUAL)
    assert y.tolist() == [idle, manual, manual, idle, idle]
    assert np.all(np.diff(t) >= 0)


def test_the_title_names_every_code() -> None:
    for k, state in enumerate(NavState):
        assert f"{k} {state.value}" in NAV_PLOT_TITLE

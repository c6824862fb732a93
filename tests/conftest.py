"""Shared test set-up."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import settings

from server.sim.harness import chromium_browser

# No per-example deadline: speed is the benchmarks' business, and on a loaded 2-core machine
# hypothesis's 200 ms default fails correct code.
settings.register_profile("robotino-slam", deadline=None)
settings.load_profile("robotino-slam")


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """A run that collected no test is a failure, said plainly (not pytest's silent 5)."""
    if exitstatus == pytest.ExitCode.NO_TESTS_COLLECTED:
        session.config.get_terminal_writer().line("no tests were collected: failing the run")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="module")
def context() -> Iterator[Any]:
    """A Playwright browser context in Debian's chromium (the viewer's browser tests)."""
    with chromium_browser() as browser:
        ctx = browser.new_context(viewport={"width": 1100, "height": 720})
        yield ctx
        ctx.close()

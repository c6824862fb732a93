"""``robotino-slam sim-robot --truth-hz``: the true pose as JSON lines after the device line."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


@pytest.mark.timeout(120)
def test_truth_lines_follow_the_device_line_and_a_stop_signal_ends_it(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "server.app.cli.main", "sim-robot", "--truth-hz", "20"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    try:
        assert proc.stdout is not None
        devices = json.loads(proc.stdout.readline())
        assert devices["url"].startswith("http://127.0.0.1:")
        before = time.monotonic()
        truths = [json.loads(proc.stdout.readline())["truth"] for _ in range(10)]
        times = [t for t, *_ in truths]
        assert all(b > a for a, b in itertools.pairwise(times))
        assert before - 1.0 < times[0] < time.monotonic()  # the host's monotonic clock
        for _, x, y, theta in truths:  # at rest at the world's start: the frame's origin
            assert abs(x) < 1e-6 and abs(y) < 1e-6 and abs(theta) < 1e-6
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

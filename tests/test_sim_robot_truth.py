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


@pytest.mark.timeout(120)
def test_a_burst_of_stop_signals_with_the_pipes_end_ends_it(tmp_path: Path) -> None:
    """Started as ``run`` starts it (``--parent-pid``, ``--truth-hz``, a stdin pipe), then
    what a SIGKILL of that parent sends at once: the stdin pipe's end of file, SIGTERM
    again and again (the kernel sends the parent-death signal as each of the parent's
    threads exits) and a stdout nobody reads: it closes and exits with 0. (A signal handler
    that set the event the main thread waited on deadlocked on such a burst.)"""
    cmd = [sys.executable, "-m", "server.app.cli.main", "sim-robot", "--truth-hz", "100"]
    cmd += ["--parent-pid", str(os.getpid())]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    for _ in range(3):
        proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tmp_path, env=env
        )
        try:
            assert proc.stdout is not None and proc.stdin is not None
            json.loads(proc.stdout.readline())
            assert json.loads(proc.stdout.readline())["truth"]  # the truth thread runs
            proc.stdin.close()
            for _ in range(20):
                proc.send_signal(signal.SIGTERM)
            proc.stdout.close()  # the truth thread's next print fails
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

"""Real URG-04LX bytes for the SCIP tests, and a raw pty client for the emulator tests.

The fixtures are read from the copies in ``tests/fixtures/hokuyo``; the originals live in
``<repo root>/../shared/fixtures/hokuyo`` (present in CI and on the team machine).
"""

from __future__ import annotations

import json
import os
import select
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
LOCAL_DIR = REPO_ROOT / "tests" / "fixtures" / "hokuyo"
SHARED_DIR = REPO_ROOT.parent / "shared" / "fixtures" / "hokuyo"

GD_CAPTURES = ("urg04lx_fw3.1.04_gd_0044_0725_01", "urg04lx-ug01_fw3.4.03_gd_0044_0725_01")
SESSION = "urg04lx_fw3.1.04_session.json"


def fixture_path(name: str) -> Path:
    """The local copy of fixture ``name``, else the shared original."""
    local = LOCAL_DIR / name
    return local if local.exists() else SHARED_DIR / name


def gd_capture(stem: str) -> tuple[bytes, dict]:
    """The raw GD reply and its expected decoded values."""
    raw = fixture_path(f"{stem}.bin").read_bytes()
    expected = json.loads(fixture_path(f"{stem}.expected.json").read_text())
    return raw, expected


def session_exchanges() -> list[tuple[bytes, bytes]]:
    """(host line, device reply) pairs of the recorded fw 3.1.04 session."""
    data = json.loads(fixture_path(SESSION).read_text())
    return [(e["host"].encode(), e["device"].encode()) for e in data["exchanges"]]


def session_reply(host: bytes, index: int = 0) -> bytes:
    """The ``index``-th device reply to ``host`` (with LF) in the session."""
    return [dev for h, dev in session_exchanges() if h == host][index]


class PtyClient:
    """A bare host on a pty path: write lines, read whole replies (no driver involved)."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)

    def close(self) -> None:
        os.close(self.fd)

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def read_replies(self, n: int = 1, timeout_s: float = 2.0) -> bytes:
        """Read until ``n`` replies (``LF LF``) arrived; raise TimeoutError otherwise."""
        buf = b""
        deadline = time.monotonic() + timeout_s
        while buf.count(b"\n\n") < n:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{n} replies not complete after {timeout_s} s: {buf[:80]!r}")
            readable, _, _ = select.select([self.fd], [], [], left)
            if readable:
                buf += os.read(self.fd, 65536)
        return buf

    def ask(self, line: bytes, n: int = 1, timeout_s: float = 2.0) -> bytes:
        """Send ``line`` + LF and return the next ``n`` replies."""
        self.send(line + b"\n")
        return self.read_replies(n, timeout_s)

    def __enter__(self) -> PtyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""Real URG-04LX bytes for the SCIP tests, and a raw pty client for the emulator tests.

The fixtures in ``tests/fixtures/hokuyo`` are real bytes from two real devices (an URG-04LX
with firmware 3.1.04 and an URG-04LX-UG01 with firmware 3.4.03): a GD reply of each and one
recorded fw 3.1.04 session. :data:`SHA256` pins them, so a changed capture fails a test.
"""

from __future__ import annotations

import json
import os
import select
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURE_DIR = REPO_ROOT / "tests" / "fixtures" / "hokuyo"

#: sha256 of each capture as taken from the devices.
SHA256 = {
    "urg04lx-ug01_fw3.4.03_gd_0044_0725_01.bin": (
        "9a5208a3a6a2b7a51af251c6e4aae020b4f4e7599fcffcdc1411993d3726c689"
    ),
    "urg04lx-ug01_fw3.4.03_gd_0044_0725_01.expected.json": (
        "7fd9bc5a19c9113cb9df05055d387a443e532171b159a90081e73b2c3663b3aa"
    ),
    "urg04lx_fw3.1.04_gd_0044_0725_01.bin": (
        "3dba42eca218be3dc4b1c169c58f90be38246c9d49e041701b7e963283cb09c2"
    ),
    "urg04lx_fw3.1.04_gd_0044_0725_01.expected.json": (
        "0db06c23fef83aba6bad14fc6bad480e21b285f83a89b60c21149b70aabb3f85"
    ),
    "urg04lx_fw3.1.04_session.json": (
        "1c072c1ccfe9c274ba69c5c8c3506996fc76d9f5d18df69bb8c56e1e9fb657ec"
    ),
}

GD_CAPTURES = ("urg04lx_fw3.1.04_gd_0044_0725_01", "urg04lx-ug01_fw3.4.03_gd_0044_0725_01")
SESSION = "urg04lx_fw3.1.04_session.json"


def fixture_path(name: str) -> Path:
    """The path of fixture ``name``."""
    return FIXTURE_DIR / name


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

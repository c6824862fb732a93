"""Helpers that run real servers for tests: uvicorn on a free loopback port; a download
client that stops reading; the flags for Debian's chromium under Playwright."""

from __future__ import annotations

import http.client
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import requests
import uvicorn
from fastapi import FastAPI


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serve(app: FastAPI) -> Iterator[str]:
    """Serve ``app`` with uvicorn in a thread; yields its base URL."""
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="off")
    )
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            requests.get(url + "/openapi.json", timeout=0.5)
            break
        except (requests.ConnectionError, requests.Timeout):  # not up yet, or a busy machine
            time.sleep(0.05)
    try:
        yield url
    finally:
        server.should_exit = True
        th.join(timeout=5)


#: Debian's chromium, which the browser tests and benchmarks drive through Playwright.
CHROMIUM = Path("/usr/bin/chromium")

#: Headless chromium as root, offline, software rendering (the browser test and benchmark).
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


class StalledDownload:
    """A GET whose client reads ``first`` bytes of the body and then stops reading, with a
    tiny receive buffer: the server's send stalls mid-stream while the connection stays
    open (a deliberately slow client). :meth:`finish` reads the rest."""

    def __init__(self, base_url: str, path: str, first: int = 65536, timeout_s: float = 30) -> None:
        host, port = base_url.removeprefix("http://").split(":")
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.settimeout(timeout_s)
        sock.connect((host, int(port)))
        self.conn = http.client.HTTPConnection(host, int(port), timeout=timeout_s)
        self.conn.sock = sock
        self.conn.request("GET", path)
        self.response = self.conn.getresponse()
        self.status = self.response.status
        self.head = self.response.read(first)

    def finish(self) -> bytes:
        """The whole body (what was read first and the rest)."""
        return self.head + self.response.read()

    def close(self) -> None:
        """Drop the connection without reading on."""
        self.conn.close()


@contextmanager
def chromium_browser() -> Iterator[Any]:
    """Debian's chromium, headless with :data:`CHROMIUM_ARGS`, under Playwright (a test
    dependency: imported only when a browser is asked for)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield browser
        finally:
            browser.close()

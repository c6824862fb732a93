"""Large reads (map and trajectory downloads) limited per client address.

A download holds a slot from the moment its route runs until its last byte is sent (or
the client goes away): at most :attr:`DownloadLimiter.per_client` slots per client
address and :attr:`DownloadLimiter.total` in the whole server. A request beyond either
gets 429 with ``Retry-After`` [s] and the API's error shape ``{"error", "fields"}``; it
loses nothing (a download changes nothing). Together with the snapshots the routes take
(the session's lock is held only to copy what a download needs, never while it is
serialized or sent) this keeps a crowd of downloaders from starving the session thread
of CPU: the drive, the keep-alive and Stop stay on time.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

from fastapi import Request
from fastapi.responses import JSONResponse

from server.app.api.models import error_response

#: Default slots: per client address, and in the whole server.
PER_CLIENT = 1
TOTAL = 3
#: What a refused client is told to wait [s].
RETRY_AFTER_S = 1


class DownloadSlot:
    """One granted download; :meth:`release` it once (further calls do nothing)."""

    def __init__(self, limiter: DownloadLimiter, client: str) -> None:
        self._limiter = limiter
        self._client = client
        self._released = False

    def release(self) -> None:
        """Give the slot back (idempotent)."""
        if not self._released:
            self._released = True
            self._limiter._release(self._client)

    def stream(self, pieces: Iterator[bytes]) -> Iterator[bytes]:
        """``pieces``, releasing the slot when they end or the iteration is abandoned."""
        try:
            yield from pieces
        finally:
            self.release()


class DownloadLimiter:
    """Counts the downloads in flight by client address (thread-safe)."""

    def __init__(
        self, per_client: int = PER_CLIENT, total: int = TOTAL, retry_after_s: int = RETRY_AFTER_S
    ) -> None:
        if per_client < 1 or total < per_client:
            raise ValueError(f"need 1 <= per_client <= total, got {per_client}, {total}")
        self.per_client = per_client
        self.total = total
        self.retry_after_s = retry_after_s
        self.refused = 0
        self._active: dict[str, int] = {}
        self._lock = threading.Lock()

    def acquire(self, client: str) -> DownloadSlot | str:
        """A slot for ``client``, or the reason there is none."""
        with self._lock:
            mine = self._active.get(client, 0)
            if mine >= self.per_client:
                self.refused += 1
                return f"at most {self.per_client} downloads at a time per client"
            if sum(self._active.values()) >= self.total:
                self.refused += 1
                return f"the server is serving {self.total} downloads; try again"
            self._active[client] = mine + 1
        return DownloadSlot(self, client)

    @property
    def active(self) -> int:
        """Downloads in flight now."""
        with self._lock:
            return sum(self._active.values())

    def _release(self, client: str) -> None:
        with self._lock:
            left = self._active.get(client, 0) - 1
            if left > 0:
                self._active[client] = left
            else:
                self._active.pop(client, None)


def download_slot(request: Request) -> DownloadSlot | JSONResponse:
    """A slot for this request's client from the app's limiter (``app.state.downloads``),
    or the 429 answer to return."""
    limiter: DownloadLimiter = request.app.state.downloads
    client = request.client.host if request.client else "unknown"
    slot = limiter.acquire(client)
    if isinstance(slot, str):
        return error_response(
            429, f"too many downloads: {slot}", headers={"Retry-After": str(limiter.retry_after_s)}
        )
    return slot

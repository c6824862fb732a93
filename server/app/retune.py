"""Whole-history re-tuning: the session's events run again through a fresh pipeline.

When a parameter the estimate depends on changes (:data:`server.core.params.
ESTIMATION_SECTIONS`), the :class:`Retuner` builds a new :class:`Pipeline` with the
session's first parameters and the new estimation sections on top, and feeds it the
session's whole history (:class:`server.core.event_log.EventLog`) in a thread of its own,
*outside* the session's lock: the live pipeline goes on mapping and steering meanwhile.
Every recorded parameter change is replayed with the new sections merged on top
(:func:`server.io.replay.retuned`, the rule of ``robotino-slam replay --params``), so the
re-tuned pipeline is bit for bit the one a replay of a recording of the session with the
same parameters gives.

It first runs the history as it stood, then the events that arrived meanwhile, until at
most :data:`SWAP_TAIL` events are left; the session then feeds those last few under its
lock and swaps the pipeline in (:meth:`server.app.session.Session._swap_pipeline`, which
keeps the live navigator), so no event is lost and the swap is short. Until then the map
is left behind the smoother (:meth:`Pipeline.catch_up`: nobody sees it before the swap,
and it is brought to the smoother's poses just before; after :meth:`Pipeline.flush` the
map is the one a replay gives, whatever the path). A newer change cancels a re-run still
going (it is checked every :data:`CHECK_EVERY` events and once more under the lock before
the swap).

States (``GET /api/status`` ``retune``): ``idle`` (none yet), ``running`` (``progress`` =
events re-run / events in the history, 0..1, never going back), ``done``, ``cancelled``
(by a rewind or the session's end; a re-run replaced by a newer one only counts in
``cancelled``), ``failed`` (``error`` says why).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from server.core.event_log import EventLog
from server.core.params import Params
from server.core.pipeline import Pipeline
from server.io.replay import retuned

#: The background run stops chasing the live history this many events from its end.
SWAP_TAIL = 64
#: A running re-run looks for its cancellation every this many events.
CHECK_EVERY = 256

#: ``swap(job, pipeline, fed)``: feed the history from ``fed`` on and swap the pipeline
#: in, under the session's lock, unless ``job`` was cancelled; True if it was swapped.
Swap = Callable[["RetuneJob", Pipeline, int], bool]


class RetuneState(StrEnum):
    """What a re-tune is doing (see the module docstring)."""

    IDLE = "idle"
    RUNNING = "running"
    DONE = "done"
    CANCELLED = "cancelled"
    FAILED = "failed"


@dataclass
class RetuneJob:
    """One re-run: the history it reads, the parameters it starts from and the override."""

    history: EventLog
    base: Params
    override: dict[str, Any]
    chunk_size: int
    cancelled: threading.Event = field(default_factory=threading.Event)
    state: RetuneState = RetuneState.RUNNING
    fed: int = 0
    started: float = field(default_factory=time.monotonic)
    ended: float | None = None
    error: str = ""
    swap_ms: float = 0.0
    progress: float = 0.0

    @property
    def params(self) -> Params:
        """The parameters the re-run starts with."""
        return self.base.updated(self.override)

    def run(self, swap: Swap) -> None:
        """Re-run the history, then hand the pipeline to ``swap`` (see the module
        docstring); the final state is done, cancelled or failed."""
        try:
            pipeline = Pipeline(self.params, chunk_size=self.chunk_size)
            pipeline.catch_up(True)
            step = pipeline.step
            while (n := len(self.history)) - self.fed > SWAP_TAIL:
                for event in retuned(self.history.events(self.fed, n), self.override):
                    if self.fed % CHECK_EVERY == 0 and self.cancelled.is_set():
                        self._end(RetuneState.CANCELLED)
                        return
                    step(event)
                    self.fed += 1
            pipeline.catch_up(False)
            t0 = time.perf_counter()
            swapped = swap(self, pipeline, self.fed)
            self.swap_ms = (time.perf_counter() - t0) * 1e3
            self._end(RetuneState.DONE if swapped else RetuneState.CANCELLED)
        except Exception as exc:  # reported in the status, the live pipeline goes on
            self.error = f"{type(exc).__name__}: {exc}"
            self._end(RetuneState.FAILED)

    def _end(self, state: RetuneState) -> None:
        self.ended = time.monotonic()
        self.state = state

    def status(self) -> dict[str, Any]:
        """``state``, ``progress`` (0..1), ``events`` re-run, ``seconds`` it has taken,
        ``swap_ms`` the swap took (the session's lock held: the tail fed, the pipeline
        swapped), ``error`` (None unless it failed)."""
        n = len(self.history)
        if self.state is RetuneState.DONE or n == 0:
            self.progress = 1.0
        else:  # never back, though the history grows while it runs
            self.progress = max(self.progress, min(self.fed / n, 1.0))
        return {
            "state": self.state.value,
            "progress": self.progress,
            "events": self.fed,
            "seconds": round((self.ended or time.monotonic()) - self.started, 3),
            "swap_ms": round(self.swap_ms, 2),
            "error": self.error or None,
        }


class Retuner:
    """The session's re-tunes, one at a time: :meth:`start` cancels the one running."""

    def __init__(self, swap: Swap) -> None:
        self._swap = swap
        self._job: RetuneJob | None = None
        self.runs = 0
        self.cancelled = 0

    def start(
        self, history: EventLog, base: Params, override: dict[str, Any], chunk_size: int
    ) -> RetuneJob:
        """Cancel the re-run going, if any, and start one of ``history`` from ``base`` with
        ``override`` on top (call it under the session's lock: a cancelled run then cannot
        swap after it)."""
        self.cancel()
        job = RetuneJob(history, base, override, chunk_size)
        self._job = job
        self.runs += 1
        threading.Thread(target=job.run, args=(self._swap,), name="retune", daemon=True).start()
        return job

    def cancel(self) -> None:
        """Cancel the re-run going, if any (it ends within :data:`CHECK_EVERY` events)."""
        job = self._job
        if job is not None and job.state is RetuneState.RUNNING and not job.cancelled.is_set():
            job.cancelled.set()
            self.cancelled += 1

    def status(self) -> dict[str, Any]:
        """The ``retune`` part of ``GET /api/status``: the last re-run's
        :meth:`RetuneJob.status` (``idle`` before the first), ``runs`` started and runs
        ``cancelled``."""
        job = self._job
        doc = (
            job.status()
            if job is not None
            else {
                "state": "idle",
                "progress": 0.0,
                "events": 0,
                "seconds": 0.0,
                "swap_ms": 0.0,
                "error": None,
            }
        )
        return {**doc, "runs": self.runs, "cancelled": self.cancelled}

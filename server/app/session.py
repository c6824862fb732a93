"""The live session: one pipeline run against one source, shared by every front end.

Threads: the source's own threads produce events and call :meth:`Session._emit`, which
only enqueues them. One session thread takes events and operator commands from that queue
in arrival order, steps the pipeline, sends the pipeline's drive commands to the source and
feeds each *changed* command back into the pipeline (and the recorder) as a
:class:`DriveCommand` event, so a replay sees exactly what the live run saw. Front ends
(REST routes, the viewer) call the public methods from their own threads: reads take a
short lock, operator commands are executed by the session thread and waited for.

Every event stepped is also kept in the session's :attr:`Session.history`; a change of a
parameter the estimate depends on re-runs that history through a fresh pipeline in a
thread of its own and swaps it in (:mod:`server.app.retune`).

The robot's keep-alive runs in the driver's own thread: a slow browser, export or burst of
REST calls can delay the session thread, never the keep-alive or the laser reader.

States users see (:class:`SessionState`): connecting, ready, running (autonomous or
manual), stopped, estop, fault (naming the device and the cause).
"""

from __future__ import annotations

import contextlib
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from contextlib import contextmanager
from enum import StrEnum
from typing import Any, Literal

from server.app.retune import RetuneJob, Retuner
from server.app.sources import Source
from server.core.estimation.smoother_edges import EdgeSource
from server.core.event_log import EventLog
from server.core.events import DriveCommand, Event, ParamChange
from server.core.landmarks.detection import Landmarks, detect
from server.core.mapping.trajectory import TrajectoryLog
from server.core.navigation import MOVING, NavState
from server.core.params import Params, estimation_changed, estimation_override
from server.core.pipeline import Pipeline
from server.io.replay import retuned

#: With no event for this long [s], the session thread still ticks the navigator.
TICK_S = 0.1
#: An operator command waits this long [s] for the session thread before failing.
CALL_TIMEOUT_S = 5.0
#: :meth:`Session.close` waits this long [s] for the session thread to end.
CLOSE_TIMEOUT_S = 0.5

Recorder = Callable[[Event], None]


class SessionState(StrEnum):
    """What the operator sees."""

    CONNECTING = "connecting"
    READY = "ready"
    RUNNING = "running"
    STOPPED = "stopped"
    ESTOP = "e-stop"
    FAULT = "fault"


class SessionError(RuntimeError):
    """An operator command that cannot be carried out now (the message says why)."""


class Session:
    """See the module docstring. ``start()`` it, ``close()`` it."""

    def __init__(
        self,
        source: Source,
        params: Params | None = None,
        recorder: Recorder | None = None,
        chunk_size: int = 50_000,
    ) -> None:
        self.source = source
        self.pipeline = Pipeline(params, chunk_size=chunk_size)
        self._chunk_size = chunk_size
        self._recorders: list[Recorder] = [recorder] if recorder else []
        self._queue: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._lock = threading.RLock()
        self._detecting = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._sent: tuple[float, float, float] | None = None
        self._started_once = False
        self._device_fault = ""
        self._source_closed = False
        self._halting = threading.Event()  # set by stop_run until the session thread stops
        self.mode: Literal["autonomous", "manual"] | None = None
        self.rates = EventRates()
        #: every event the pipeline consumed since it was created, and its first parameters
        self.history = EventLog()
        self._history_params = self.pipeline.params
        self._retuner = Retuner(self._swap_pipeline)

    # -- life cycle ----------------------------------------------------------------------
    def clock(self) -> float:
        """Seconds since the session was created (the time base of live events)."""
        return time.monotonic() - self._t0

    def start(self) -> Session:
        """Start the source and the session thread."""
        self._thread = threading.Thread(target=self._run, name="session", daemon=True)
        self._thread.start()
        self.source.start(self._emit, self.clock)
        return self

    def close(self) -> None:
        """Stop the session thread, which sends zero velocity as it ends; then close the
        source (for the live robot: its keep-alive sends a last zero and exits).

        A session thread that does not end within :data:`CLOSE_TIMEOUT_S` (stuck in a
        recorder, say) does not hold the shutdown: zero is sent from here, the source is
        closed, and whatever the thread sends when it goes on (the command of the event it
        was stuck in, its own final zero) is dropped (:meth:`_send`). Idempotent.
        """
        self._stop.set()
        self._retuner.cancel()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout=CLOSE_TIMEOUT_S)
            if th.is_alive():
                with contextlib.suppress(RuntimeError):  # closed already: it sent zero
                    self.source.send_command(DriveCommand(self.clock(), 0.0, 0.0, 0.0))
        self._source_closed = True
        self.source.close()

    def add_recorder(self, recorder: Recorder) -> None:
        """Also hand every event to ``recorder`` (called in the session thread)."""
        with self._lock:
            self._recorders.append(recorder)

    def remove_recorder(self, recorder: Recorder) -> None:
        """Stop handing events to ``recorder``."""
        with self._lock:
            if recorder in self._recorders:
                self._recorders.remove(recorder)

    # -- operator commands (any thread) --------------------------------------------------
    def start_run(self, mode: Literal["autonomous", "manual"]) -> None:
        """Start driving autonomously or hand the robot to the operator."""
        self._call(lambda: self._do_start(mode))

    def stop_run(self) -> None:
        """Stop driving: zero goes to the robot at once from the calling thread, and every
        command the session thread sends is zero until it has stopped the navigator (so a
        busy session thread delays the answer, never the robot's stop)."""
        self._halting.set()
        if not self._source_closed:
            with contextlib.suppress(RuntimeError):  # closed meanwhile: its close sent zero
                self.source.send_command(DriveCommand(self.clock(), 0.0, 0.0, 0.0))
        self._call(self._do_stop)

    def reset_estop(self) -> None:
        """Clear an e-stop once the bumper is released."""
        self._call(self._do_reset_estop)

    def drive(self, vx: float, vy: float, omega: float) -> tuple[float, float, float]:
        """A manual velocity [m/s, m/s, rad/s], clamped; held for the dead-man timeout.

        Raises SessionError for a value that is not a finite number (the viewer calls this
        without the REST models' validation; NaN would survive the clamp).
        """
        v = (vx, vy, omega)
        if not all(isinstance(x, int | float) and math.isfinite(x) for x in v):
            raise SessionError(f"velocities must be finite numbers, got {v}")
        return self._call(lambda: self._do_drive(float(vx), float(vy), float(omega)))

    def update_params(self, changes: dict[str, Any]) -> Params:
        """Validate a partial parameter update, then apply it as a ParamChange event; when it
        changes a section the estimate depends on (:data:`server.core.params.
        ESTIMATION_SECTIONS`) the whole history is re-run with it in the background
        (:mod:`server.app.retune`), and a re-run still going is cancelled.

        Raises pydantic's ValidationError (and applies nothing) for an invalid value.
        """
        self.pipeline.params.updated(changes)  # validate here, in the caller's thread
        return self._call(lambda: self._do_params(changes))

    def reset_pipeline(self) -> None:
        """A new, empty pipeline with the parameters in force (a replay rewound by the
        viewer's timeline starts over), and a new, empty history (a re-tune going is
        cancelled); run after every event already queued."""
        self._call(self._do_reset)

    # -- reads (any thread) --------------------------------------------------------------
    @contextmanager
    def reading(self) -> Iterator[Pipeline]:
        """Hold the pipeline still while reading it (keep the block short)."""
        with self._lock:
            yield self.pipeline

    def landmarks(self, wait: bool = True) -> Landmarks | None:
        """The landmarks (:meth:`Pipeline.landmarks`), detected on a snapshot *outside* the
        lock, one detection at a time. ``wait=False``: when another thread is detecting,
        return the last detection at once (None before the first)."""
        with self._lock:
            found = self.pipeline.fresh_landmarks()
            if found is not None:
                return found
            last = self.pipeline.last_landmarks
        if not self._detecting.acquire(blocking=wait):
            return last
        try:
            with self._lock:  # another thread may have detected meanwhile
                pipeline = self.pipeline  # a re-tune may swap in another one meanwhile
                found = pipeline.fresh_landmarks()
                if found is not None:
                    return found
                key, sequences = pipeline.landmark_input()
            found = detect(sequences, key.params)
            with self._lock:
                pipeline.keep_landmarks(key, found)
            return found
        finally:
            self._detecting.release()

    @property
    def backlog(self) -> int:
        """Events and commands queued for the session thread (0: it has caught up)."""
        return self._queue.qsize()

    @property
    def params(self) -> Params:
        """The parameters in force."""
        return self.pipeline.params

    @property
    def trajectory(self) -> TrajectoryLog:
        """The estimated trajectory of the pipeline in force (a re-tune or a rewind swaps
        in another pipeline: a recorder's ``/pose`` follows it through this)."""
        return self.pipeline.trajectory

    @property
    def state(self) -> SessionState:
        """The state users see."""
        nav = self.pipeline.navigator.state
        if not self.source.connected:
            return SessionState.CONNECTING
        if self._device_fault or nav is NavState.FAULT:
            return SessionState.FAULT
        if nav is NavState.ESTOP:
            return SessionState.ESTOP
        if nav in MOVING:
            return SessionState.RUNNING
        return SessionState.STOPPED if self._started_once else SessionState.READY

    @property
    def fault(self) -> str:
        """Why the session is in ``fault`` ("" otherwise)."""
        return self._device_fault or self.pipeline.navigator.fault_reason

    def status(self) -> dict[str, Any]:
        """The ``GET /api/status`` document (landmark counts from the last detection when
        one is running in another thread)."""
        landmarks = self.landmarks(wait=False)
        with self._lock:
            p = self.pipeline
            pose = p.pose
            odo = p.odometry_trajectory
            ns = p.northstar_trajectory
            nav = p.navigator.state
            status = {
                "state": self.state.value,
                "mode": self.mode if nav is not NavState.IDLE else None,
                "navigator": nav.value,
                "navigation": p.navigator.summary(),
                "fault": self.fault or None,
                "source": self.source.name,
                "time_s": p.now if math.isfinite(p.now) else 0.0,
                "pose": _pose(pose),
                "odometry_pose": _pose(odo.array[-1, 1:]) if len(odo) else None,
                "northstar_pose": _pose(ns.array[-1, 1:]) if len(ns) else None,
                "counts": {
                    "scans": p.counts.scans,
                    "scans_static": p.counts.scans_static,
                    "points": len(p.map),
                    "walls": len(landmarks.walls) if landmarks else 0,
                    "corners": len(landmarks.corners) if landmarks else 0,
                    "headings_accepted": p.estimator.heading_stats.accepted,
                    "headings_rejected": p.estimator.heading_stats.rejected,
                },
                "ir_m": list(p.last_ir.distances_m) if p.last_ir else None,
                "bumper": p.last_bumper.pressed if p.last_bumper else None,
                "battery_v": self.source.battery_voltage,
                "command": list(self._sent) if self._sent else [0.0, 0.0, 0.0],
                "rates_hz": self.rates.snapshot(self.clock()),
                "retune": self._retuner.status(),
                "smoother": _smoother_status(p),
            }
        devices = self.source.devices()
        status["devices"] = {
            name: {"ok": d.ok, "detail": d.detail, "critical": d.critical, "dropped": d.dropped}
            for name, d in devices.items()
        }
        status["degraded"] = sorted(n for n, d in devices.items() if not d.ok and not d.critical)
        return status

    # -- the session thread ---------------------------------------------------------------
    def _emit(self, event: Event) -> None:
        self._queue.put(("event", event))

    def _call(self, fn: Callable[[], Any]) -> Any:
        if self._thread is None or not self._thread.is_alive():
            raise SessionError("the session is not running")
        fut: Future[Any] = Future()
        self._queue.put(("call", (fn, fut)))
        try:
            return fut.result(timeout=CALL_TIMEOUT_S)
        except FutureTimeout:
            raise SessionError(
                f"the session did not answer within {CALL_TIMEOUT_S} s; try again"
            ) from None

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    kind, item = self._queue.get(timeout=TICK_S)
                except queue.Empty:
                    self._tick()
                    continue
                if kind == "event":
                    self._consume(item)
                else:
                    fn, fut = item
                    try:
                        fut.set_result(fn())
                    except Exception as exc:  # handed to the caller's thread
                        fut.set_exception(exc)
                self._check_devices()
        finally:
            self._send((0.0, 0.0, 0.0))

    def _consume(self, event: Event) -> None:
        self.rates.count(type(event).__name__, self.clock())
        command = self._feed(event)
        if command is not None:
            self._send((command.vx, command.vy, command.omega), command.t)

    def _feed(self, event: Event) -> DriveCommand | None:
        with self._lock:
            command = self.pipeline.step(event)
            self.history.append(event)
            for rec in self._recorders:
                rec(event)
        return command

    def _tick(self) -> None:
        t = self.clock()
        with self._lock:
            command = self.pipeline.command_at(t)
        self._send((command.vx, command.vy, command.omega), t)
        self._check_devices()

    def _send(self, v: tuple[float, float, float], t: float | None = None) -> None:
        """Send ``v`` (vx, vy [m/s], omega [rad/s]) to the robot and record it. Once
        :meth:`close` has closed the source (a session thread that was stuck past
        :data:`CLOSE_TIMEOUT_S` going on), nothing is sent: close sent zero itself."""
        if self._halting.is_set():  # a stop is on its way (see stop_run)
            v = (0.0, 0.0, 0.0)
        if self._source_closed:
            return
        command = DriveCommand(self.clock() if t is None else t, *v)
        try:
            self.source.send_command(command)
        except RuntimeError:
            if not self._source_closed:
                raise
            return  # closed between the check and the send
        if v != self._sent:
            self._sent = v
            self._feed(command)

    def _check_devices(self) -> None:
        """A critical device lost (the robot): stop, zero velocity, state ``fault`` naming
        it. When it is back the fault clears to ``stopped``: the robot moves again only when
        the operator starts a run. A non-critical device lost is only flagged
        (``degraded`` in the status)."""
        if not self.source.connected:
            return
        bad = [
            f"{n}: {d.detail}" for n, d in self.source.devices().items() if not d.ok and d.critical
        ]
        fault = "; ".join(bad)
        if fault and not self._device_fault:
            with self._lock:
                self.pipeline.navigator.stop()  # resume only when the operator says so
            self._send((0.0, 0.0, 0.0))
        self._device_fault = fault

    # -- operator commands, executed in the session thread ---------------------------------
    def _do_start(self, mode: Literal["autonomous", "manual"]) -> None:
        if self._device_fault:
            raise SessionError(f"cannot start: {self._device_fault}")
        nav = self.pipeline.navigator
        if nav.state is NavState.ESTOP:
            raise SessionError("cannot start: e-stop is active; release the bumper and reset it")
        t = self.clock()
        with self._lock:
            if mode == "autonomous":
                nav.start_autonomous(t)
            else:
                nav.start_manual(t)
        self.mode = mode
        self._started_once = True

    def _do_stop(self) -> None:
        with self._lock:
            self.pipeline.navigator.stop()
        self._halting.clear()
        self._send((0.0, 0.0, 0.0))

    def _do_reset_estop(self) -> None:
        nav = self.pipeline.navigator
        if nav.state is not NavState.ESTOP:
            raise SessionError("no e-stop to reset")
        with self._lock:
            if not nav.reset_estop():
                raise SessionError("the bumper is still pressed: free the robot first")

    def _do_drive(self, vx: float, vy: float, omega: float) -> tuple[float, float, float]:
        nav = self.pipeline.navigator
        t = self.clock()
        with self._lock:
            if not nav.drive(t, vx, vy, omega):
                raise SessionError(
                    f"driving needs manual mode (the session is {self.state.value}); "
                    "POST /api/session/start with {'mode': 'manual'} first"
                )
            command = self.pipeline.command_at(t)
        v = (command.vx, command.vy, command.omega)
        self._send(v, t)
        return v

    def _do_reset(self) -> None:
        with self._lock:
            self._retuner.cancel()
            self.pipeline = Pipeline(self.pipeline.params, chunk_size=self._chunk_size)
            self.history = EventLog()
            self._history_params = self.pipeline.params

    def _do_params(self, changes: dict[str, Any]) -> Params:
        old = self.pipeline.params
        self._consume(ParamChange(self.clock(), changes))
        new = self.pipeline.params
        if estimation_changed(old, new):
            with self._lock:  # a cancelled re-run cannot swap after this
                self._retuner.start(
                    self.history, self._history_params, estimation_override(new), self._chunk_size
                )
        return new

    # -- re-tuning (the re-tune thread) ----------------------------------------------------
    def _swap_pipeline(self, job: RetuneJob, pipeline: Pipeline, fed: int) -> bool:
        """Feed ``pipeline`` the history's events from ``fed`` on and make it the session's
        pipeline, keeping the live navigator (its state follows operator commands, which
        are not events); under the lock, so that no event slips between. False (nothing
        changed) when ``job`` was cancelled or the history was reset meanwhile."""
        with self._lock:
            if job.cancelled.is_set() or job.history is not self.history:
                return False
            for event in retuned(self.history.events(fed), job.override):
                pipeline.step(event)
            job.fed = len(self.history)
            pipeline.navigator = self.pipeline.navigator
            self.pipeline = pipeline
            return True


def _smoother_status(p: Pipeline) -> dict[str, Any] | None:
    """The ``/api/status`` ``smoother`` block: None while it is off; else its keyframes,
    updates, loop closures, the along-track edges and how often one was seen again, the
    updates gtsam refused (their source factors dropped) and iSAM2's factorization (QR
    once Cholesky refused a rebuild)."""
    if p.smoother is None:
        return None
    st = p.smoother.stats
    edges = p.smoother.sources.get("edges")
    return {
        "edges": edges.n_edges if isinstance(edges, EdgeSource) else 0,
        "edges_seen_again": edges.revisits if isinstance(edges, EdgeSource) else 0,
        "keyframes": st.keyframes,
        "updates": st.updates,
        "loop_closures": st.loop_closures,
        "failed_updates": st.failed_updates,
        "dropped_factors": st.dropped_factors,
        "last_failure": st.last_failure or None,
        "factorization": st.factorization,
    }


def _pose(p: Any) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "theta": float(p[2])}


class EventRates:
    """Events per second by type over the last :data:`WINDOW_S` seconds (the status page).

    Times are the session clock at arrival [s]. The rate of a kind at time ``now`` is
    n / min(WINDOW_S, max(now - first, MIN_SPAN_S)) with n its arrivals in
    (now - WINDOW_S, now] and ``first`` its first arrival ever: a steady stream reads its
    rate from its first second on, and a kind that stops arriving decays to 0 within
    WINDOW_S.
    """

    WINDOW_S = 3.0
    MIN_SPAN_S = 1.0

    def __init__(self) -> None:
        self._times: dict[str, deque[float]] = {}
        self._first: dict[str, float] = {}
        self._lock = threading.Lock()

    def count(self, kind: str, t: float) -> None:
        """Note one event of ``kind`` arriving at time ``t`` [s]."""
        with self._lock:
            times = self._times.setdefault(kind, deque())
            self._first.setdefault(kind, t)
            times.append(t)
            self._prune(times, t)

    def snapshot(self, now: float) -> dict[str, float]:
        """Rate [Hz] by event type at time ``now`` [s] (0 for kinds no longer arriving)."""
        with self._lock:
            out = {}
            for kind, times in self._times.items():
                self._prune(times, now)
                span = min(self.WINDOW_S, max(now - self._first[kind], self.MIN_SPAN_S))
                out[kind] = round(len(times) / span, 2)
            return out

    def _prune(self, times: deque[float], now: float) -> None:
        while times and times[0] <= now - self.WINDOW_S:
            times.popleft()

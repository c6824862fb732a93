"""A simulated device served from a spawned child process, talked to over a pipe.

The child's target gets the pipe's far end first; once it serves it sends one "hello"
object (its URL or device paths), then answers each request until a request it does not
know (``"quit"``). Used where measurements "at the robot" must not wait for the GIL of a
loaded client process, as the real robot is a computer of its own.

The child dies with its parent, however the parent ends (:mod:`drivers.lifeline`): the
kernel sends it SIGTERM when the parent dies (when started from the main thread), and its
end of the pipe reads end-of-file, which ends the target's request loop.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any, Self

from drivers.lifeline import die_with_parent, parent_thread_lives_on


def _child_main(
    parent_pid: int, pdeathsig: bool, target: Callable[..., None], conn: Connection, *args: Any
) -> None:
    """The child's entry: die with the parent, then serve; the pipe's end is a normal end."""
    if pdeathsig:
        die_with_parent(parent_pid)
    with contextlib.suppress(EOFError, BrokenPipeError):  # the parent is gone
        target(conn, *args)


class ChildProcess:
    """Spawn ``target(conn, *args)``, keep the pipe, stop it on :meth:`close` (idempotent)."""

    def __init__(self, target: Callable[..., None], args: tuple, timeout_s: float, what: str):
        self._target = target
        self._args = args
        self.timeout_s = timeout_s
        self._what = what
        self._proc: Any = None
        self._conn: Connection | None = None

    def _spawn(self) -> Any:
        """Start the child and return its hello; RuntimeError if it does not say it."""
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe()
        args = (os.getpid(), parent_thread_lives_on(), self._target, child, *self._args)
        self._proc = ctx.Process(target=_child_main, args=args, daemon=True)
        self._proc.start()
        child.close()
        if not parent.poll(self.timeout_s):
            self._proc.kill()
            raise RuntimeError(f"{self._what} did not start within {self.timeout_s} s")
        hello = parent.recv()
        self._conn = parent
        return hello

    @property
    def pid(self) -> int | None:
        """The child's process id (None when not running)."""
        return self._proc.pid if self._proc is not None else None

    def _ask(self, request: str) -> Any:
        if self._conn is None:
            raise RuntimeError(f"{self._what} is not running")
        self._conn.send(request)
        return self._conn.recv()

    def close(self) -> None:
        """Stop the child and join it. Idempotent."""
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.send("quit")
            conn.close()
        if self._proc is not None:
            self._proc.join(timeout=5)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
            self._proc = None

    def start(self) -> Self:
        """Spawn the child (subclasses keep its hello); returns self."""
        self._spawn()
        return self

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

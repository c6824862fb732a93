"""Child processes that die with their parent, even when the parent is killed with SIGKILL.

Two lines of defence, both used by the children this project starts (the simulated robot
``robotino-slam sim-robot``, the emulator children of :mod:`drivers.sim.child_process`;
the drive keep-alive has its own, see :mod:`drivers.robotino_keepalive`):

1. :func:`die_with_parent`: ``prctl(PR_SET_PDEATHSIG, sig)`` (Linux, through ctypes): the
   kernel sends ``sig`` to the child when its parent dies. The kernel ties this to the
   parent *thread* that started the child, so it is asked for only when that thread is
   the parent's main thread (:func:`parent_thread_lives_on`): a child started from a
   worker thread would otherwise be signalled when that thread ends.
2. A pipe from the parent that the child reads: the kernel closes the parent's end when
   the parent exits in any way, so the child reads end-of-file and shuts down
   (:func:`watch_for_eof` for a plain file descriptor; a multiprocessing connection
   raises EOFError by itself).

:func:`exit_now` ends a process once it has closed everything, without the interpreter's
finalization (tearing down the modules loaded takes 1.5-6 s on a loaded 2-core machine).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import NoReturn

#: prctl option: the signal delivered when the parent dies (linux/prctl.h).
PR_SET_PDEATHSIG = 1


def parent_thread_lives_on() -> bool:
    """Whether the calling thread is the main thread (it lives as long as the process)."""
    return threading.current_thread() is threading.main_thread()


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> bool:
    """Have the kernel send ``sig`` to this process when its parent dies; if the parent
    (``parent_pid``) is already gone, send it now. Returns whether the kernel accepted
    the request (False off Linux: then only the pipe defends)."""
    accepted = False
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            accepted = libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    if os.getppid() != parent_pid:  # it died before the request was made
        os.kill(os.getpid(), sig)
    return accepted


def watch_for_eof(fd: int, on_eof: Callable[[], object]) -> threading.Thread:
    """A daemon thread that reads ``fd`` and calls ``on_eof()`` at its end of file (the
    parent closed its end or died) or when it cannot be read."""

    def watch() -> None:
        try:
            while os.read(fd, 4096):
                pass
        except OSError:
            pass
        on_eof()

    th = threading.Thread(target=watch, name="parent-pipe", daemon=True)
    th.start()
    return th


#: The signals that stop a process of this project (Ctrl-C and a polite kill).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_pipe() -> tuple[int, int]:
    """A pipe (read end, write end) that each stop signal writes a byte to, for the main
    thread to wait on with ``os.read``: Python's C-level handler writes it
    (``signal.set_wakeup_fd``) in whichever thread receives the signal, and the Python-level
    handler does nothing, so it takes no lock. A handler that sets a ``threading.Event``
    the main thread waits on can deadlock it: the wait holds the event's lock for a few
    bytecodes, and a second signal's handler, run by that same thread, then blocks on it
    (stop signals come in bursts when a multi-threaded parent dies: the kernel sends the
    parent-death signal again as each of its threads exits). Main thread only."""
    read_end, write_end = os.pipe()
    os.set_blocking(write_end, False)
    signal.set_wakeup_fd(write_end, warn_on_full_buffer=False)
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: None)
    return read_end, write_end


def exit_now(code: int) -> NoReturn:
    """Flush the standard streams and the logs, then end the process with ``code`` at once
    (``os._exit``): only for a process that has closed its files, devices and children."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    logging.shutdown()
    os._exit(code)

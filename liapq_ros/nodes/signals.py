"""
Signals while a node process starts: SIGINT and SIGTERM end it quietly, with status 0.

A node process ends quietly on SIGINT or SIGTERM at any moment of its life. Python spends
about half a second importing rclpy; until the node's own handlers (installed by
:func:`liapq_ros.nodes.runtime.run_node`, which stop its spin loop) take over, the early
handlers installed here end the process at once, with status 0 instead of a
``KeyboardInterrupt`` traceback. The node executables install them first thing
(:mod:`liapq_ros.nodes`); importing this module changes nothing.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

_EARLY: dict = {}       # signal -> the disposition to give back


def _quiet_exit(signum, frame):  # noqa: ARG001 - signal handler signature
    # Nothing is set up yet (no ROS context, no file open for writing): leave at once. An
    # exception here could surface inside an extension module's import as another error.
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - exiting anyway
            pass
    os._exit(0)


def install_early_handlers() -> None:
    """
    End the process quietly on SIGINT/SIGTERM until :func:`release_early_handlers`.

    Only in the main thread, and only over Python's default disposition or an inherited
    "ignore" (a shell's background job ignores SIGINT): the node's own handlers take
    SIGINT and SIGTERM over anyway before ROS starts.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}
    for sig, default in defaults.items():
        if signal.getsignal(sig) in (default, signal.SIG_DFL, signal.SIG_IGN):
            signal.signal(sig, _quiet_exit)
            _EARLY[sig] = default


def release_early_handlers() -> None:
    """Give SIGINT and SIGTERM back to Python's defaults (the caller installs its own next)."""
    for sig, default in list(_EARLY.items()):
        if signal.getsignal(sig) is _quiet_exit:
            signal.signal(sig, default)
        del _EARLY[sig]


def ignore_further_signals() -> None:
    """While a node shuts down, a second SIGINT/SIGTERM must not interrupt it with a traceback."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, signal.SIG_IGN)
        except (ValueError, OSError):   # not the main thread
            pass


def stop_on_signals(requests: list) -> None:
    """
    Make SIGINT and SIGTERM append their number to ``requests`` (the spin loop stops).

    They replace the early handlers with no gap in between. rclpy's own handlers would
    shut the context down under a running callback or a message take, which then fails
    with a traceback.
    """
    release_early_handlers()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: requests.append(signum))

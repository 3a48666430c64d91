"""
The ROS nodes of the graph: world, learner (one per robot), coordinator.

A node process ends quietly, with status 0, on SIGINT or SIGTERM at any moment of its
life: :func:`common.run_node` installs handlers that stop its spin loop before ROS starts,
and before that (Python spends about half a second importing rclpy) the handlers installed
here end the process at once with status 0 instead of a ``KeyboardInterrupt`` traceback.
They are installed only in a node process (``--ros-args`` on its command line) and only
over Python's default (or an inherited "ignore") disposition.
"""

import signal as _signal
import sys as _sys

_EARLY = {}


def _quiet_exit(signum, frame):  # noqa: ARG001 - signal handler signature
    # Nothing is set up yet (no ROS context, no file open for writing): leave at once. An
    # exception here could surface inside an extension module's import as another error.
    import os

    for stream in (_sys.stdout, _sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - exiting anyway
            pass
    os._exit(0)


def _install_early_handlers() -> None:
    import threading

    if "--ros-args" not in _sys.argv or threading.current_thread() is not threading.main_thread():
        return
    defaults = {_signal.SIGINT: _signal.default_int_handler, _signal.SIGTERM: _signal.SIG_DFL}
    for sig, default in defaults.items():
        # Also over an inherited SIG_IGN (a shell's background job ignores SIGINT): the
        # handlers of run_node take SIGINT and SIGTERM over anyway before ROS starts.
        if _signal.getsignal(sig) in (default, _signal.SIG_DFL, _signal.SIG_IGN):
            _signal.signal(sig, _quiet_exit)
            _EARLY[sig] = default


def release_early_handlers() -> None:
    """Give SIGINT and SIGTERM back to Python's defaults (the caller installs its own next)."""
    for sig, default in list(_EARLY.items()):
        if _signal.getsignal(sig) is _quiet_exit:
            _signal.signal(sig, default)
        del _EARLY[sig]


_install_early_handlers()

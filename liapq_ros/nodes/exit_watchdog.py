"""
The last seconds of a node process: it ends even if ROS or DDS clean-up hangs.

Once a node's shutdown hook has run, everything a user needs is written (the summary,
the tables, the exit line of its counters). What is left (destroying the node, shutting
rclpy down, the interpreter's own exit) is clean-up of ROS and Fast DDS, which has been
seen to hang once on the 2-core CI machine: a learner restarted after a crash logged its
halt and counters and was still there 30 s later. :func:`arm_exit_watchdog` makes such
a process print every thread's stack (so the log says where it hung) and end with the
status it was going to return. No ROS import here.

Only a process that is a node arms it: the node executables (``liapq_ros.nodes``, the
console scripts and ``python -m liapq_ros.nodes``) call :func:`this_process_is_a_node`
first; ``main()`` of a node module called from some other program (a notebook, a test)
returns as before and leaves that program alone.
"""

from __future__ import annotations

import faulthandler
import os
import sys
import threading

#: Seconds a node process may take to exit after its shutdown hook before the watchdog ends it.
#: Shorter than the launcher's ``SETTLE_S`` minus a world's wait for its last acknowledgements,
#: so a hung clean-up ends here, with its status and stacks, before the launcher kills it.
EXIT_WATCHDOG_S = 8.0
#: If the hang holds the GIL, the Python timer cannot run: faulthandler's own thread ends the
#: process (status 1) this many seconds after that.
GIL_HELD_EXTRA_S = 4.0


_NODE_PROCESS = False


def this_process_is_a_node() -> None:
    """Declare that this process runs one node and ends with it (the node executables call this)."""
    global _NODE_PROCESS
    _NODE_PROCESS = True


def arm_if_node_process(status: int) -> threading.Timer | None:
    """Arm :func:`arm_exit_watchdog` if this process is a node's (:func:`this_process_is_a_node`)."""
    return arm_exit_watchdog(status) if _NODE_PROCESS else None


def arm_exit_watchdog(status: int, seconds: float = EXIT_WATCHDOG_S) -> threading.Timer:
    """
    End this process with ``status`` in ``seconds`` unless it has exited by then.

    At expiry one warning line and every thread's stack go to stderr, then ``os._exit``
    (nothing left to save). A hang that holds the GIL is ended by faulthandler
    :data:`GIL_HELD_EXTRA_S` later, with its stacks and status 1. Returns the timer (a
    daemon thread: it never delays a normal exit).
    """
    def expire():
        name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "node"
        try:
            print(f"[{name}] warning: still exiting {seconds:g} s after the node ended (ROS/DDS clean-up hangs); "
                  f"the stack of every thread follows, then exit status {status}", file=sys.stderr, flush=True)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(status)

    timer = threading.Timer(seconds, expire)
    timer.daemon = True
    timer.start()
    try:
        faulthandler.dump_traceback_later(seconds + GIL_HELD_EXTRA_S, exit=True, file=sys.stderr)
    except (ValueError, OSError, AttributeError, RuntimeError):     # stderr without a file descriptor
        pass
    return timer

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

import ctypes
import faulthandler
import os
import signal
import sys
import threading

#: Seconds a node process may take to exit after its shutdown hook before the watchdog ends it.
#: Shorter than the launcher's ``SETTLE_S`` minus a world's wait for its last acknowledgements,
#: so a hung clean-up ends here, with its status and stacks, before the launcher kills it.
EXIT_WATCHDOG_S = 8.0
#: If the hang holds the GIL, the Python timer cannot run: faulthandler's own thread prints every
#: thread's stack this many seconds after that, and a POSIX timer ends the process with its
#: status :data:`NATIVE_EXIT_AFTER_DUMP_S` later (neither needs the GIL).
GIL_HELD_EXTRA_S = 2.0
NATIVE_EXIT_AFTER_DUMP_S = 0.5
#: A node stopped by SIGINT/SIGTERM has someone waiting for it to go (``liapq launch`` gives it
#: ``SIGINT_GRACE_S`` = 2 s before SIGTERM, ``ros2 launch`` 5 s, a user at Ctrl-C less): its
#: watchdog is this much shorter, every step of it, so that a hung clean-up still ends by
#: itself, with its stacks and status, before it is escalated and killed. A clean-up takes
#: 0.05-0.3 s here (the tiny graph's four nodes are gone 0.45-0.65 s after a SIGINT).
STOPPED_EXIT_WATCHDOG_S = 1.0
STOPPED_GIL_HELD_EXTRA_S = 0.3
STOPPED_NATIVE_EXIT_AFTER_DUMP_S = 0.2


_NODE_PROCESS = False


def this_process_is_a_node() -> None:
    """
    Declare that this process runs one node and ends with it (the node executables call this).

    From then on ``kill -USR1 <pid>`` prints the stack of every thread of the process to its
    stderr and lets it go on (faulthandler: no GIL needed), so a node that seems stuck can be
    asked where it is; the tests do it to a node that overstays its time before they stop it.
    """
    global _NODE_PROCESS
    _NODE_PROCESS = True
    try:
        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True, chain=False)
    except (ValueError, OSError, AttributeError, RuntimeError):     # no SIGUSR1, or stderr without a descriptor
        pass


def arm_if_node_process(status: int, stopped: bool = False) -> threading.Timer | None:
    """
    Arm :func:`arm_exit_watchdog` if this process is a node's (:func:`this_process_is_a_node`).

    ``stopped``: the node ends because it was sent SIGINT or SIGTERM, so the shorter
    ``STOPPED_*`` delays apply.
    """
    if not _NODE_PROCESS:
        return None
    if stopped:
        return arm_exit_watchdog(status, STOPPED_EXIT_WATCHDOG_S, STOPPED_GIL_HELD_EXTRA_S,
                                 STOPPED_NATIVE_EXIT_AFTER_DUMP_S)
    return arm_exit_watchdog(status)


def arm_exit_watchdog(status: int, seconds: float = EXIT_WATCHDOG_S, gil_held_extra: float = GIL_HELD_EXTRA_S,
                      native_exit_after_dump: float = NATIVE_EXIT_AFTER_DUMP_S) -> threading.Timer:
    """
    End this process with ``status`` in ``seconds`` unless it has exited by then.

    At expiry one warning line and every thread's stack go to stderr, then ``os._exit``
    (nothing left to save). A hang that holds the GIL (native ROS clean-up called without
    releasing it) is seen by faulthandler ``gil_held_extra`` seconds later: it prints the
    stacks, and a POSIX timer's thread calls ``_exit(status)`` ``native_exit_after_dump``
    seconds after that (where no such timer can be made, faulthandler ends the process
    itself, with status 1). Returns the Python timer (a daemon thread: it never delays a
    normal exit).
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
    native_exit = exit_natively_after(status, seconds + gil_held_extra + native_exit_after_dump)
    try:
        faulthandler.dump_traceback_later(seconds + gil_held_extra, exit=not native_exit, file=sys.stderr)
    except (ValueError, OSError, AttributeError, RuntimeError):     # stderr without a file descriptor
        pass
    return timer


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class _Sigevent(ctypes.Structure):
    """``struct sigevent`` of Linux/glibc (64 bytes) with its ``SIGEV_THREAD`` members."""

    _fields_ = [("sigev_value", ctypes.c_void_p), ("sigev_signo", ctypes.c_int), ("sigev_notify", ctypes.c_int),
                ("sigev_notify_function", ctypes.c_void_p), ("sigev_notify_attributes", ctypes.c_void_p),
                ("_pad", ctypes.c_int * 8)]


_SIGEV_THREAD = 2
_CLOCK_MONOTONIC = 1


def exit_natively_after(status: int, seconds: float) -> bool:
    """
    End this process with ``status`` in ``seconds`` from a thread that never takes the GIL.

    A POSIX timer (``timer_create`` with ``SIGEV_THREAD``) whose notification function is
    libc's ``_exit`` itself, with ``status`` as its argument: glibc runs it in a thread of its
    own, so it fires while a native call holds the GIL forever. Nothing is flushed: call it
    only once everything is written. Returns False (and arms nothing) where this cannot be
    set up (not Linux/glibc).
    """
    if not sys.platform.startswith("linux") or ctypes.sizeof(_Sigevent) != 64:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        exit_function = ctypes.cast(libc._exit, ctypes.c_void_p).value
        event = _Sigevent(sigev_value=status, sigev_notify=_SIGEV_THREAD, sigev_notify_function=exit_function)
        timer_id = ctypes.c_void_p()
        if libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer_id)) != 0:
            return False
        whole = int(seconds)
        expiry = _Itimerspec(it_value=_Timespec(whole, int((seconds - whole) * 1e9)))
        return libc.timer_settime(timer_id, 0, ctypes.byref(expiry), None) == 0
    except (OSError, AttributeError, ValueError):
        return False

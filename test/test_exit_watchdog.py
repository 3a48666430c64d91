"""
The exit watchdog of the node processes (:mod:`liapq_ros.nodes.exit_watchdog`).

Each case is a small ``python -c`` child that arms the watchdog and then hangs (or not):
the child must end with the status it was given, say so on stderr with every thread's
stack, and a child that exits by itself must not wait for the watchdog.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]


def run_child(body: str, timeout: float = 60.0) -> tuple[int, str, float]:
    """Run ``body`` after arming the watchdog; return (status, stderr, seconds)."""
    script = "import sys, time\nfrom liapq_ros.nodes.exit_watchdog import arm_exit_watchdog\n" + body
    began = time.monotonic()
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout,
                            cwd=REPO)
    return result.returncode, result.stderr, time.monotonic() - began


def test_a_process_that_hangs_on_its_way_out_ends_with_its_status_and_says_where():
    status, err, seconds = run_child("arm_exit_watchdog(3, 1.0)\ndef cleanup():\n    time.sleep(120)\ncleanup()\n")
    assert status == 3 and seconds < 30
    assert "still exiting 1 s after the node ended" in err and "exit status 3" in err
    assert 'line 5 in cleanup' in err         # the stack says where it hung (the 2 lines above body first)


def test_a_hang_that_holds_the_gil_is_ended_by_faulthandler_with_status_1():
    # A regular expression with catastrophic backtracking runs in C without releasing the GIL,
    # so the Python timer cannot run; faulthandler's own thread ends the process.
    status, err, seconds = run_child("import re\narm_exit_watchdog(0, 0.5)\nre.match(r'(a+)+$', 'a' * 60 + 'b')\n")
    assert status == 1 and seconds < 30
    assert "Timeout (0:00:05.500000)!" in err


def test_a_process_that_exits_by_itself_does_not_wait_for_the_watchdog():
    status, err, seconds = run_child("arm_exit_watchdog(0, 20.0)\nsys.exit(5)\n")
    assert status == 5 and err == "" and seconds < 10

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


@pytest.mark.parametrize("given", [0, 6])
def test_a_hang_that_holds_the_gil_still_ends_with_its_status_and_its_stacks(given):
    # A regular expression with catastrophic backtracking runs in C without releasing the GIL
    # (as native ROS clean-up does), so the Python timer cannot run: faulthandler's thread
    # prints the stacks and the POSIX timer's thread ends the process with its status.
    status, err, seconds = run_child(f"import re\narm_exit_watchdog({given}, 0.5)\n"
                                     "def cleanup():\n    re.match(r'(a+)+$', 'a' * 60 + 'b')\ncleanup()\n")
    assert status == given and seconds < 30
    assert "Timeout (0:00:02.500000)!" in err   # 0.5 s + GIL_HELD_EXTRA_S
    assert 'line 6 in cleanup' in err


def test_the_native_exit_needs_no_gil():
    status, err, seconds = run_child("from liapq_ros.nodes.exit_watchdog import exit_natively_after\n"
                                     "import re\nassert exit_natively_after(9, 0.2)\n"
                                     "re.match(r'(a+)+$', 'a' * 60 + 'b')\n")
    assert status == 9 and err == "" and seconds < 30


def test_a_process_that_exits_by_itself_does_not_wait_for_the_watchdog():
    status, err, seconds = run_child("arm_exit_watchdog(0, 20.0)\nsys.exit(5)\n")
    assert status == 5 and err == "" and seconds < 10


def test_only_a_process_that_is_a_node_arms_it():
    # main() of a node module called from another program must leave that program alone;
    # the node executables declare their process a node's first.
    status, err, seconds = run_child(
        "from liapq_ros.nodes.exit_watchdog import arm_if_node_process, this_process_is_a_node\n"
        "assert arm_if_node_process(0) is None\n"
        "this_process_is_a_node()\n"
        "assert arm_if_node_process(4) is not None\n"
        "time.sleep(120)\n")
    assert status == 4 and "still exiting 8 s after the node ended" in err and seconds < 60


def test_the_node_executables_declare_their_process_a_node():
    # run_executable (the console scripts, python -m liapq_ros.nodes) sets the process up as a
    # node's before anything else; --help returns before ROS starts.
    status, err, _ = run_child(
        "from liapq_ros import nodes\n"
        "from liapq_ros.nodes import exit_watchdog\n"
        "assert not exit_watchdog._NODE_PROCESS\n"
        "assert nodes.run_executable('world', ['world', '--help']) == 0\n"
        "sys.exit(7 if exit_watchdog._NODE_PROCESS else 8)\n")
    assert status == 7, err


@pytest.mark.parametrize("hang, timeout_line", [
    ("time.sleep(120)", None),
    ("re.match(r'(a+)+$', 'a' * 60 + 'b')", "Timeout (0:00:01.300000)!")])     # the GIL held
def test_a_node_stopped_by_a_signal_ends_a_hung_clean_up_within_its_shorter_delays(hang, timeout_line):
    # After SIGINT/SIGTERM a launcher waits only 2 s before escalating (SIGINT_GRACE_S): the node
    # ends by itself much sooner than after the 8 s (10.5 s) of a node that ended on its own.
    status, err, seconds = run_child(
        "import re\nfrom liapq_ros.nodes.exit_watchdog import arm_if_node_process, this_process_is_a_node\n"
        "this_process_is_a_node()\n"
        f"print('armed', time.monotonic(), file=sys.stderr, flush=True)\narm_if_node_process(5, stopped=True)\n"
        f"def cleanup():\n    {hang}\ncleanup()\n")
    ended = time.monotonic()
    armed = float(err.split("armed ", 1)[1].split()[0])
    assert status == 5, err
    assert 'line 9 in cleanup' in err       # the 2 lines of run_child first
    if timeout_line is None:
        assert "still exiting 1 s after the node ended" in err
    else:
        assert timeout_line in err
    assert ended - armed < 6.0      # not the 8 s (10.5 s) of the default delays


def test_a_node_process_prints_every_threads_stack_on_sigusr1_and_goes_on():
    status, err, _ = run_child(
        "import os, signal\nfrom liapq_ros.nodes.exit_watchdog import this_process_is_a_node\n"
        "this_process_is_a_node()\n"
        "def waiting():\n    os.kill(os.getpid(), signal.SIGUSR1)\n    time.sleep(0.5)\n"
        "waiting()\nprint('went on', file=sys.stderr)\nsys.exit(3)\n")
    assert status == 3, err
    assert "most recent call first" in err and "line 7 in waiting" in err and err.rstrip().endswith("went on")

"""
Tests for :mod:`liapq_ros.launcher` with small Python child scripts.

No ROS is needed: the children are plain ``python -c`` / script processes
that print, sleep, exit with chosen codes, ignore signals or spawn
grandchildren, and record their pids so the tests can check that nothing is
left running.
"""

from __future__ import annotations

import io
import os
import re
import shlex
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from liapq_ros import launcher
from liapq_ros.launcher import run_graph

pytestmark = pytest.mark.ros

REPO_ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


# -- helpers -------------------------------------------------------------------
def pid_gone(pid: int) -> bool:
    """Tell whether ``pid`` no longer runs (absent, or a zombie nobody reaped)."""
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    # state is the field right after the parenthesised command name
    return stat.rsplit(')', 1)[1].split()[0] in ('Z', 'X')


def wait_gone(pids, timeout: float = 3.0) -> list[int]:
    """Wait until all ``pids`` are gone; return the ones still alive."""
    deadline = time.monotonic() + timeout
    alive = list(pids)
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if not pid_gone(p)]
        if alive:
            time.sleep(0.05)
    return alive


def kill_leftovers(pids) -> None:
    """Best-effort cleanup so a failing test does not leak processes."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def write_script(tmp_path: Path, name: str, body: str) -> list[str]:
    """
    Write a child script and return its argv (run with this interpreter).

    Every script gets ``PIDDIR`` (the tmp dir) and a ``record(tag, pid)``
    helper that atomically writes ``<tag>.pid`` once the script is ready.
    """
    prelude = textwrap.dedent(f'''\
        import os, signal, subprocess, sys, time
        PIDDIR = {str(tmp_path)!r}
        def record(tag, pid=None):
            path = os.path.join(PIDDIR, tag + '.pid')
            with open(path + '.tmp', 'w') as f:
                f.write(str(os.getpid() if pid is None else pid))
            os.replace(path + '.tmp', path)
        ''')
    path = tmp_path / f'{name}.py'
    path.write_text(prelude + textwrap.dedent(body))
    return [PY, str(path)]


def read_pids(tmp_path: Path, tags, timeout: float = 10.0) -> dict[str, int]:
    """Wait for ``<tag>.pid`` files and return ``{tag: pid}``."""
    deadline = time.monotonic() + timeout
    pids: dict[str, int] = {}
    while time.monotonic() < deadline:
        for tag in tags:
            f = tmp_path / f'{tag}.pid'
            if tag not in pids and f.exists():
                pids[tag] = int(f.read_text())
        if len(pids) == len(tags):
            return pids
        time.sleep(0.02)
    raise AssertionError(f'pid files missing: {set(tags) - set(pids)}')


def run_captured(commands, wait_for='coordinator', timeout=20.0, **kw):
    """
    Run :func:`run_graph` in-process; return ``(rc, stdout, stderr)``.

    ``settle`` defaults to 0.3 s here to keep the tests fast.
    """
    kw.setdefault('settle', 0.3)
    out, err = io.StringIO(), io.StringIO()
    rc = run_graph(commands, dict(os.environ), wait_for, timeout,
                   stdout=out, stderr=err, **kw)
    return rc, out.getvalue(), err.getvalue()


SLEEPER = '''
record(NAME)
time.sleep(60)
'''


def sleeper(tmp_path, name):
    """Return a child that records its pid and sleeps (dies on SIGINT)."""
    return write_script(tmp_path, name, f'NAME = {name!r}\n' + SLEEPER)


# -- in-process tests ------------------------------------------------------------
def test_prefixed_output_and_zero_exit(tmp_path):
    """Each stdout/stderr line is prefixed with its node's name."""
    talker = write_script(tmp_path, 'talker', '''
        print('hello from world')
        print('line two')
        print('a warning', file=sys.stderr)
        sys.stdout.write('no newline at end')
        sys.stdout.flush()
        time.sleep(60)
        ''')
    coord = write_script(tmp_path, 'coord', '''
        time.sleep(0.5)
        print('done')
        ''')
    rc, out, err = run_captured([('world', talker), ('coordinator', coord)])
    assert rc == 0
    lines = out.splitlines()
    assert '[world] hello from world' in lines
    assert '[world] line two' in lines
    assert '[world] no newline at end' in lines
    assert '[coordinator] done' in lines
    assert '[world] a warning' in err.splitlines()
    assert '[launcher] coordinator exited with code 0' in err
    assert all(line.startswith('[') for line in lines), lines


def test_exit_code_of_waited_process_is_returned(tmp_path):
    """The coordinator's exit code is returned and the others are stopped."""
    learner = sleeper(tmp_path, 'learner')
    coord = write_script(tmp_path, 'coord', '''
        record('coordinator')
        time.sleep(0.3)
        sys.exit(7)
        ''')
    rc, _out, err = run_captured([('learner', learner),
                                  ('coordinator', coord)])
    assert rc == 7
    assert 'coordinator exited with code 7' in err
    pids = read_pids(tmp_path, ['learner', 'coordinator'], timeout=1)
    assert wait_gone(pids.values()) == []


def test_early_failure_of_other_node_stops_everything(tmp_path):
    """A non-waited node exiting non-zero aborts the run with its code."""
    learner = write_script(tmp_path, 'learner', '''
        time.sleep(0.3)
        print('learner crashing', file=sys.stderr)
        sys.exit(3)
        ''')
    coord = sleeper(tmp_path, 'coordinator')
    world = sleeper(tmp_path, 'world')
    t0 = time.monotonic()
    rc, _out, err = run_captured([('world', world), ('learner_1', learner),
                                  ('coordinator', coord)])
    assert rc == 3
    assert time.monotonic() - t0 < 5
    assert "ERROR: node 'learner_1' exited with code 3 before 'coordinator'" \
        in err
    assert '[learner_1] learner crashing' in err
    pids = read_pids(tmp_path, ['world', 'coordinator'], timeout=1)
    assert wait_gone(pids.values()) == []


def test_early_clean_exit_of_other_node_is_tolerated(tmp_path):
    """A non-waited node exiting 0 does not end the run."""
    quick = write_script(tmp_path, 'quick', 'print("bye")\n')
    coord = write_script(tmp_path, 'coord', 'time.sleep(0.6)\nsys.exit(0)\n')
    rc, out, err = run_captured([('helper', quick), ('coordinator', coord)])
    assert rc == 0
    assert '[helper] bye' in out
    assert "node 'helper' exited with code 0" in err


def test_settle_lets_others_finish_and_reports_their_failure(tmp_path):
    """
    Let the others finish for ``settle`` after the coordinator exits 0.

    A node that then exits non-zero by itself within ``settle`` turns the result into
    its code; one that exits 0 keeps it 0.
    """
    coord = write_script(tmp_path, 'coord', 'time.sleep(0.3)\n')
    late_fail = write_script(tmp_path, 'late_fail', 'time.sleep(0.6)\n'
                             'sys.exit(4)\n')
    late_ok = write_script(tmp_path, 'late_ok', 'time.sleep(0.6)\n')
    rc, _out, err = run_captured([('coordinator', coord),
                                  ('learner', late_fail)], settle=3.0)
    assert rc == 4
    assert "node 'learner' exited with code 4" in err
    t0 = time.monotonic()
    rc, _out, _err = run_captured([('coordinator', coord),
                                   ('learner', late_ok)], settle=3.0)
    assert rc == 0
    assert time.monotonic() - t0 < 2.5  # settle ends once all have exited


def test_default_settle_outlasts_a_hung_nodes_exit_watchdog():
    """
    A node whose ROS clean-up hangs ends by its own exit watchdog, not by the launcher.

    The world may reach its shutdown hook up to ``OUTCOME_ACK_S`` after the coordinator's exit
    (it waits for its last outcomes' acknowledgements), and its watchdog ends it
    ``EXIT_WATCHDOG_S`` after the hook, printing every thread's stack (a hang holding the GIL:
    ``GIL_HELD_EXTRA_S + NATIVE_EXIT_AFTER_DUMP_S`` later): the launcher's default ``settle``
    must be longer, or it SIGKILLs the node, the stacks are never printed and its status is lost.
    """
    from liapq_ros.nodes.exit_watchdog import EXIT_WATCHDOG_S, GIL_HELD_EXTRA_S, NATIVE_EXIT_AFTER_DUMP_S
    world_source = (REPO_ROOT / 'liapq_ros' / 'nodes' / 'world_node.py').read_text()
    outcome_ack_s = float(re.search(r'^OUTCOME_ACK_S = ([0-9.]+)$', world_source, re.M).group(1))
    assert launcher.SETTLE_S > outcome_ack_s + EXIT_WATCHDOG_S + GIL_HELD_EXTRA_S + NATIVE_EXIT_AFTER_DUMP_S


def test_a_stopped_nodes_exit_watchdog_ends_a_hung_clean_up_before_the_launcher_escalates():
    """
    A node stopped by SIGINT whose ROS clean-up hangs ends by its own watchdog within the grace.

    The node sees the signal within ``SPIN_TIMEOUT_S``, runs its hook and arms the shorter
    watchdog, which ends it at the latest ``STOPPED_EXIT_WATCHDOG_S + STOPPED_GIL_HELD_EXTRA_S +
    STOPPED_NATIVE_EXIT_AFTER_DUMP_S`` later: the launcher must wait longer before SIGTERM (the
    node ignores it by then) and SIGKILL, which lose its stacks (CI, 2026-12-24: a coordinator
    SIGKILLed 3.5 s after the SIGINT of ``test_liapq_launch_stops_the_whole_graph``).
    """
    from liapq_ros.nodes import exit_watchdog
    from liapq_ros.nodes.runtime import SPIN_TIMEOUT_S
    longest = (SPIN_TIMEOUT_S + exit_watchdog.STOPPED_EXIT_WATCHDOG_S + exit_watchdog.STOPPED_GIL_HELD_EXTRA_S
               + exit_watchdog.STOPPED_NATIVE_EXIT_AFTER_DUMP_S)
    assert launcher.SIGINT_GRACE_S > longest + 0.25


def test_killed_by_signal_maps_to_128_plus_n(tmp_path):
    """A waited process killed by SIGKILL yields 137, like a shell."""
    coord = write_script(tmp_path, 'coord', '''
        os.kill(os.getpid(), signal.SIGKILL)
        ''')
    rc, _out, _err = run_captured([('coordinator', coord)])
    assert rc == 128 + signal.SIGKILL


def test_timeout_returns_124(tmp_path):
    """A coordinator that never finishes is stopped at the timeout."""
    coord = sleeper(tmp_path, 'coordinator')
    rc, _out, err = run_captured([('coordinator', coord)], timeout=0.5)
    assert rc == launcher.EXIT_TIMEOUT
    assert 'timeout' in err
    assert wait_gone(read_pids(tmp_path, ['coordinator']).values()) == []


def test_unstartable_command(tmp_path):
    """A missing executable is reported, the rest stopped, 127 returned."""
    world = sleeper(tmp_path, 'world')
    rc, _out, err = run_captured([
        ('world', world),
        ('coordinator', [str(tmp_path / 'does-not-exist')])])
    assert rc == launcher.EXIT_START_FAILED
    assert "cannot start node 'coordinator'" in err
    match = re.search(r'started world \(pid (\d+)\)', err)
    assert match, err
    assert wait_gone([int(match.group(1))]) == []


def test_environment_passed_through(tmp_path):
    """The given env reaches the child unchanged (plus PYTHONUNBUFFERED)."""
    coord = write_script(tmp_path, 'coord', '''
        print('X=' + os.environ.get('LIAPQ_TEST_VAR', '<unset>'))
        print('LD=' + os.environ.get('LD_LIBRARY_PATH', '<unset>'))
        print('U=' + os.environ.get('PYTHONUNBUFFERED', '<unset>'))
        ''')
    env = dict(os.environ, LIAPQ_TEST_VAR='42', LD_LIBRARY_PATH='/x:/y')
    out = io.StringIO()
    rc = run_graph([('coordinator', coord)], env, 'coordinator', 20,
                   settle=0.3, stdout=out, stderr=io.StringIO())
    assert rc == 0
    lines = out.getvalue().splitlines()
    assert '[coordinator] X=42' in lines
    assert '[coordinator] LD=/x:/y' in lines
    assert '[coordinator] U=1' in lines


def test_rejects_bad_arguments():
    """Duplicate names and unknown wait_for are programming errors."""
    with pytest.raises(ValueError):
        run_graph([('a', ['true']), ('a', ['true'])], {}, 'a', 1)
    with pytest.raises(ValueError):
        run_graph([('a', ['true'])], {}, 'coordinator', 1)


# -- launcher as a separate process (signals, orphans) -------------------------
STUBBORN = '''
signal.signal(signal.SIGINT, signal.SIG_IGN)
record(NAME)
time.sleep(60)
'''

IMMORTAL = '''
signal.signal(signal.SIGINT, signal.SIG_IGN)
signal.signal(signal.SIGTERM, signal.SIG_IGN)
record(NAME)
time.sleep(60)
'''

PARENT_OF_ORPHAN = '''
code = ("import signal, time; "
        "signal.signal(signal.SIGINT, signal.SIG_IGN); "
        "signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        "print('grandchild up', flush=True); time.sleep(60)")
gc = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE)
gc.stdout.readline()
record('grandchild', gc.pid)
record(NAME)
time.sleep(60)
'''


def start_launcher(tmp_path, wait_for='coordinator', timeout=None):
    """
    Start ``python -m liapq_ros.launcher`` with a zoo of children.

    Children: a plain sleeper (dies on SIGINT), one ignoring SIGINT (needs
    SIGTERM), one ignoring SIGINT and SIGTERM (needs SIGKILL), and one whose
    signal-proof grandchild must be swept by the process-group SIGKILL.
    """
    nodes = {
        'coordinator': sleeper(tmp_path, 'coordinator'),
        'stubborn': write_script(tmp_path, 'stubborn',
                                 "NAME = 'stubborn'\n" + STUBBORN),
        'immortal': write_script(tmp_path, 'immortal',
                                 "NAME = 'immortal'\n" + IMMORTAL),
        'parent': write_script(tmp_path, 'parent',
                               "NAME = 'parent'\n" + PARENT_OF_ORPHAN),
    }
    argv = [PY, '-m', 'liapq_ros.launcher', '--wait-for', wait_for,
            '--settle', '0.3']
    if timeout is not None:
        argv += ['--timeout', str(timeout)]
    argv += [f'{name}={shlex.join(cmd)}'
             for name, cmd in nodes.items()]
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(REPO_ROOT)] + [p for p in [env.get('PYTHONPATH')] if p])
    proc = subprocess.Popen(argv, env=env, cwd=str(REPO_ROOT),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    tags = list(nodes) + ['grandchild']
    try:
        pids = read_pids(tmp_path, tags)
    except AssertionError:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f'children did not start:\n{out}\n{err}')
    return proc, pids


@pytest.mark.parametrize('sig, expected', [
    (signal.SIGINT, launcher.EXIT_SIGINT),
    (signal.SIGTERM, launcher.EXIT_SIGTERM),
])
def test_signal_to_launcher_stops_all_children(tmp_path, sig, expected):
    """
    Stop every child and grandchild within 5 s on SIGINT/SIGTERM to the launcher.

    The launcher exits 130/143.
    """
    proc, pids = start_launcher(tmp_path)
    try:
        t0 = time.monotonic()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=5)
        elapsed = time.monotonic() - t0
        assert proc.returncode == expected, err
        assert elapsed < 5.0, elapsed
        assert f'received {signal.Signals(sig).name}' in err
        assert 'sending SIGTERM to' in err and 'sending SIGKILL to' in err
        assert wait_gone(pids.values(), timeout=1.0) == [], (pids, err)
    finally:
        kill_leftovers(pids.values())
        if proc.poll() is None:
            proc.kill()


def test_second_sigint_skips_grace(tmp_path):
    """A second Ctrl-C cuts the grace periods short."""
    proc, pids = start_launcher(tmp_path)
    try:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=5)
        assert time.monotonic() - t0 < 1.5
        assert proc.returncode == launcher.EXIT_SIGINT
        assert wait_gone(pids.values(), timeout=1.0) == []
    finally:
        kill_leftovers(pids.values())


def test_no_orphans_after_coordinator_exit(tmp_path):
    """When the waited node exits, the rest (and grandchildren) are gone."""
    proc, pids = start_launcher(tmp_path)
    try:
        os.kill(pids['coordinator'], signal.SIGINT)  # coordinator exits
        out, err = proc.communicate(timeout=8)
        assert proc.returncode != 0  # KeyboardInterrupt -> exit 1
        assert 'coordinator exited with code' in err
        assert wait_gone(pids.values(), timeout=1.0) == [], (pids, err)
    finally:
        kill_leftovers(pids.values())


@pytest.mark.skipif(not sys.platform.startswith('linux'),
                    reason='PR_SET_PDEATHSIG is Linux-only')
def test_children_die_with_sigkilled_launcher(tmp_path):
    """Even a SIGKILLed launcher leaves no direct child behind."""
    proc, pids = start_launcher(tmp_path)
    try:
        proc.kill()
        proc.communicate(timeout=5)
        direct = [pids[n] for n in ('coordinator', 'stubborn', 'immortal',
                                    'parent')]
        assert wait_gone(direct, timeout=3.0) == []
    finally:
        kill_leftovers(pids.values())


def test_a_liapq_command_that_overstays_its_time_fails_with_every_nodes_stacks(tmp_path):
    # The tests' ``liapq`` helper: a hung graph must say where each node is, not only time out.
    from rosgraph_util import liapq as run_liapq

    scenario = Path(__file__).resolve().parents[1] / "config" / "door_three_robots.yaml"    # minutes to its halt
    with pytest.raises(AssertionError) as failure:
        run_liapq("launch", "--params-file", str(scenario), "--set", "epsilon=0.01", "--out", str(tmp_path / "out"),
                  timeout=10)
    report = str(failure.value)
    assert "still running after 10 s" in report and "then SIGINT" in report
    assert re.search(r"\[robot_\d/learner\].*(Thread 0x|Current thread)", report), report[-3000:]

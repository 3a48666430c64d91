"""
What the tests that start processes share.

Paths, ROS domains, node commands, a graph of node processes under a test's control, a
monitor node, and readers of the results.

Tests take the stateful parts (environments on a domain of their own, graphs, monitors,
probes, the ``liapq`` command) as fixtures from ``conftest.py``, which also cleans them
up; constants and plain readers are imported from here. Nothing of rclpy is mocked.
"""

from __future__ import annotations

import json
import os
import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from liapq_ros.core.parameters import parse_set_option

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"
DEFAULT_FILES = [CONFIG / name for name in ("default_game.yaml", "robot_0.yaml", "robot_1.yaml", "coordinator.yaml")]

# A 3 x 3 crossing that LIAPQ solves in about a thousand short trials.
TINY_GAME = ["width=3", "height=3", "starts=[0, 0, 2, 0]", "goals=[2, 2, 0, 2]"]
# ... and its runs with 200 verification trials before the halt instead of the default 1,000,
# for the tests that run it to its halt over ROS for something else than the verification
# (the default's are a quarter of such a run's rounds; the tests of the default scenario and
# of the coordination games keep the default).
TINY_RUN = [*TINY_GAME, "verification_trials=200"]


GRAPH_FILES = DEFAULT_FILES
NODE_NAMES = ("world", "robot_0/learner", "robot_1/learner", "coordinator")


def require_rclpy():
    """Fail (not skip) when rclpy is missing: the ROS tests are part of the suite."""
    try:
        import rclpy  # noqa: F401
    except ImportError:
        pytest.fail("rclpy is not importable: install ros-jazzy-rclpy[fastrtps] (see README)")


_DOMAIN = None
_HELD_DOMAINS: dict[int, object] = {}     # domain id -> its reservation (held until exit)


def reserve_domain(candidates) -> int:
    """
    Return a ROS_DOMAIN_ID from ``candidates`` that no other run on this machine holds or uses.

    :func:`liapq_ros.domains.reserve_domain`: an exclusive ``flock`` per domain, held by
    this test process until it exits, in the same lock directory ``liapq launch`` uses, so
    two test runs on one machine (a CI clone beside a developer's run), or a test run and
    a user's ``liapq launch``, never share a domain. Raises RuntimeError when every
    candidate is taken (also by this run).
    """
    from liapq_ros.domains import NoFreeDomain
    from liapq_ros.domains import reserve_domain as reserve

    try:
        reservation = reserve(candidates, skip=list(_HELD_DOMAINS))
    except NoFreeDomain as exc:
        raise RuntimeError(str(exc)) from None
    _HELD_DOMAINS[reservation.domain] = reservation
    return reservation.domain


def ros_domain_id() -> int:
    """One ROS_DOMAIN_ID (1-200) for this test run, held so parallel runs do not meet."""
    global _DOMAIN
    if _DOMAIN is None:
        _DOMAIN = reserve_domain(range(1, 201))
    return _DOMAIN


def ros_env(**extra) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(ros_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(extra)
    return env


def liapq(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """
    Run the ``liapq`` command (as ``python -m liapq_ros.cli``) and capture its output.

    A command still running after ``timeout`` is a hang to diagnose: every node process it
    started prints its threads' stacks (SIGUSR1, nodes/exit_watchdog.py), then the command gets
    SIGINT, and the failure shows every node's last lines (:func:`graph_log_tail`).
    """
    command = [sys.executable, "-m", "liapq_ros.cli", *args]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env=env or ros_env(), cwd=REPO)
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        nodes = _descendants(process.pid)
        out, err = _stacks_then_stop(process, nodes, grace=15)
        raise AssertionError(f"liapq {' '.join(args)} still running after {timeout:g} s (stacks asked of "
                             f"{len(nodes)} processes, then SIGINT: status {process.returncode});\n"
                             f"{graph_log_tail(err, lines=60)}\nstdout:\n{out[-2000:]}") from None
    return subprocess.CompletedProcess(command, process.returncode, out, err)


def _stacks_then_stop(process: subprocess.Popen, stack_pids: list[int], grace: float) -> tuple[str, str]:
    """
    Stop a hung ``process`` after asking ``stack_pids`` for their stacks; return its (stdout, stderr).

    SIGUSR1 to ``stack_pids`` (a node process prints every thread's stack, nodes/exit_watchdog.py),
    then SIGINT to ``process``, SIGKILL after ``grace`` seconds.
    """
    for pid in stack_pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGUSR1)
    time.sleep(1.0)
    process.send_signal(signal.SIGINT)
    try:
        return process.communicate(timeout=grace)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()


def _descendants(pid: int) -> list[int]:
    """Return the processes below ``pid`` (from /proc; the launcher's nodes have sessions of their own)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parent = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(parent, []).append(int(entry.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def graph_log_tail(log: str, lines: int = 12) -> str:
    """
    Return the launcher's own lines and the last ``lines`` lines of every node of a ``liapq launch`` log.

    A failing graph test prints this instead of the log's last characters, which the launcher's
    and the busiest node's lines fill, so every node's last words are in the report.
    """
    by_prefix: dict[str, list[str]] = {}
    for line in log.splitlines():
        prefix = line[:line.index("]") + 1] if line.startswith("[") and "]" in line else "(other)"
        by_prefix.setdefault(prefix, []).append(line)
    parts = []
    for prefix, rows in by_prefix.items():
        keep = rows if prefix == "[launcher]" else rows[-lines:]
        parts.append(f"--- {prefix}: {len(rows)} lines, the last {len(keep)}:\n" + "\n".join(keep))
    return "\n".join(parts)


def set_args(assignments) -> list[str]:
    out = []
    for a in assignments:
        out += ["--set", a]
    return out


def file_args(files) -> list[str]:
    out = []
    for f in files:
        out += ["--params-file", str(f)]
    return out


def node(module: str, *ros_args: str, env: dict | None = None, timeout: float = 30) -> subprocess.CompletedProcess:
    """Run one node process to its exit."""
    return subprocess.run(node_command(module, *ros_args), capture_output=True, text=True, timeout=timeout,
                          env=env or ros_env(), cwd=REPO)


def read_trials_csv(path) -> list[dict]:
    """Return the rows of a ``trials.csv``."""
    import csv

    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def read_tables(path) -> dict:
    """Every array of a learner's tables file but its ``meta`` (which holds wall times)."""
    import numpy as np

    with np.load(path, allow_pickle=False) as arrays:
        return {k: arrays[k] for k in arrays.files if k != "meta"}


def read_summary(out_dir: Path) -> dict:
    return json.loads((Path(out_dir) / "summary.json").read_text())


_USED_DOMAINS: list[int] = []


def isolated_env(**extra) -> dict:
    """
    Return :func:`ros_env` on a ROS domain of its own.

    The domains are 201-232, distinct within this test run and from every other test run
    on the machine (see :func:`reserve_domain`).

    Tests that kill nodes leave their DDS participants announced for a while; a domain per
    test keeps them out of the next test. Once this run holds every free one it reuses its
    least recently used domain (its participants have long been forgotten by then).
    """
    fresh = [d for d in range(201, 233) if d not in _USED_DOMAINS]
    try:
        domain = reserve_domain(fresh)
    except RuntimeError:
        if not _USED_DOMAINS:
            raise
        domain = _USED_DOMAINS.pop(0)
    _USED_DOMAINS.append(domain)
    return ros_env(ROS_DOMAIN_ID=str(domain), **extra)


def node_command(module: str, *ros_args: str) -> list[str]:
    """Return the command of a node executable (``world``, ``learner``, ``coordinator``; ``_node`` may follow)."""
    return [sys.executable, "-m", "liapq_ros.nodes", module.removesuffix("_node"), "--ros-args", *ros_args]


def run_timed(command: list[str], env: dict, timeout: float = 30) -> tuple[subprocess.CompletedProcess, float]:
    """Run a process to its exit; also return the seconds from start to exit."""
    started = time.monotonic()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        # Say where it is and what it printed before it was stopped: a hang must be diagnosable
        out, err = _stacks_then_stop(process, [process.pid], grace=5)
        raise AssertionError(f"{' '.join(command)} still running after {timeout:g} s (then SIGINT, status "
                             f"{process.returncode}); stdout:\n{out}\nstderr:\n{err}") from None
    elapsed = time.monotonic() - started
    return subprocess.CompletedProcess(command, process.returncode, out, err), elapsed


@contextlib.contextmanager
def probe_node(env: dict, name: str):
    """Return an rclpy node of the test process on ``env``'s ROS domain, and an executor for it."""
    from liapq_ros.observer import BackgroundNode

    probe = BackgroundNode(name, domain_id=int(env["ROS_DOMAIN_ID"]))
    try:
        yield probe.node, probe.executor
    finally:
        probe.close()


def proc_alive(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


class Graph:
    """
    World, learners and coordinator as separate processes, each startable and killable.

    ``sets`` are ``--set`` assignments (as for ``liapq launch``); the logs of every start of
    a node go to ``<tmp>/logs/<node>.<n>.log`` (stdout and stderr together).
    """

    def __init__(self, tmp_path: Path, sets=(), env: dict | None = None, num_robots: int = 2):
        from liapq_ros.bringup import graph_commands, overrides_file

        self.tmp = Path(tmp_path)
        self.out = self.tmp / "out"
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs = self.tmp / "logs"
        self.logs.mkdir(exist_ok=True)
        overrides = [parse_set_option(s) for s in sets]
        last = overrides_file(self.tmp / "overrides.yaml", overrides, num_robots, str(self.out))
        self.commands = dict(graph_commands([*map(str, GRAPH_FILES), str(last)], num_robots))
        self.env = dict(env or ros_env(), PYTHONUNBUFFERED="1")
        self.procs: dict[str, subprocess.Popen] = {}
        self.starts: dict[str, int] = {}
        self.log_paths: dict[str, Path] = {}
        self.started_at: dict[str, float] = {}

    def start(self, name: str, extra: tuple[str, ...] = ()) -> subprocess.Popen:
        count = self.starts.get(name, 0) + 1
        self.starts[name] = count
        path = self.logs / f"{name.replace('/', '_')}.{count}.log"
        handle = open(path, "w")
        from liapq_ros.launcher import _PRCTL, _child_preexec    # the node dies with the test process

        proc = subprocess.Popen([*self.commands[name], *extra], stdout=handle, stderr=subprocess.STDOUT,
                                env=self.env, cwd=REPO, start_new_session=True,
                                preexec_fn=_child_preexec if _PRCTL is not None else None)
        handle.close()
        self.procs[name], self.log_paths[name], self.started_at[name] = proc, path, time.monotonic()
        return proc

    def start_all(self) -> None:
        for name in NODE_NAMES:
            self.start(name)

    def signal(self, name: str, sig: int) -> float:
        """Send ``sig`` to the node; returns the monotonic time it was sent."""
        sent = time.monotonic()
        self.procs[name].send_signal(sig)
        return sent

    def wait(self, name: str, timeout: float) -> int:
        """Return the node's exit code; raise an AssertionError with every node's log if it runs past ``timeout``."""
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} still running after {timeout} s\n" + self.all_logs()) from None

    def log(self, name: str, start: int | None = None) -> str:
        if start is None:
            return self.log_paths[name].read_text()
        return (self.logs / f"{name.replace('/', '_')}.{start}.log").read_text()

    def all_logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.logs.glob("*.log")))

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 5
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)


class Monitor:
    """An rclpy node in the test process that timestamps status, steps and halts."""

    def __init__(self, num_robots: int = 2):
        from diagnostic_msgs.msg import DiagnosticStatus
        from std_msgs.msg import Float64MultiArray, String

        from liapq_ros.nodes.topics import LATCHED_SUB_QOS, MONITOR_QOS, PROTOCOL_QOS
        from liapq_ros.observer import BackgroundNode

        self.observer = BackgroundNode("reliability_monitor")
        self.node = self.observer.node
        self.lock = threading.Lock()
        self.status: dict[str, list[tuple[float, dict]]] = {}
        self.steps: list[tuple[float, tuple[int, int]]] = []
        self.halts: list[tuple[float, str]] = []
        topics = ["/world/status", "/coordinator/status"] + [f"/robot_{j}/progress" for j in range(num_robots)]
        for topic in topics:
            self.status[topic] = []
            self.node.create_subscription(DiagnosticStatus, topic,
                                          lambda msg, topic=topic: self._on_status(topic, msg), MONITOR_QOS)
        self.node.create_subscription(Float64MultiArray, "/world/step", self._on_step, PROTOCOL_QOS)
        self.node.create_subscription(String, "/coordinator/halt", self._on_halt, LATCHED_SUB_QOS)
        self.observer.start()

    def _on_status(self, topic, msg):
        values = {kv.key: kv.value for kv in msg.values}
        with self.lock:
            self.status[topic].append((time.monotonic(), values))

    def _on_step(self, msg):
        with self.lock:
            self.steps.append((time.monotonic(), (int(msg.data[0]), int(msg.data[1]))))

    def _on_halt(self, msg):
        with self.lock:
            self.halts.append((time.monotonic(), msg.data))

    def latest(self, topic: str) -> dict:
        with self.lock:
            return dict(self.status[topic][-1][1]) if self.status[topic] else {}

    def first_status_after(self, topic: str, since: float, predicate) -> float | None:
        with self.lock:
            for stamp, values in self.status[topic]:
                if stamp >= since and predicate(values):
                    return stamp
        return None

    def steps_between(self, start: float, end: float) -> list[tuple[int, int]]:
        with self.lock:
            return [key for stamp, key in self.steps if start <= stamp <= end]

    def wait_for(self, condition, timeout: float, what: str, interval: float = 0.05):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = condition()
            if value:
                return value
            time.sleep(interval)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def close(self):
        self.observer.close()


def trials_done(monitor: Monitor) -> int:
    return int(monitor.latest("/coordinator/status").get("trials_done", 0))


def node_counters(log: str) -> dict:
    """Return the ``counters {...}`` line a node logs when it exits."""
    import json

    for line in reversed(log.splitlines()):
        if "counters {" in line:
            return json.loads(line[line.index("counters {") + len("counters "):])
    raise AssertionError("no counters line in the log:\n" + log[-2000:])

"""
Helpers of the multi-host tests: the graph with one network namespace per node.

The network is :class:`liapq_ros.multihost.VirtualNetwork` (hosts ``world``, ``robot_0``,
``robot_1``, ``coordinator`` and an ``observer`` no fault is applied to); each host runs
exactly the command of :func:`liapq_ros.multihost.machine_commands` that
docs/multi_machine.md tells a user to type on that machine.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rosgraph_util import CONFIG, REPO, read_summary, read_tables, read_trials_csv, ros_domain_id

from liapq_ros.multihost import (HOSTS, MachineCommand, VirtualNetwork, discovery_environment, graph_on_hosts,
                                 machine_commands, missing_tools)

OBSERVER = REPO / "test" / "multihost_observer.py"
GRAPH_HOSTS = (*HOSTS, "observer")
DEFAULT_GAME = CONFIG / "default_game.yaml"
ROBOT_FILES = [CONFIG / "robot_0.yaml", CONFIG / "robot_1.yaml"]
COORDINATOR_FILE = CONFIG / "coordinator.yaml"
PAPER_GAME = CONFIG / "paper_p099.yaml"

SUMMARY_KEYS = ("algorithm", "seed", "halted", "halt_reason", "trials", "iterations", "v_star_start", "v_pi_start",
                "expected_steps_star", "expected_steps_pi", "reach_probability_pi", "known_states", "solved_states",
                "final_policies_missing", "verification_required", "verification_trials", "verification_failures",
                "verification_steps", "deployment")


def skip_unless_multihost_possible() -> None:
    """Skip (saying why) where namespaces and iptables cannot be used: not root, tools missing."""
    reasons = missing_tools(faults=True)
    if reasons:
        message = "multi-host tests skipped: " + "; ".join(reasons)
        print(message, file=sys.stderr)
        pytest.skip(message)


class LineLog:
    """A text sink for the launcher's node processes that keeps every line with its time."""

    def __init__(self):
        self.lock = threading.Lock()
        self.lines: list[tuple[float, str]] = []
        self._partial = ""

    def write(self, text: str) -> int:
        now = time.time()
        with self.lock:
            text = self._partial + text
            *whole, self._partial = text.split("\n")
            self.lines.extend((now, line) for line in whole)
        return len(text)

    def flush(self) -> None:
        pass

    def of(self, node: str) -> list[tuple[float, str]]:
        prefix = f"[{node}] "
        with self.lock:
            return [(t, line[len(prefix):]) for t, line in self.lines if line.startswith(prefix)]

    def text(self, node: str | None = None, tail: int = 4000) -> str:
        with self.lock:
            lines = [line for _, line in self.lines if node is None or line.startswith(f"[{node}] ")]
        return "\n".join(lines)[-tail:]

    def first(self, node: str, pattern: str, after: float = 0.0) -> float | None:
        """
        Wall time of the first line of ``node`` matching ``pattern`` logged after ``after``.

        Uses the time stamp the node's logger printed (``[INFO] [<seconds>]``), which the
        hosts share (one kernel clock), else the time the line reached this process.
        """
        regex = re.compile(pattern)
        for t, line in self.of(node):
            stamp = re.search(r"\] \[(\d+\.\d+)\] ", line)
            when = float(stamp.group(1)) if stamp else t
            if when >= after and regex.search(line):
                return when
        return None


class HostGraph:
    """
    The graph's node processes started on their hosts, plus an observer; under the test's control.

    Every node's output (and the observer's JSON lines) lands in :attr:`log`.
    """

    def __init__(self, network: VirtualNetwork, commands: list[MachineCommand], env: dict, observer: bool = True,
                 log_path: Path | None = None):
        from liapq_ros.launcher import NodeProcess

        self.network = network
        self.log_path = log_path
        self.log = LineLog()
        self.env = dict(env, PYTHONUNBUFFERED="1")
        pairs = graph_on_hosts(network, commands)
        if observer and "observer" in network.hosts:
            pairs.insert(0, ("observer", network.in_host("observer", [sys.executable, str(OBSERVER)])))
        self.procs = {name: NodeProcess(name, argv, env=self.env, cwd=str(REPO), stdout=self.log, stderr=self.log)
                      for name, argv in pairs}
        self.started = 0.0

    def start(self) -> "HostGraph":
        if "observer" in self.procs:
            self.procs["observer"].start()
            self.wait_for(lambda: self.observed("observer"), 30, "the observer to start", coordinator_may_exit=True)
            time.sleep(0.5)
        self.started = time.time()
        for name, proc in self.procs.items():
            if name != "observer":
                proc.start()
        return self

    def observed(self, topic: str) -> list[tuple[float, dict]]:
        """Return the observer's records of ``topic``: (wall time, record)."""
        out = []
        for _, line in self.log.of("observer"):
            if line.startswith("{"):
                record = json.loads(line)
                if record["topic"] == topic:
                    out.append((record["t"], record))
        return out

    def latest(self, topic: str) -> dict:
        records = self.observed(topic)
        return records[-1][1].get("values", {}) if records else {}

    def trials_done(self) -> int:
        return int(self.latest("/coordinator/status").get("trials_done", 0))

    def wait_for(self, condition, timeout: float, what: str, interval: float = 0.05, coordinator_may_exit=False):
        """Return ``condition()`` once true; fail after ``timeout`` or when the coordinator exits first."""
        deadline = time.monotonic() + timeout
        coordinator = self.procs["coordinator"]
        while time.monotonic() < deadline:
            value = condition()
            if value:
                return value
            if not coordinator_may_exit and coordinator.poll() is not None:
                raise AssertionError(f"the coordinator exited ({coordinator.returncode}) while waiting for {what}:\n"
                                     + self.log.text())
            time.sleep(interval)
        raise AssertionError(f"timed out after {timeout} s waiting for {what} (every line: {self.log_path}):\n"
                             + self.log.text())

    def wait_trials(self, at_least: int, timeout: float = 120) -> int:
        self.wait_for(lambda: self.trials_done() >= at_least, timeout, f"{at_least} trials")
        return self.trials_done()

    def wait(self, timeout: float, settle: float = 15.0) -> dict[str, int]:
        """Wait for the coordinator's exit, then (``settle`` s) for the other nodes'; their codes."""
        coordinator = self.procs["coordinator"]
        self.wait_for(lambda: coordinator.poll() is not None, timeout, "the coordinator to exit",
                      coordinator_may_exit=True)
        deadline = time.monotonic() + settle
        nodes = [p for n, p in self.procs.items() if n != "observer"]
        while time.monotonic() < deadline and any(p.running() for p in nodes):
            time.sleep(0.05)
        return {n: p.poll() for n, p in self.procs.items() if n != "observer"}

    def stop(self) -> None:
        from liapq_ros.launcher import stop_all

        stop_all(list(self.procs.values()), sigint_grace=3.0, sigterm_grace=1.5)
        for proc in self.procs.values():
            proc.join_output()
        if self.log_path is not None:       # every line of every node, for a failure's post-mortem
            with self.log.lock:
                Path(self.log_path).write_text("".join(f"{t:.3f} {line}\n" for t, line in self.log.lines))

    def counters(self, node: str) -> dict:
        for _, line in reversed(self.log.of(node)):
            if "counters {" in line:
                return json.loads(line[line.index("counters {") + len("counters "):])
        raise AssertionError(f"no counters line from {node}:\n" + self.log.text(node))


def host_env(mode: str, network: VirtualNetwork) -> dict:
    """Return the test process's environment plus the discovery settings every machine sets."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY"):
        env.pop(key, None)
    env.update(discovery_environment(mode, ros_domain_id(), network.addresses()))
    return env


def relative(path: Path) -> str:
    """``path`` as the commands give it: relative to the repository (the nodes run there)."""
    return str(Path(path).relative_to(REPO))


def default_commands(out: Path, *extra_coordinator: str, peer_params: tuple[str, ...] = ()) -> list[MachineCommand]:
    """
    Give the default scenario's commands, one machine per node, results to ``out`` (docs/multi_machine.md).

    With a ``max_trials:=N`` the coordinator does without coordinator.yaml, whose own
    ``max_trials`` would win over the ``-p``. ``peer_params`` go to the world and the
    learners (for example ``coordinator_timeout:=5``).
    """
    coordinator_files = [] if any(p.startswith("max_trials:=") for p in extra_coordinator) else [COORDINATOR_FILE]
    return machine_commands([relative(DEFAULT_GAME)], 2, robot_files=[relative(f) for f in ROBOT_FILES],
                            coordinator_files=[relative(f) for f in coordinator_files],
                            coordinator_params=[f"output_dir:={out}", *extra_coordinator],
                            learner_params=[f"output_dir:={out}", *peer_params], world_params=list(peer_params))


_IN_PROCESS: dict[tuple, Path] = {}


def in_process_run(tmp_root: Path, files: list[Path], sets: tuple[str, ...] = ()) -> Path:
    """``liapq train`` with ``files`` and ``--set`` ``sets``: its result directory (cached per run)."""
    key = (tuple(map(str, files)), sets)
    if key not in _IN_PROCESS:
        out = tmp_root / f"in_process_{len(_IN_PROCESS)}"
        argv = [sys.executable, "-m", "liapq_ros.cli", "train", "--json", "--out", str(out)]
        for f in files:
            argv += ["--params-file", str(f)]
        for s in sets:
            argv += ["--set", s]
        result = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=REPO)
        assert result.returncode == 0, result.stderr
        _IN_PROCESS[key] = out
    return _IN_PROCESS[key]


def assert_same_run(ros_out: Path, local_out: Path) -> dict:
    """trials.csv, the summary (but wall time) and every learned table are the in-process ones."""
    import numpy as np

    ros_rows, local_rows = read_trials_csv(ros_out / "trials.csv"), read_trials_csv(local_out / "trials.csv")
    assert len(ros_rows) == len(local_rows) > 0
    assert ros_rows == local_rows
    ros, local = read_summary(ros_out), read_summary(local_out)
    for key in SUMMARY_KEYS:
        assert ros.get(key) == local.get(key), (key, ros.get(key), local.get(key))
    for robot in (0, 1):
        ros_tables = read_tables(ros_out / f"robot_{robot}_tables.npz")
        local_tables = read_tables(local_out / f"robot_{robot}_tables.npz")
        assert ros_tables.keys() == local_tables.keys()
        for key in ros_tables:
            assert np.array_equal(ros_tables[key], local_tables[key]), (robot, key)
    return ros


def assert_counters_agree(graph: HostGraph, summary: dict) -> dict:
    """
    Check every node counted the iterations and trials of trials.csv: nothing lost or repeated.

    The learners and the world also count the deployment episodes after the halt of
    learning (``summary["deployment"]["episodes"]``), which add no learning iterations.
    """
    deployed = summary.get("deployment", {}).get("episodes", 0)
    world = graph.counters("world")
    coordinator = graph.counters("coordinator")
    learners = [graph.counters(f"robot_{j}/learner") for j in (0, 1)]
    assert world["iterations"] == coordinator["iterations"] == summary["iterations"], (world, coordinator)
    assert coordinator["trials_done"] == summary["trials"], coordinator
    assert world["trial"] == coordinator["trial"] == summary["trials"] + deployed, (world, coordinator, deployed)
    for learner in learners:
        assert learner["iterations"] == summary["iterations"], learner
        assert learner["trials"] == summary["trials"] + deployed, (learner, deployed)
        assert learner["dropped_malformed"] == 0 and learner["aborted_trials"] == 0, learner
    assert world["dropped_malformed"] == 0 and world["aborted_trials"] == 0, world
    assert coordinator["aborted_trials"] == 0, coordinator
    return {"world": world, "coordinator": coordinator, "robot_0": learners[0], "robot_1": learners[1]}


def summary_rate(summary: dict) -> float:
    """Learning iterations (joint steps) per second of the run, from trial 1 to the halt."""
    return summary["iterations"] / summary["wall_s"]


__all__ = ["COORDINATOR_FILE", "DEFAULT_GAME", "GRAPH_HOSTS", "HostGraph", "LineLog", "PAPER_GAME", "ROBOT_FILES",
           "assert_counters_agree", "assert_same_run", "default_commands", "host_env", "in_process_run",
           "skip_unless_multihost_possible", "summary_rate"]

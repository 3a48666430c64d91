"""Helpers of the reliability tests (a graph of node processes under the test's control, a
monitor node in the test process), and unit tests of what a learner checks of an
observation (no ROS process needed).

The graph helpers start the same commands as ``liapq launch`` (``bringup.graph_commands``)
one by one, so a test can kill, signal and restart single nodes.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rosgraph_util import CONFIG, REPO, TINY_GAME, ros_env

from liapq_ros.core.game import GridGame
from liapq_ros.core.parameters import parse_set_option
from liapq_ros.core.protocol import NO_ACTION, StepObservation

GRAPH_FILES = [CONFIG / "default_game.yaml", CONFIG / "robot_0.yaml", CONFIG / "robot_1.yaml",
               CONFIG / "coordinator.yaml"]
NODE_NAMES = ("world", "robot_0/learner", "robot_1/learner", "coordinator")


_USED_DOMAINS: list[int] = []


def isolated_env(**extra) -> dict:
    """:func:`ros_env` on a ROS domain of its own (201-232, distinct within this test run
    and from every other test run on the machine, see :func:`rosgraph_util.reserve_domain`).

    Tests that kill nodes leave their DDS participants announced for a while; a domain per
    test keeps them out of the next test. Once this run holds every free one it reuses its
    least recently used domain (its participants have long been forgotten by then).
    """
    from rosgraph_util import reserve_domain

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
    return [sys.executable, "-m", f"liapq_ros.nodes.{module}", "--ros-args", *ros_args]


def run_timed(command: list[str], env: dict, timeout: float = 30) -> tuple[subprocess.CompletedProcess, float]:
    """Run a process to its exit; also return the seconds from start to exit."""
    started = time.monotonic()
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO)
    return result, time.monotonic() - started


@contextlib.contextmanager
def probe_node(env: dict, name: str):
    """An rclpy node of the test process on ``env``'s ROS domain, and an executor for it."""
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
    """World, learners and coordinator as separate processes, each startable and killable.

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
        return self.procs[name].wait(timeout=timeout)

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


@pytest.fixture
def graph_env(monkeypatch):
    """This run's ROS environment, also in the test process (for :class:`Monitor`)."""
    env = ros_env()
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return env


class Monitor:
    """An rclpy node in the test process that timestamps status, steps and halts."""

    def __init__(self, num_robots: int = 2):
        from diagnostic_msgs.msg import DiagnosticStatus
        from std_msgs.msg import Float64MultiArray, String

        from liapq_ros.nodes.common import LATCHED_SUB_QOS, MONITOR_QOS, PROTOCOL_QOS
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
    """The ``counters {...}`` line a node logs when it exits."""
    import json

    for line in reversed(log.splitlines()):
        if "counters {" in line:
            return json.loads(line[line.index("counters {") + len("counters "):])
    raise AssertionError("no counters line in the log:\n" + log[-2000:])


# --------------------------------------------------------------------------------------
# Unit tests: what a learner can check of an observation (messages.py)
# --------------------------------------------------------------------------------------
def _tiny_game() -> GridGame:
    values = dict(parse_set_option(s) for s in TINY_GAME)
    return GridGame.from_flat(width=values["width"], height=values["height"], starts=values["starts"],
                              goals=values["goals"], success_probability=0.9)


def test_the_learner_checks_accept_every_real_step_and_refuse_contradictions():
    import numpy as np

    from liapq_ros.core.world import WorldSimulation
    from liapq_ros.messages import next_observation_problem, start_observation_problem

    game = _tiny_game()
    world = WorldSimulation(game, 3, 20)
    rng = np.random.default_rng(0)
    from liapq_ros.core.protocol import ActionReply

    checked = 0
    for trial in range(1, 30):
        obs = world.start_trial(trial, game.start_state)
        assert start_observation_problem(game, obs) is None
        while not obs.trial_end:
            actions = [int(a) for a in rng.integers(4, size=2)]
            solved = bool(rng.random() < 0.05)
            previous = obs
            obs = world.advance([ActionReply(trial, obs.step, j, actions[j], solved) for j in range(2)])
            for robot in (0, 1):
                assert next_observation_problem(game, 20, obs, previous, robot, actions[robot], solved) is None
                checked += 1
                # The same observation with this robot's action changed is not the world's.
                if obs.has_transition:
                    other = list(game.decode_action(obs.joint_action))
                    other[robot] = (other[robot] + 1) % 4
                    fake = StepObservation(obs.trial, obs.step, obs.state, game.encode_action(other), obs.rewards,
                                           obs.next_state, obs.terminal, obs.trial_end)
                    assert next_observation_problem(game, 20, fake, previous, robot, actions[robot], solved)
    assert checked > 100
    # Contradictions of one step.
    start = world.start_trial(99, game.start_state)
    obs = world.advance([ActionReply(99, 0, 0, 0, False), ActionReply(99, 0, 1, 1, False)])
    problem = lambda o: next_observation_problem(game, 20, o, start, 0, 0, False)  # noqa: E731
    replace = lambda **kw: StepObservation(**{**obs.__dict__, **kw})               # noqa: E731
    assert problem(obs) is None
    assert problem(replace(step=2)) == "not the next step of the trial"
    assert problem(replace(trial=98)) == "not the next step of the trial"
    teleported = game.encode_cells([game.num_cells - 1 - c for c in game.robot_cells(obs.next_state)])
    assert "possible outcome" in problem(replace(next_state=teleported))
    assert "possible outcome" in problem(replace(rewards=(-1.0, -0.04)))
    assert "solved stop" in problem(replace(joint_action=NO_ACTION, next_state=obs.state, trial_end=True))
    assert problem(replace(trial_end=True))         # neither terminal nor max_trial_steps
    assert start_observation_problem(game, replace(step=0))


def test_possible_outcomes_include_collisions_and_failures():
    from liapq_ros.messages import is_possible_outcome

    game = _tiny_game()
    # Robot 0 at (1, 1) going N and robot 1 at (2, 2) going W meet in (1, 2): both stay, both pay.
    state = game.encode_state([(1, 1), (2, 2)])
    assert is_possible_outcome(game, state, [2, 1], state, (-0.3, -0.3))
    assert is_possible_outcome(game, state, [2, 1], state, (-0.04, -0.04))     # both moves failed
    moved = game.encode_state([(1, 2), (2, 2)])       # robot 0 moved, robot 1's move failed
    assert is_possible_outcome(game, state, [2, 1], moved, (-0.04, -0.04))
    certain = GridGame.from_flat(width=3, height=3, starts=[0, 0, 2, 0], goals=[2, 2, 0, 2], success_probability=1.0)
    assert not is_possible_outcome(certain, state, [2, 1], moved, (-0.04, -0.04))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))

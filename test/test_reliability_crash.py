"""
Crashes, restarts, dead peers and shutdown of the real ROS graph.

* A SIGKILLed learner is reported missing by the world and the coordinator within 4 s
  (QoS liveliness, lease 1.5 s); the world pauses, no halt is declared; restarted with
  ``resume: true`` it continues from its checkpoint and the run halts with V^pi(s0)
  within epsilon of V*(s0).
* A restarted world: the learners keep what they learned, the run goes on from a new trial.
* SIGINT/SIGTERM to any node: exit 0 within 2 s, no traceback, the learner's checkpoint
  written; ``liapq launch`` stops the whole graph within 5 s and leaves no process behind.
"""

from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import sys
import time

import pytest

from rosgraph_util import (REPO, TINY_GAME, TINY_RUN, Graph, Monitor, node_command, node_counters, proc_alive,
                           read_summary, set_args, trials_done)

DETECTION_BOUND_S = 4.0
SIGNAL_BOUND_S = 2.0
LAUNCH_STOP_BOUND_S = 5.0
RESUME_EPSILON = 0.02   # for runs killed and restarted on the way: ~3,200 trials to the halt
#: V^pi(s0) of those runs must be within the package's default epsilon of V*(s0). The
#: learners' own 0.02 is no hard bound of the stopping rule: in-process, without any
#: crash, 2 of 40 seeds of this game halt 0.025 below V*(s0) at epsilon 0.02 (max gap at
#: the default 0.1: 0.0255). A restart that leaves stale solved labels behind gave 0.25.
VALUE_BOUND = 0.1


pytestmark = pytest.mark.ros


def _missing(values: dict) -> list[str]:
    return values.get("missing", "").split()


def _kill_and_measure(graph: Graph, monitor: Monitor, name: str, peer: str, watchers: tuple[str, ...]) -> dict:
    """SIGKILL ``name``; the time until each watcher's status names ``peer`` missing."""
    killed = graph.signal(name, signal.SIGKILL)
    graph.wait(name, timeout=10)
    latency = {}
    for topic in watchers:
        stamp = monitor.wait_for(
            lambda topic=topic: monitor.first_status_after(topic, killed, lambda v: peer in _missing(v)),
            timeout=10, what=f"{topic} to report {peer} missing")
        latency[topic] = stamp - killed
    return {"killed": killed, "latency": latency}


def _wait_trials(monitor: Monitor, graph: Graph, at_least: int, timeout: float = 120) -> int:
    def reached():
        if graph.procs["coordinator"].poll() is not None:
            raise AssertionError("the coordinator exited early:\n" + graph.all_logs())
        return trials_done(monitor) >= at_least
    try:
        monitor.wait_for(reached, timeout, f"{at_least} trials")
    except AssertionError:
        topics = ("/coordinator/status", "/world/status", "/robot_0/progress", "/robot_1/progress")
        raise AssertionError(f"no {at_least} trials: " + json.dumps({t: monitor.latest(t) for t in topics})
                             + "\n" + graph.all_logs()) from None
    return trials_done(monitor)


def test_a_killed_learner_is_detected_and_resumes_from_its_checkpoint(tmp_path, isolated, make_graph, make_monitor):
    # epsilon 0.02: ~3,200 trials to the halt (0.1: ~1,200), so that both kills, which the
    # test times by the 1 Hz status, come long before the run could halt.
    sets = [*TINY_RUN, f"epsilon={RESUME_EPSILON}", "checkpoint_interval=10", "resume=true"]
    graph = make_graph(sets, env=isolated)
    monitor = make_monitor()
    latencies = []
    try:
        time.sleep(1.0)
        graph.start_all()
        threshold = 150
        for cycle, victim in enumerate((1, 0)):
            done = _wait_trials(monitor, graph, threshold)
            time.sleep(random.uniform(0.0, 0.5))        # a random moment of the run
            name, peer = f"robot_{victim}/learner", f"robot_{victim}"
            result = _kill_and_measure(graph, monitor, name, peer, ("/coordinator/status", "/world/status"))
            latencies.append(result["latency"])
            killed = result["killed"]
            # While it is missing: the world pauses, the coordinator reports it, nothing halts.
            time.sleep(2.0)
            detected = killed + max(result["latency"].values())
            quiet_from = detected + 0.5
            assert monitor.steps_between(quiet_from, time.monotonic()) == [], "the world did not pause"
            assert not monitor.halts
            assert peer in _missing(monitor.latest("/coordinator/status"))
            assert monitor.latest("/world/status").get("paused") == "True"
            restarted = time.monotonic()
            graph.start(name)
            monitor.wait_for(lambda: monitor.steps_between(restarted, time.monotonic()), 30,
                             "the world to step again")
            log = monitor.wait_for(lambda: "resumed from" in graph.log(name) and graph.log(name), 10,
                                   "the learner to say it resumed")
            resumed_trials = int(re.search(r"resumed from \S+: (\d+) trials", log).group(1))
            assert resumed_trials >= 10, log
            threshold = done + 200
            print(f"cycle {cycle}: killed {peer} after {done} trials, detection "
                  + ", ".join(f"{t.split('/')[1]} {s:.2f} s" for t, s in result["latency"].items())
                  + f", resumed at {resumed_trials} trials")
        code = graph.wait("coordinator", timeout=180)
        assert code == 0, graph.all_logs()
        for name in ("world", "robot_0/learner", "robot_1/learner"):
            assert graph.wait(name, timeout=30) == 0, graph.all_logs()
    finally:
        monitor.close()
        graph.stop()
    for values in latencies:
        for topic, seconds in values.items():
            assert seconds < DETECTION_BOUND_S, (topic, seconds)
    summary = read_summary(graph.out)
    assert summary["halt_reason"] == "all_start_states_solved"
    assert abs(summary["v_pi_start"] - summary["v_star_start"]) <= VALUE_BOUND, summary
    assert summary["reach_probability_pi"] >= 0.99
    coordinator = graph.log("coordinator")
    assert coordinator.count("took over") == 2, coordinator
    assert "Traceback" not in graph.all_logs()


def test_no_halt_is_declared_while_a_learner_is_missing(tmp_path, isolated, make_graph, make_monitor):
    """The wall-time budget runs out while robot 0's learner is dead: the halt waits for it."""
    # The budget (counted from trial 1) must outlast the moment the test sees trial 20 and
    # kills the learner, also when the 1 Hz status reaches the test late: 6 s leaves room.
    budget_s = 6.0
    graph = make_graph([*TINY_GAME, "algorithm=iapq", f"max_wall_time={budget_s}", "resume=true",
                        "deployment_episodes=10"], env=isolated)
    monitor = make_monitor()
    try:
        time.sleep(1.0)
        graph.start_all()
        _wait_trials(monitor, graph, 20)
        seen = time.monotonic()         # trial 1, where the budget starts, was before this
        assert not monitor.halts and graph.procs["coordinator"].poll() is None, (
            "the budget ran out before the learner was killed: the test is too slow", graph.all_logs())
        result = _kill_and_measure(graph, monitor, "robot_0/learner", "robot_0", ("/coordinator/status",))
        # The budget and the coordinator's 5 s grace for a trial that never ends are over.
        time.sleep(max(0.0, seen + budget_s + 5.0 + 1.0 - time.monotonic()))
        assert not monitor.halts, monitor.halts
        assert graph.procs["coordinator"].poll() is None
        assert "robot_0" in _missing(monitor.latest("/coordinator/status"))
        restarted = time.monotonic()
        graph.start("robot_0/learner")
        assert graph.wait("coordinator", timeout=120) == 0, graph.all_logs()
    finally:
        monitor.close()
        graph.stop()
    assert monitor.halts and monitor.halts[0][0] > restarted
    assert read_summary(graph.out)["halt_reason"] == "max_wall_time"
    print(f"robot_0 missing after {result['latency']['/coordinator/status']:.2f} s; halted "
          f"{monitor.halts[0][0] - restarted:.2f} s after it was restarted")


def test_a_restarted_world_continues_the_run(tmp_path, isolated, make_graph, make_monitor):
    graph = make_graph([*TINY_RUN, f"epsilon={RESUME_EPSILON}"], env=isolated)   # the kill long before the halt
    monitor = make_monitor()
    try:
        time.sleep(1.0)
        graph.start_all()
        learner_pids = [graph.procs[f"robot_{j}/learner"].pid for j in (0, 1)]
        done = _wait_trials(monitor, graph, 150)
        before = monitor.wait_for(
            lambda: (lambda v: all(v) and v)([int(monitor.latest(f"/robot_{j}/progress").get("iterations", 0))
                                              for j in (0, 1)]), 10, "the learners' progress")
        result = _kill_and_measure(graph, monitor, "world", "world", ("/coordinator/status",))
        assert result["latency"]["/coordinator/status"] < DETECTION_BOUND_S, result
        time.sleep(1.0)
        assert not monitor.halts
        graph.start("world")
        assert graph.wait("coordinator", timeout=180) == 0, graph.all_logs()
        for name in ("world", "robot_0/learner", "robot_1/learner"):
            assert graph.wait(name, timeout=30) == 0, graph.all_logs()
    finally:
        monitor.close()
        graph.stop()
    print(f"world killed after {done} trials, detected in {result['latency']['/coordinator/status']:.2f} s")
    # The same learner processes learned on: their counts went on from where they were.
    assert [graph.procs[f"robot_{j}/learner"].pid for j in (0, 1)] == learner_pids
    for j in (0, 1):
        after = node_counters(graph.log(f"robot_{j}/learner"))["iterations"]
        assert after > before[j] > 0
    summary = read_summary(graph.out)
    assert summary["halt_reason"] == "all_start_states_solved"
    assert abs(summary["v_pi_start"] - summary["v_star_start"]) <= VALUE_BOUND, summary
    assert "the world restarted" in graph.log("coordinator")
    assert "Traceback" not in graph.all_logs()


@pytest.mark.parametrize("plan", [
    (("robot_0/learner", signal.SIGINT), ("robot_1/learner", signal.SIGTERM), ("world", signal.SIGINT),
     ("coordinator", signal.SIGTERM)),
    (("coordinator", signal.SIGINT), ("world", signal.SIGTERM), ("robot_1/learner", signal.SIGINT),
     ("robot_0/learner", signal.SIGTERM)),
], ids=["learners-first", "coordinator-first"])
def test_sigint_and_sigterm_stop_any_node_cleanly(tmp_path, isolated, plan, make_graph, make_monitor):
    # IAPQ has no stopping rule: the run goes on until the signals.
    graph = make_graph([*TINY_GAME, "algorithm=iapq", "checkpoint_interval=0"], env=isolated)
    monitor = make_monitor()
    times = {}
    try:
        time.sleep(1.0)
        graph.start_all()
        _wait_trials(monitor, graph, 50)
        for name, sig in plan:
            sent = graph.signal(name, sig)
            code = graph.wait(name, timeout=10)
            times[name] = time.monotonic() - sent
            assert code == 0, graph.log(name)
    finally:
        monitor.close()
        graph.stop()
    print("exit after signal: " + ", ".join(f"{n} {s:.2f} s" for n, s in times.items()))
    for name, seconds in times.items():
        assert seconds < SIGNAL_BOUND_S, (name, seconds)
        for trace in ("Traceback", "Exception in", "Error occurred", "Failed to publish"):
            assert trace not in graph.log(name), graph.log(name)
    # Each learner wrote its checkpoint on the way out (checkpoint_interval 0: only then).
    from liapq_ros.core.tables import load_checkpoint

    for j in (0, 1):
        log = graph.log(f"robot_{j}/learner")
        assert "checkpoint saved to" in log, log
        _, meta = load_checkpoint(graph.out / f"robot_{j}_tables.npz")
        assert meta["iterations"] == node_counters(log)["iterations"] > 0
        assert meta["node"]["halted"] is False
    # No halt, no results: the coordinator's streamed trials.csv stayed a temporary, now removed.
    assert sorted(p.name for p in graph.out.iterdir()) == ["robot_0_tables.npz", "robot_1_tables.npz"]


def _catches_sigterm(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) & (1 << (signal.SIGTERM - 1)))
    except OSError:
        pass
    return False


def test_a_signal_at_any_moment_of_start_up_ends_a_node_quietly(tmp_path, isolated_env):
    """Also while Python is still importing rclpy, or ROS is starting: exit 0, no traceback."""
    env = isolated_env()
    game = str(REPO / "config" / "default_game.yaml")
    modules = [("world_node",), ("coordinator_node",), ("learner_node", "-r", "__ns:=/robot_0")]
    results = []
    for k, delay in enumerate([0.0, 0.1, 0.25, 0.4, 0.55, 0.7, 1.0, 1.3]):
        module = modules[k % 3]
        sig = (signal.SIGINT, signal.SIGTERM)[k % 2]
        proc = subprocess.Popen(node_command(*module, "--params-file", game), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
        started = time.monotonic()
        # From the moment the node's own code runs (it catches SIGTERM from then on); before
        # that the interpreter starts and the wheels' bootstrapper re-executes it.
        while not _catches_sigterm(proc.pid) and time.monotonic() - started < 10:
            time.sleep(0.002)
        time.sleep(max(0.0, delay - (time.monotonic() - started)) + random.uniform(0.0, 0.1))
        sent = time.monotonic()
        proc.send_signal(sig)
        try:
            out, err = proc.communicate(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        elapsed = time.monotonic() - sent
        results.append(f"{module[0]} {signal.Signals(sig).name} at {delay:.2f} s: {proc.returncode} in {elapsed:.2f} s")
        assert proc.returncode == 0, (module, delay, err)
        assert elapsed < SIGNAL_BOUND_S
        for trace in ("Traceback", "Exception in", "Error occurred"):
            assert trace not in err + out, (module, delay, err)
    print("; ".join(results))


@pytest.mark.parametrize("sig, expected", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_liapq_launch_stops_the_whole_graph(tmp_path, sig, expected, isolated_env):
    env = isolated_env(PYTHONUNBUFFERED="1")
    launch = subprocess.Popen([sys.executable, "-m", "liapq_ros.cli", "launch", "--out", str(tmp_path / "out"),
                               *set_args([*TINY_GAME, "algorithm=iapq"])],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    pids, lines = {}, []
    deadline = time.monotonic() + 120
    import selectors

    selector = selectors.DefaultSelector()
    selector.register(launch.stderr, selectors.EVENT_READ)
    stepping = False
    while time.monotonic() < deadline and not stepping:
        if selector.select(timeout=1.0):
            line = launch.stderr.readline()
            if not line:
                break
            lines.append(line)
            match = re.match(r"\[launcher\] started (\S+) \(pid (\d+)\)", line)
            if match:
                pids[match.group(1)] = int(match.group(2))
            stepping = "every learner is ready" in line
    assert stepping and len(pids) == 4, "".join(lines)
    time.sleep(1.0)
    sent = time.monotonic()
    launch.send_signal(sig)
    try:
        _, rest = launch.communicate(timeout=30)
    finally:
        if launch.poll() is None:
            launch.kill()
    elapsed = time.monotonic() - sent
    print(f"liapq launch stopped {len(pids)} nodes in {elapsed:.2f} s after {signal.Signals(sig).name}")
    assert launch.returncode == expected, "".join(lines) + rest
    assert elapsed < LAUNCH_STOP_BOUND_S
    assert not [name for name, pid in pids.items() if proc_alive(pid)]
    assert "Traceback" not in rest
    assert "sending SIGKILL" not in rest and "sending SIGTERM" not in rest, rest

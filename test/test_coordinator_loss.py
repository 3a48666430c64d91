"""
Dead peers that never come back: the run ends after a timeout, says why, and keeps its results.

A dead coordinator: the world and the learners notice it, wait ``coordinator_timeout``, save and exit 3.

The coordinator heartbeats on ``/coordinator/heartbeat`` with QoS liveliness, as the other
peers do; a world or learner says it is missing (log, status/progress) within one lease of
its death, and once it has been missing for ``coordinator_timeout`` a learner saves its
tables and both exit with status 3 (docs/reliability.md, "Dead peers"). ``liapq launch``
says which node ended the run and how. A learner (or the world) that never comes back:
the coordinator waits ``peer_timeout``, then halts ``peer_lost``, writes the results so
far and exits 3; the others end at that halt.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from rosgraph_util import REPO, TINY_GAME, set_args, trials_done

pytestmark = pytest.mark.ros

#: The requirement: the loss is noticed within 4 s (a lease of 1.5 s, and the 1 Hz status).
DETECTION_BOUND_S = 4.0
TIMEOUT_S = 5.0
LONG_RUN = [*TINY_GAME, "epsilon=0.02", "checkpoint_interval=0", "deployment_episodes=10"]


def kill_after_50_trials(make_graph, make_monitor, env, setting: str, victim: str):
    """Start the long run's graph with ``setting``, SIGKILL ``victim`` after 50 trials: (graph, monitor, when)."""
    graph = make_graph([*LONG_RUN, setting], env=env)
    monitor = make_monitor()
    time.sleep(1.0)
    graph.start_all()
    monitor.wait_for(lambda: trials_done(monitor) >= 50, 60, "50 trials")
    return graph, monitor, graph.signal(victim, signal.SIGKILL)


def test_the_world_and_the_learners_notice_a_killed_coordinator_then_save_and_exit_3(
        tmp_path, isolated, make_graph, make_monitor):
    graph, monitor, killed = kill_after_50_trials(make_graph, make_monitor, isolated,
                                                  f"coordinator_timeout={TIMEOUT_S}", "coordinator")
    noticed = {}
    for topic, says_missing in (("/world/status", lambda v: "coordinator" in v.get("missing", "")),
                                ("/robot_0/progress", lambda v: v.get("coordinator_missing") == "True"),
                                ("/robot_1/progress", lambda v: v.get("coordinator_missing") == "True")):
        stamp = monitor.wait_for(lambda: monitor.first_status_after(topic, killed, says_missing), 10,
                                 f"{topic} to say the coordinator is missing")
        noticed[topic] = stamp - killed
    ended = {}
    for name in ("world", "robot_0/learner", "robot_1/learner"):
        assert graph.wait(name, timeout=TIMEOUT_S + 10) == 3, graph.all_logs()
        ended[name] = time.monotonic() - killed
    print("noticed after " + ", ".join(f"{t} {s:.2f} s" for t, s in noticed.items())
          + "; exited 3 after " + ", ".join(f"{n} {s:.1f} s" for n, s in ended.items()))
    assert all(seconds < DETECTION_BOUND_S for seconds in noticed.values()), noticed
    assert all(TIMEOUT_S <= seconds < TIMEOUT_S + DETECTION_BOUND_S + 2 for seconds in ended.values()), ended
    for j in (0, 1):
        log = graph.log(f"robot_{j}/learner")
        assert "the coordinator is missing (liveliness lost); waiting 5 s for it" in log, log
        assert "the coordinator has been missing for 5 s (coordinator_timeout): exiting with status 3" in log
        assert "checkpoint saved to" in log and (graph.out / f"robot_{j}_tables.npz").is_file()
    assert "the coordinator is missing" in graph.log("world")
    assert "Traceback" not in graph.all_logs()


def test_liapq_launch_says_the_coordinator_was_killed(tmp_path, isolated_env):
    env = isolated_env()
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "liapq_ros.cli", "launch", "--json", "--out", str(out),
                             *set_args(LONG_RUN)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=REPO)
    lines = []
    try:
        pid = None
        for line in proc.stderr:
            lines.append(line)
            match = re.search(r"\[launcher\] started coordinator \(pid (\d+)\)", line)
            if match:
                pid = int(match.group(1))
            if "every learner is ready: trial 1" in line:
                break
        assert pid is not None, "".join(lines)
        time.sleep(1.0)
        os.kill(pid, signal.SIGKILL)
        _, rest = proc.communicate(timeout=30)
        lines.append(rest)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    stderr = "".join(lines)
    assert proc.returncode == 137, stderr[-3000:]
    line = [text for text in stderr.splitlines() if text.startswith("liapq launch: error:")]
    assert line == [f"liapq launch: error: coordinator exited with status 137 (killed by SIGKILL) before the halt: "
                    f"no summary.json; the learners' last tables are in {out} (go on from them with --set "
                    "resume=true)"], stderr[-3000:]
    print(line[0])
    for name in ("world", "robot_0/learner", "robot_1/learner"):
        assert f"[{name}] " in stderr and re.search(rf"\[{re.escape(name)}\] .*the coordinator is missing", stderr), \
            stderr[-3000:]
    assert "Traceback" not in stderr


def test_a_learner_that_never_comes_back_ends_the_run_after_peer_timeout(tmp_path, isolated, make_graph,
                                                                         make_monitor):
    graph, _, killed = kill_after_50_trials(make_graph, make_monitor, isolated, f"peer_timeout={TIMEOUT_S}",
                                            "robot_1/learner")
    assert graph.wait("coordinator", timeout=TIMEOUT_S + 40) == 3, graph.all_logs()
    ended = time.monotonic() - killed
    codes = {name: graph.wait(name, timeout=15) for name in ("world", "robot_0/learner")}
    log = graph.log("coordinator")
    print(f"robot_1's learner killed: the coordinator ended the run {ended:.1f} s later (peer_timeout {TIMEOUT_S:g}"
          f" s), exit 3; the others {codes}")
    assert codes == {"world": 0, "robot_0/learner": 0}, graph.all_logs()
    assert "robot_1 missing (liveliness lost)" in log, log
    assert "robot_1 missing for 5 s (peer_timeout): the run ends with what it has (halt peer_lost)" in log, log
    assert TIMEOUT_S <= ended < TIMEOUT_S + DETECTION_BOUND_S + 10, ended
    summary = json.loads((graph.out / "summary.json").read_text())
    assert summary["halt_reason"] == "peer_lost" and summary["halted"] is False, summary
    assert summary["final_policies_missing"] == [1], summary
    rows = (graph.out / "trials.csv").read_text().splitlines()
    assert len(rows) - 1 == summary["trials"] >= 50, (len(rows), summary["trials"])
    assert (graph.out / "robot_0_tables.npz").is_file()
    assert "Traceback" not in graph.all_logs()

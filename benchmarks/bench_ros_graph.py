#!/usr/bin/env python3
"""
ROS-graph rounds per second against a bare rclpy lock-step loop, measured in one run.

The graph: `liapq launch` (world, two learners, coordinator as separate processes) on the
paper scenario (config/paper_p099.yaml), no deployment episodes. Two runs:

* a trial budget (``--trials``, IAPQ by default), so it steps steadily: steps/s and
  rounds/s from trial 1 to the halt;
* with ``--to-halt``, the paper scenario as configured (LIAPQ, epsilon 0.1) until it halts
  by itself: its time to halt against the time the bare loop would need for its rounds.

A round is one exchange of the lock step: an observation the world sends and every
learner's answer, or, once per trial, the learners' reports and the coordinator's
command. Rounds = the observations the world sent (its ``steps_published``, step 0s
included where a protocol sends them) + the trials (the world's last trial number): the
protocol's own count, read from the world's exit counters. The bare loop
(bench_ros_lockstep_baseline.py): the same topology and message sizes (16 doubles out, 5
integers back per learner) with no learning and the same executor
(rclpy.experimental.EventsExecutor), measured before and after the graph runs (the mean
is the baseline: a loaded machine drifts); ``--single`` adds the SingleThreadedExecutor for
reference. Printed as ratios; the targets (issue 15): graph / bare >= 0.8 in rounds, and
the time to halt within 1.5 x its rounds / the bare loop's rounds per second.

On a machine others load, wall-clock rates say more about the load than about the graph;
the CPU time the processes used per round (user + system of every process of the run,
start-up and teardown included) depends much less on it and is printed beside them.

    python benchmarks/bench_ros_graph.py [--trials 1500] [--algorithm iapq] [--baseline-seconds 10]
                                         [--to-halt] [--single] [--set NAME=VALUE ...] [--json]

Run it on an otherwise idle machine: both sides share the two cores with anything else.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from bench_ros_lockstep_baseline import measure_lockstep  # noqa: E402


def node_counters(stderr: str, node: str) -> dict:
    """Return the ``counters {...}`` line node ``node`` logged at its exit (``liapq launch`` prefixes its lines)."""
    prefix = f"[{node}] "
    for line in reversed(stderr.splitlines()):
        if line.startswith(prefix) and "counters {" in line:
            return json.loads(line[line.index("counters {") + len("counters "):])
    raise RuntimeError(f"no counters line of {node} in the launch output:\n{stderr[-3000:]}")


def children_cpu_s() -> float:
    """Return the CPU seconds (user + system) of every finished child process so far (and theirs)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def measure_bare(kind: str, seconds: float, domain_id: int) -> dict:
    """Measure the bare lock-step loop; its rounds/s and the CPU its processes used per round."""
    cpu = children_cpu_s()
    result = measure_lockstep(kind, duration_s=seconds, n_learners=2, domain_id=domain_id, payload_len=16,
                              action_len=5)
    cpu = children_cpu_s() - cpu
    # Every round of the process's life: those measured and those of the warm-up and the ends.
    rounds = result["rounds"] * (1 + 0.5 / seconds)
    return {"rounds_per_s": result["rounds_per_s"], "cpu_us_per_round": 1e6 * cpu / rounds}


def measure_graph(domain_id: int, *settings: str) -> dict:
    """Run ``liapq launch`` on the paper scenario with ``settings`` (``name=value``); its rates and rounds."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    with tempfile.TemporaryDirectory(prefix="bench-ros-graph-") as out:
        cmd = [sys.executable, "-m", "liapq_ros.cli", "launch", "--json", "--out", out,
               "--params-file", str(REPO / "config" / "paper_p099.yaml"), "--set", "deployment_episodes=0"]
        for setting in settings:
            cmd += ["--set", setting]
        cpu = children_cpu_s()
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
        cpu = children_cpu_s() - cpu
        if done.returncode != 0:
            raise RuntimeError(f"liapq launch failed ({done.returncode}):\n{done.stderr[-3000:]}")
        summary = json.loads(done.stdout.strip().splitlines()[-1])
    world = node_counters(done.stderr, "world")
    rounds = world["steps_published"] + world["trial"]
    return {"settings": list(settings), "halt_reason": summary["halt_reason"], "iterations": summary["iterations"],
            "trials": world["trial"], "observations": world["steps_published"], "resent": world["resent"],
            "rounds": rounds, "wall_s": summary["wall_s"], "steps_per_s": summary["iterations"] / summary["wall_s"],
            "rounds_per_s": rounds / summary["wall_s"], "cpu_us_per_round": 1e6 * cpu / rounds}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--trials", type=int, default=1500, help="trial budget of the steady run")
    parser.add_argument("--algorithm", default="iapq", choices=("iapq", "liapq", "apq"),
                        help="algorithm of the steady run")
    parser.add_argument("--baseline-seconds", type=float, default=10.0, help="each bare-loop measurement")
    parser.add_argument("--to-halt", action="store_true", help="also the paper scenario (LIAPQ) until it halts")
    parser.add_argument("--single", action="store_true", help="also the bare loop with the SingleThreadedExecutor")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a parameter of both graph runs (repeatable), e.g. checkpoint_interval=100")
    parser.add_argument("--json", action="store_true", help="print one JSON object as well")
    args = parser.parse_args(argv)
    domain = random.SystemRandom().randint(1, 200)

    def bare(kind: str = "events") -> dict:
        return measure_bare(kind, args.baseline_seconds, domain)

    results: dict = {"bare_before": bare()}
    if args.single:
        results["bare_single"] = bare("single")
    steady_settings = [*args.set, f"algorithm={args.algorithm}", f"max_trials={args.trials}"]
    results["steady"] = steady = measure_graph(domain, *steady_settings)
    if args.to_halt:
        results["to_halt"] = measure_graph(domain, *args.set)
    results["bare_after"] = bare()
    before, after = results["bare_before"], results["bare_after"]
    base = results["bare"] = (before["rounds_per_s"] + after["rounds_per_s"]) / 2
    base_cpu = results["bare_cpu_us_per_round"] = (before["cpu_us_per_round"] + after["cpu_us_per_round"]) / 2

    print(f"bare lock-step loop, EventsExecutor: {before['rounds_per_s']:.0f} rounds/s before the graph, "
          f"{after['rounds_per_s']:.0f} after; mean {base:.0f}; CPU {base_cpu:.0f} us per round")
    if args.single:
        print(f"bare lock-step loop, SingleThreadedExecutor: {results['bare_single']['rounds_per_s']:.0f} rounds/s")
    print(f"graph, {args.algorithm}, paper p=0.99, {steady['trials']} trials: {steady['steps_per_s']:.0f} steps/s, "
          f"{steady['rounds_per_s']:.0f} rounds/s ({steady['iterations']} steps, {steady['rounds']} rounds in "
          f"{steady['wall_s']:.1f} s, {steady['resent']} resent); CPU {steady['cpu_us_per_round']:.0f} us per round")
    print(f"{'ratio graph rounds/s / bare rounds/s:':52s} {steady['rounds_per_s'] / base:.2f}   (target >= 0.8)")
    print(f"{'ratio graph steps/s / bare rounds/s:':52s} {steady['steps_per_s'] / base:.2f}")
    print(f"{'ratio bare CPU per round / graph CPU per round:':52s} {base_cpu / steady['cpu_us_per_round']:.2f}")
    if args.to_halt:
        halt = results["to_halt"]
        ideal = halt["rounds"] / base
        print(f"paper scenario (liapq, eps 0.1) to its halt ({halt['halt_reason']}): {halt['wall_s']:.1f} s, "
              f"{halt['iterations']} steps, {halt['trials']} trials, {halt['rounds']} rounds "
              f"({halt['rounds_per_s']:.0f} rounds/s, {halt['resent']} resent)")
        print(f"{'its rounds / bare rounds/s:':52s} {ideal:.1f} s")
        print(f"{'ratio time to halt / (its rounds / bare rounds/s):':52s} {halt['wall_s'] / ideal:.2f}   "
              "(target <= 1.5)")
        print(f"{'its CPU per round; bare CPU per round / its:':52s} {halt['cpu_us_per_round']:.0f} us; "
              f"{base_cpu / halt['cpu_us_per_round']:.2f}")
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())

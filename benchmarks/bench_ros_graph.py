#!/usr/bin/env python3
"""
ROS-graph steps per second against a bare rclpy lock-step loop, measured in one run.

The graph: `liapq launch` (world, two learners, coordinator as separate processes) on the
paper scenario (config/paper_p099.yaml) with a trial budget, so it steps steadily; its
rate is the coordinator's learning iterations (joint steps) divided by the wall time from
trial 1 to the halt. The baseline: the same topology and message sizes (16 doubles out,
5 integers back per learner) with no learning, from bench_ros_lockstep_baseline.py, with
the same executor (rclpy.experimental.EventsExecutor) and, for reference, the
SingleThreadedExecutor. Printed as ratios; the target is graph / bare >= 0.7.

    python benchmarks/bench_ros_graph.py [--trials 1500] [--algorithm iapq] [--baseline-seconds 10]

Run it on an otherwise idle machine: both sides share the two cores with anything else.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

from bench_ros_lockstep_baseline import measure_lockstep  # noqa: E402


def measure_graph(trials: int, algorithm: str, domain_id: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    with tempfile.TemporaryDirectory(prefix="bench-ros-graph-") as out:
        cmd = [sys.executable, "-m", "liapq_ros.cli", "launch", "--json", "--out", out,
               "--params-file", str(REPO / "config" / "paper_p099.yaml"),
               "--set", f"algorithm={algorithm}", "--set", f"max_trials={trials}"]
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
        if done.returncode != 0:
            raise RuntimeError(f"liapq launch failed ({done.returncode}):\n{done.stderr[-3000:]}")
        summary = json.loads(done.stdout.strip().splitlines()[-1])
    return {"iterations": summary["iterations"], "trials": summary["trials"], "wall_s": summary["wall_s"],
            "steps_per_s": summary["iterations"] / summary["wall_s"],
            # every trial adds a start observation and a report round to the lock-step traffic
            "rounds_per_s": (summary["iterations"] + 2 * summary["trials"]) / summary["wall_s"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--trials", type=int, default=1500, help="trial budget of the graph run")
    parser.add_argument("--algorithm", default="iapq", choices=("iapq", "liapq", "apq"))
    parser.add_argument("--baseline-seconds", type=float, default=10.0)
    args = parser.parse_args(argv)
    domain = random.SystemRandom().randint(1, 200)
    events = measure_lockstep("events", duration_s=args.baseline_seconds, n_learners=2, domain_id=domain,
                              payload_len=16, action_len=5)
    single = measure_lockstep("single", duration_s=args.baseline_seconds, n_learners=2, domain_id=domain,
                              payload_len=16, action_len=5)
    graph = measure_graph(args.trials, args.algorithm, domain)
    print(f"bare lock-step loop, EventsExecutor:          {events['rounds_per_s']:8.0f} rounds/s")
    print(f"bare lock-step loop, SingleThreadedExecutor:  {single['rounds_per_s']:8.0f} rounds/s")
    print(f"liapq graph ({args.algorithm}, paper p=0.99, {graph['trials']} trials): "
          f"{graph['steps_per_s']:8.0f} steps/s, {graph['rounds_per_s']:.0f} rounds/s "
          f"({graph['iterations']} steps in {graph['wall_s']:.1f} s)")
    ratios = [("steps/s", "EventsExecutor", graph["steps_per_s"] / events["rounds_per_s"]),
              ("rounds/s", "EventsExecutor", graph["rounds_per_s"] / events["rounds_per_s"]),
              ("steps/s", "SingleThreadedExecutor", graph["steps_per_s"] / single["rounds_per_s"])]
    for what, executor, ratio in ratios:
        print(f"{f'ratio graph {what} / bare {executor} rounds/s:':60s} {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

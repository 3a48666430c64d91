#!/usr/bin/env python3
"""
Soak benchmark (not a test): the paper scenario over ROS for N minutes.

    python benchmarks/bench_soak.py                  # 10 minutes
    python benchmarks/bench_soak.py --minutes 2 --sample 10
    python benchmarks/bench_soak.py --params-file config/paper_p08.yaml --json
    python benchmarks/bench_soak.py --set epsilon=0.01   # one run that learns for ~13 minutes

Runs ``liapq launch`` on ``config/paper_p099.yaml`` (plus the robot and coordinator
files) with ``max_wall_time`` set to what is left of the N minutes. A LIAPQ run that halts
by itself before that is followed by the next seed, until the time is up. Every
``--sample`` seconds it prints the world's learning iterations, the steps per second over
the last interval, the trials, each learner's known states, and the resident memory
(``VmRSS`` of ``/proc/<pid>/status``) of every node. At the end of each run it checks
that no step was lost or repeated: the world's iterations, every learner's iterations and
the coordinator's must be the same number, and equal to the sum of the trial lengths in
``trials.csv`` (no trial is aborted in a run without crashes). It also prints how much
each learner's resident memory grew per new known state, and the coordinator's per trial
(it keeps one record per trial for ``trials.csv``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config"
NODES = ("world", "robot_0/learner", "robot_1/learner", "coordinator")


def rss_kib(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class StatusMonitor:
    """Latest /world/status, /robot_j/progress and /coordinator/status values."""

    def __init__(self):
        from diagnostic_msgs.msg import DiagnosticStatus

        sys.path.insert(0, str(REPO))
        from liapq_ros.nodes.topics import MONITOR_QOS
        from liapq_ros.observer import BackgroundNode

        self.observer = BackgroundNode("soak_monitor")
        self.latest: dict[str, dict] = {}
        for topic in ("/world/status", "/coordinator/status", "/robot_0/progress", "/robot_1/progress"):
            self.observer.node.create_subscription(
                DiagnosticStatus, topic,
                lambda msg, topic=topic: self.latest.__setitem__(topic, {kv.key: kv.value for kv in msg.values}),
                MONITOR_QOS)
        self.observer.start()

    def value(self, topic: str, key: str, default=0):
        return self.latest.get(topic, {}).get(key, default)

    def close(self):
        self.observer.close()


def counters(log_lines: list[str], node: str) -> dict:
    prefix = f"[{node}] "
    for line in reversed(log_lines):
        if line.startswith(prefix) and "counters {" in line:
            return json.loads(line[line.index("counters {") + len("counters "):])
    return {}


def run_once(args, seed: int, seconds: float, monitor: StatusMonitor, env: dict, t0: float) -> dict:
    out = Path(tempfile.mkdtemp(prefix="liapq-soak-"))
    files = args.params_file or [str(CONFIG / "paper_p099.yaml"), str(CONFIG / "robot_0.yaml"),
                                 str(CONFIG / "robot_1.yaml"), str(CONFIG / "coordinator.yaml")]
    command = [sys.executable, "-m", "liapq_ros.cli", "launch", "--out", str(out)]
    for f in files:
        command += ["--params-file", f]
    for assignment in [*args.set, f"seed={seed}", f"max_wall_time={max(seconds, 1.0):.1f}", "max_trials=0"]:
        command += ["--set", assignment]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    lines: list[str] = []
    pids: dict[str, int] = {}

    def pump():
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            match = re.match(r"\[launcher\] started (\S+) \(pid (\d+)\)", line)
            if match:
                pids[match.group(1)] = int(match.group(2))

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    samples = []
    last_t, last_iter = None, None
    while proc.poll() is None:
        time.sleep(args.sample)
        if proc.poll() is not None:
            break
        now = time.monotonic()
        iterations = int(monitor.value("/world/status", "iterations"))
        rate = None if last_t is None else (iterations - last_iter) / (now - last_t)
        last_t, last_iter = now, iterations
        rss = {name: rss_kib(pid) for name, pid in pids.items()}
        sample = {"t_s": round(now - t0, 1), "iterations": iterations,
                  "steps_per_s": None if rate is None else round(rate, 1),
                  "trials": int(monitor.value("/coordinator/status", "trials_done")),
                  "known_states": [int(monitor.value(f"/robot_{j}/progress", "known_states")) for j in (0, 1)],
                  "rss_mib": {name: round(v / 1024, 1) for name, v in rss.items() if v is not None}}
        samples.append(sample)
        if not args.json:
            rss_text = " ".join(f"{n.split('/')[0]}={v:.1f}" for n, v in sample["rss_mib"].items())
            print(f"{sample['t_s']:7.1f} s  iter {iterations:8d}  "
                  f"{'' if rate is None else f'{rate:7.1f}'} steps/s  trials {sample['trials']:6d}  "
                  f"states {sample['known_states']}  RSS MiB {rss_text}", flush=True)
    proc.wait()
    reader.join(timeout=5)
    node_counters = {name: counters(lines, name) for name in NODES}
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    rows = []
    if (out / "trials.csv").exists():
        with open(out / "trials.csv", newline="") as handle:
            rows = list(csv.DictReader(handle))
    world_iter = node_counters["world"].get("iterations")
    learner_iter = [node_counters[f"robot_{j}/learner"].get("iterations") for j in (0, 1)]
    coordinator_iter = node_counters["coordinator"].get("iterations")
    lengths = sum(int(r["length"]) for r in rows)
    return {
        "seed": seed, "exit_code": proc.returncode, "halt_reason": summary.get("halt_reason"),
        "trials": summary.get("trials"), "iterations": summary.get("iterations"), "wall_s": summary.get("wall_s"),
        "v_pi_start": summary.get("v_pi_start"), "v_star_start": summary.get("v_star_start"),
        "world_iterations": world_iter, "learner_iterations": learner_iter,
        "coordinator_iterations": coordinator_iter, "sum_of_trial_lengths": lengths,
        "steps_published": node_counters["world"].get("steps_published"),
        "resent": {name: c.get("resent") for name, c in node_counters.items() if "resent" in c},
        "dropped": {name: [c.get("dropped_malformed"), c.get("dropped_out_of_protocol")]
                    for name, c in node_counters.items()},
        "aborted_trials": {name: c.get("aborted_trials") for name, c in node_counters.items()},
        "lost_or_repeated_steps": not (world_iter == coordinator_iter == lengths
                                       and all(i == world_iter for i in learner_iter)),
        "samples": samples, "out": str(out),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sample", type=float, default=10.0, help="seconds between samples (default 10)")
    parser.add_argument("--params-file", action="append", default=[])
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--domain-id", type=int, default=None)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(args.domain_id if args.domain_id is not None else random.randint(201, 232))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONUNBUFFERED"] = "1"
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    monitor = StatusMonitor()
    t0 = time.monotonic()
    budget = args.minutes * 60.0
    runs = []
    seed = args.seed
    try:
        while time.monotonic() - t0 < budget - 5.0:
            left = budget - (time.monotonic() - t0)
            if not args.json:
                print(f"--- run {len(runs) + 1}: seed {seed}, up to {left:.0f} s", flush=True)
            runs.append(run_once(args, seed, left, monitor, env, t0))
            seed += 1
    finally:
        monitor.close()
    report = {"minutes": args.minutes, "runs": runs}
    if args.json:
        print(json.dumps(report))
        return 0 if all(not r["lost_or_repeated_steps"] and r["exit_code"] == 0 for r in runs) else 1
    for i, run in enumerate(runs, 1):
        rates = [s["steps_per_s"] for s in run["samples"] if s["steps_per_s"] is not None]
        print(f"\nrun {i} (seed {run['seed']}): exit {run['exit_code']}, {run['halt_reason']}, {run['trials']} trials, "
              f"{run['iterations']} iterations in {run['wall_s']:.0f} s" if run["wall_s"] else f"\nrun {i}: {run}")
        if rates:
            print(f"  steps/s: mean {sum(rates) / len(rates):.0f}, min {min(rates):.0f}, max {max(rates):.0f}")
        first, last = run["samples"][0] if run["samples"] else {}, run["samples"][-1] if run["samples"] else {}
        for name in NODES:
            series = [s["rss_mib"].get(name) for s in run["samples"] if s["rss_mib"].get(name) is not None]
            if series:
                print(f"  RSS {name:16s}: first {series[0]:.1f} MiB, last {series[-1]:.1f} MiB, "
                      f"max {max(series):.1f} MiB")
        if first and last:
            print(f"  known states: {first['known_states']} -> {last['known_states']}")
            # Growth against what grows: a learner's known states, the coordinator's trials.
            for j in (0, 1):
                name = f"robot_{j}/learner"
                new_states = last["known_states"][j] - first["known_states"][j]
                if name in first["rss_mib"] and name in last["rss_mib"] and new_states > 0:
                    grown = (last["rss_mib"][name] - first["rss_mib"][name]) * 1024
                    print(f"  {name}: {grown / new_states:.1f} KiB of RSS per new known state")
            new_trials = last["trials"] - first["trials"]
            if "coordinator" in first["rss_mib"] and "coordinator" in last["rss_mib"] and new_trials > 0:
                grown = (last["rss_mib"]["coordinator"] - first["rss_mib"]["coordinator"]) * 1024
                print(f"  coordinator: {grown / new_trials:.2f} KiB of RSS per trial")
        print(f"  world iterations {run['world_iterations']}, learners {run['learner_iterations']}, coordinator "
              f"{run['coordinator_iterations']}, sum of trial lengths {run['sum_of_trial_lengths']}: "
              + ("LOST OR REPEATED STEPS" if run["lost_or_repeated_steps"] else "no step lost or repeated"))
        print(f"  resent {run['resent']}, dropped (malformed, out of protocol) {run['dropped']}, "
              f"aborted {run['aborted_trials']}")
    return 0 if all(not r["lost_or_repeated_steps"] and r["exit_code"] == 0 for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())

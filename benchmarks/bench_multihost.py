#!/usr/bin/env python3
"""
Steps per second of the graph across hosts, with packet loss, against the graph on one host.

Across hosts: every node in a network namespace of its own on one bridge
(liapq_ros.multihost, ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET), with each loss level on
every host's link. One host: ``liapq launch`` on this machine (loopback). Both run the
default scenario (config/default_game.yaml, seed 1) to its halt (or a trial budget), so
every run makes the same steps; the rate is the coordinator's learning iterations over
the wall time from trial 1 to the halt. Each run is checked against ``liapq train`` (the
same trials.csv). The runs of one repeat go one after the other (one host, then each loss
level) and repeats interleave, so a change of the machine's load hits every level alike.

    sudo python benchmarks/bench_multihost.py [--repeats 2] [--losses 0,0.05,0.2] [--max-trials N]
    sudo python benchmarks/bench_multihost.py --heartbeat-ms 5         # another repair period
    sudo python benchmarks/bench_multihost.py --untuned --max-trials 60 --losses 0,0.05   # Fast DDS's defaults

Root is needed (network namespaces); iptables for the loss.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))

from liapq_ros.launcher import run_graph  # noqa: E402
from liapq_ros.multihost import (VirtualNetwork, cleanup_leftovers, discovery_environment, graph_on_hosts,  # noqa: E402
                                 machine_commands, missing_tools)

CONFIG = REPO / "config"
GAME = CONFIG / "default_game.yaml"
ROBOTS = [CONFIG / "robot_0.yaml", CONFIG / "robot_1.yaml"]
COORDINATOR = CONFIG / "coordinator.yaml"


def base_env(profile: Path | None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS", "FASTRTPS_DEFAULT_PROFILES_FILE"):
        env.pop(key, None)
    if profile is not None:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    return env


def read_rows(out: Path) -> str:
    return (out / "trials.csv").read_text()


def in_process(out: Path, max_trials: int) -> dict:
    cmd = [sys.executable, "-m", "liapq_ros.cli", "train", "--json", "--out", str(out)]
    for f in (GAME, *ROBOTS):
        cmd += ["--params-file", str(f)]
    if max_trials:
        cmd += ["--set", f"max_trials={max_trials}"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    return json.loads(done.stdout.strip().splitlines()[-1])


def one_host(out: Path, max_trials: int, domain: int, profile: Path | None, timeout: float) -> dict:
    env = base_env(profile)
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    cmd = [sys.executable, "-m", "liapq_ros.cli", "launch", "--json", "--out", str(out)]
    for f in (GAME, *ROBOTS, COORDINATOR):
        cmd += ["--params-file", str(f)]
    if max_trials:
        cmd += ["--set", f"max_trials={max_trials}"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"liapq launch failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def across_hosts(out: Path, max_trials: int, loss: float, domain: int, profile: Path | None,
                 timeout: float) -> tuple[dict, dict]:
    params = [f"output_dir:={out}"] + ([f"max_trials:={max_trials}"] if max_trials else [])
    commands = machine_commands([str(GAME)], 2, robot_files=[str(f) for f in ROBOTS],
                                coordinator_files=[] if max_trials else [str(COORDINATOR)],
                                coordinator_params=params)
    log = io.StringIO()
    with VirtualNetwork() as network:
        env = base_env(profile)
        env.update(discovery_environment("subnet", domain))
        if loss:
            network.set_loss(loss)
        network.count_udp()
        code = run_graph(graph_on_hosts(network, commands), env, wait_for="coordinator", timeout=timeout,
                         cwd=str(REPO), stdout=log, stderr=log)
        packets = {name: {"received": network.udp_received(name), "dropped": network.dropped(name)["loss"]}
                   for name in network.hosts}
    if code != 0 or not (out / "summary.json").is_file():
        raise RuntimeError(f"graph across hosts failed ({code}) at loss {loss}:\n{log.getvalue()[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    resent = {}
    for line in log.getvalue().splitlines():
        if "counters {" in line:
            node = line.split("]", 1)[0].lstrip("[")
            resent[node] = json.loads(line[line.index("counters {") + len("counters "):]).get("resent", 0)
    return summary, {"packets": packets, "resent": resent}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--losses", default="0,0.05,0.2", help="comma-separated loss probabilities")
    parser.add_argument("--max-trials", type=int, default=0, help="trial budget (0: to the halt)")
    parser.add_argument("--heartbeat-ms", type=float, default=None,
                        help="writers' heartbeat period to try instead of the nodes' (ms)")
    parser.add_argument("--untuned", action="store_true",
                        help="Fast DDS's own repair timing (heartbeat 3 s, 5 ms response delays)")
    parser.add_argument("--timeout", type=float, default=900.0, help="per run, seconds")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    reasons = missing_tools(faults=True)
    if reasons:
        print("bench_multihost: " + "; ".join(reasons), file=sys.stderr)
        return 2
    cleanup_leftovers()
    losses = [float(x) for x in args.losses.split(",")]
    from liapq_ros.nodes.dds import HEARTBEAT_PERIOD_NS, fastdds_profile

    scratch = Path(tempfile.mkdtemp(prefix="bench-multihost-"))
    profile = None
    heartbeat_ns = HEARTBEAT_PERIOD_NS
    if args.untuned or args.heartbeat_ms is not None:
        heartbeat_ns = None if args.untuned else int(args.heartbeat_ms * 1e6)
        profile = scratch / "profile.xml"
        profile.write_text(fastdds_profile(heartbeat_ns))
    reference = in_process(scratch / "in_process", args.max_trials)
    reference_rows = read_rows(scratch / "in_process")
    domain = random.SystemRandom().randint(1, 200)
    runs: list[dict] = []
    for repeat in range(args.repeats):
        for level in ["one host", *losses]:
            out = scratch / f"r{repeat}_{str(level).replace(' ', '_')}"
            started = time.monotonic()
            if level == "one host":
                summary, extra = one_host(out, args.max_trials, domain, profile, args.timeout), {}
            else:
                summary, extra = across_hosts(out, args.max_trials, level, domain, profile, args.timeout)
            same = (read_rows(out) == reference_rows and summary["iterations"] == reference["iterations"])
            run = {"repeat": repeat, "level": level, "trials": summary["trials"],
                   "iterations": summary["iterations"], "wall_s": summary["wall_s"],
                   "steps_per_s": summary["iterations"] / summary["wall_s"], "same_as_in_process": same,
                   "elapsed_s": time.monotonic() - started, **extra}
            runs.append(run)
            if not args.json:
                where = level if level == "one host" else f"hosts, loss {level:.0%}"
                print(f"repeat {repeat} {where:>16}: {run['steps_per_s']:7.0f} steps/s ({run['iterations']} steps, "
                      f"{run['trials']} trials in {run['wall_s']:.1f} s), same as liapq train: {same}", flush=True)
    table = {}
    for level in ["one host", *losses]:
        rates = [r["steps_per_s"] for r in runs if r["level"] == level]
        table[str(level)] = {"steps_per_s": rates, "median": statistics.median(rates)}
    ratios = {}
    for level in losses:
        ratios[str(level)] = {
            "vs_one_host": [h["steps_per_s"] / o["steps_per_s"] for h, o in zip(
                [r for r in runs if r["level"] == level], [r for r in runs if r["level"] == "one host"])],
        }
        if 0.0 in losses:
            ratios[str(level)]["vs_clean_links"] = [h["steps_per_s"] / c["steps_per_s"] for h, c in zip(
                [r for r in runs if r["level"] == level], [r for r in runs if r["level"] == 0.0])]
    result = {"heartbeat_period_ns": heartbeat_ns, "max_trials": args.max_trials,
              "in_process": {"trials": reference["trials"], "iterations": reference["iterations"]},
              "rates": table, "ratios": ratios, "runs": runs,
              "load_average": os.getloadavg()}
    if args.json:
        print(json.dumps(result))
        return 0
    hb = "Fast DDS defaults" if heartbeat_ns is None else f"heartbeat {heartbeat_ns / 1e6:g} ms"
    print(f"\n{hb}; in-process run: {reference['trials']} trials, {reference['iterations']} iterations")
    for level, ratio in ratios.items():
        text = ", ".join(f"{x:.2f}" for x in ratio["vs_one_host"])
        line = f"loss {float(level):4.0%}: steps/s across hosts / one host = {text}"
        if "vs_clean_links" in ratio:
            line += "; / clean links = " + ", ".join(f"{x:.2f}" for x in ratio["vs_clean_links"])
        print(line)
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    return 0 if all(r["same_as_in_process"] for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""
How often a world restarted soon after a SIGKILL comes up deaf (docs/reliability.md).

A 3 x 3 two-robot graph (the test suite's ``TINY_GAME``, epsilon 1e-5 so that it never
halts) runs on a ROS domain of its own. ``--kills`` times: wait until 30 more trials are
done, wait a random 0-1 s, SIGKILL the world, wait a random ``--delay`` seconds
(``MIN,MAX``), start it again. A restart after which 30 trials do not follow within 30 s
is a *stall*; the stalled world is then stopped with SIGINT and started again after 1 s
(up to 3 times) to see whether that recovers it.

Usage::

    python benchmarks/bench_restart_after_crash.py [--kills 40] [--delay 0,4] [--seed 1]

Prints one line per stall and a JSON summary (restarts, stalls, recoveries).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))

from rosgraph_util import TINY_GAME, Graph, Monitor, isolated_env, trials_done  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=40)
    parser.add_argument("--delay", default="0,4", help="MIN,MAX seconds between the kill and the restart")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    low, high = (float(x) for x in args.delay.split(","))
    rng = random.Random(args.seed)
    env = isolated_env()
    os.environ.update(env)          # the monitor's node joins the graph's domain
    graph = Graph(tempfile.mkdtemp(prefix="restart_after_crash_"), [*TINY_GAME, "epsilon=0.00001"], env=env)
    monitor = Monitor()

    def progressed(trials: int, timeout: float) -> bool:
        base, started = trials_done(monitor), time.monotonic()
        while time.monotonic() - started < timeout:
            if trials_done(monitor) >= base + trials:
                return True
            time.sleep(0.05)
        return False

    restarts = stalls = recovered = 0
    try:
        time.sleep(1.0)
        graph.start_all()
        if not progressed(30, 60):
            raise SystemExit("the graph did not start:\n" + graph.all_logs())
        for kill in range(args.kills):
            time.sleep(rng.uniform(0.0, 1.0))
            graph.signal("world", signal.SIGKILL)
            graph.wait("world", 10)
            time.sleep(rng.uniform(low, high))
            graph.start("world")
            restarts += 1
            if progressed(30, 30):
                continue
            stalls += 1
            run = monitor.latest("/world/status").get("run")
            print(f"restart {kill + 1}: stalled (the world's run: {run})", flush=True)
            for attempt in range(3):
                graph.signal("world", signal.SIGINT)
                graph.wait("world", 10)
                time.sleep(1.0)
                graph.start("world")
                if progressed(30, 30):
                    recovered += 1
                    print(f"  stopped and started again: recovered (attempt {attempt + 1})", flush=True)
                    break
            else:
                print("  stopped and started again 3 times: still stalled", flush=True)
                break
    finally:
        monitor.close()
        graph.stop()
    print(json.dumps({"delay_s": [low, high], "restarts": restarts, "stalls": stalls, "recovered": recovered}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

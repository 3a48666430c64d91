#!/usr/bin/env python3
"""
Speed and memory of the in-process engine (``liapq_ros.core``), against baselines.

Run from the repository root::

    python benchmarks/bench_core.py                  # a few minutes
    python benchmarks/bench_core.py --quick          # about a minute
    python benchmarks/bench_core.py --baseline REF   # the old engine of another commit (default below)
    python benchmarks/bench_core.py --baseline none  # no old engine

What it measures, for IAPQ and LIAPQ (the paper's parameters, seed 1, the default labeling rule,
the paper's adaptive play: ``coordination = adaptive_play``, see :data:`COORDINATION`):

* ``paper-2``: the paper scenario, 8 x 8, robot 0 (0,0)->(7,4), robot 1 (7,0)->(0,4),
  p = 0.99 (SPEC section 1).
* ``paper-3``: the same with a third robot from (0,7) to (7,7): it crosses the top row
  while the other two cross each other below it, so all three meet on the way. 64^3 =
  262,144 joint states and 64 joint actions.

For each: learning iterations (joint steps learned from) per second of the trial loop of
``Engine.run`` (driven directly, without the final exact evaluation of the policy), and
the memory of the learners' state records per visited joint state: the bytes that
tracemalloc counts for a deep copy of every learner's ``records`` divided by the number
of records (shared read-only arrays counted once), with ``len(records)`` per learner.

Times are CPU times (``time.process_time``), so that time spent waiting for the CPU on a
loaded machine does not count; every speed is the best of ``--repeat`` runs. Two
baselines, each measured in the same run on the same machine:

* Old engine: the same runs with the ``liapq_ros`` package of commit ``--baseline``
  (default :data:`BASELINE_COMMIT`, the engine before the speed work of issue 15),
  extracted with ``git archive`` into a temporary directory. Each run, old or new, is
  a fresh child process of this script (``--child``), the two alternating, so both see
  the same machine; ``new/old`` is the ratio of their iterations/s, and ``same run``
  says whether both made the same run (``fingerprint_core.fingerprint`` of the engine:
  trial records, every table, the generators' states).
* Tabular Q-learning: a minimal pure-Python tabular Q-learning loop on the same game
  (one centralized agent choosing the joint action, Q-values in a dict of lists,
  epsilon-greedy, the game's pure-Python ``GridGame.outcome`` for the moves and
  ``random.Random`` for the draws) for the same number of steps, in this process right
  after the engine. ``ratio`` = engine iterations/s / baseline steps/s. The engine does
  much more per step (n learners, each with adaptive play, joint-action Q-values and
  labeling), so the ratio is below 1.

Finally, the 10 x 10 check: three robots on a 10 x 10 grid (10^6 joint states, 64 joint
actions) run LIAPQ for a few hundred trials under tracemalloc, which reports the peak
traced memory and the largest single allocation (a dense table would be a block of
10^6 x 64 values).
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import os
import random
import subprocess
import sys
import tarfile
import tempfile
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
#: A child run (--child) imports liapq_ros from the directory in this variable.
ENGINE_ROOT = "BENCH_CORE_ENGINE_ROOT"
if __package__ in (None, ""):
    sys.path.insert(0, os.environ.get(ENGINE_ROOT) or str(REPO))

from liapq_ros.core.engine import Engine, RunConfig  # noqa: E402
from liapq_ros.core.game import NUM_ACTIONS, GridGame  # noqa: E402
from liapq_ros.core.learner import LearnerConfig  # noqa: E402
from liapq_ros.core.referee import Budget  # noqa: E402

SEED = 1
#: The old engine of the speed comparison: the commit the work of issue 15 (in-process part) started from.
BASELINE_COMMIT = "53e0100c5c901391bdadb3fa6be9617a7b9331a3"
#: The speed target of issue 15: new / old iterations per second.
TARGET_SPEEDUP = 2.0
PAPER_2 = GridGame(8, 8, ((0, 0), (7, 0)), ((7, 4), (0, 4)), success_probability=0.99)
PAPER_3 = GridGame(8, 8, ((0, 0), (7, 0), (0, 7)), ((7, 4), (0, 4), (7, 7)), success_probability=0.99)
LARGE_3 = GridGame(10, 10, ((0, 0), (9, 0), (0, 9)), ((9, 5), (0, 5), (9, 9)), success_probability=0.99)


#: The learners' coordination, when the engine has the parameter: the paper's adaptive play, the
#: one the old engine (:data:`BASELINE_COMMIT`) runs, so that old and new make the same run.
#: ``BENCH_CORE_COORDINATION=team`` measures the default (no old engine runs it).
COORDINATION = os.environ.get("BENCH_CORE_COORDINATION", "adaptive_play")


def make_engine(game: GridGame, algorithm: str, budget: Budget, seed: int = SEED) -> Engine:
    extra = {"coordination": COORDINATION} if "coordination" in LearnerConfig.__dataclass_fields__ else {}
    learners = tuple(LearnerConfig(j, algorithm=algorithm, seed=seed, **extra) for j in range(game.num_robots))
    return Engine(RunConfig(game, learners, world_seed=seed, budget=budget))


def run_trials(engine: Engine) -> None:
    """Return the trial loop of ``Engine.run``, without its final exact policy evaluation."""
    referee = engine.referee
    decision = referee.first_trial()
    while decision.halt_reason is None:
        decision = referee.decide(engine.run_trial(decision), 0.0)


def records_memory(engine: Engine) -> tuple[int, list[int]]:
    """(tracemalloc'd bytes of a deep copy of every learner's records, records per learner)."""
    all_records = [learner.records for learner in engine.learners]
    was_tracing = tracemalloc.is_tracing()
    if not was_tracing:
        tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    clone = copy.deepcopy(all_records)
    size = tracemalloc.get_traced_memory()[0] - before
    del clone
    if not was_tracing:
        tracemalloc.stop()
    return size, [len(r) for r in all_records]


def baseline_q_learning(game: GridGame, steps: int, max_trial_steps: int = 500, seed: int = SEED) -> float:
    """
    Measure the steps per second of a minimal pure-Python tabular Q-learning loop on ``game``.

    One agent chooses the joint action (4^n of them) epsilon-greedily from a dict of lists,
    learns the team reward with a constant learning rate, and restarts from s0 at the
    terminal state or after ``max_trial_steps``.
    """
    rnd = random.Random(seed)
    n = game.num_robots
    num_actions = NUM_ACTIONS ** n
    joint_actions = [game.decode_action(a) for a in range(num_actions)]
    p, gamma, alpha, epsilon = game.success_probability, game.discount, 0.5, 0.1
    start, terminal = game.start_state, game.terminal_state
    zeros = [0.0] * num_actions
    q: dict[int, list[float]] = {}
    state, t = start, 0
    begin = time.process_time()
    for _ in range(steps):
        row = q.get(state)
        if row is None:
            row = q[state] = [0.0] * num_actions
        if rnd.random() < epsilon:
            action = rnd.randrange(num_actions)
        else:
            action = row.index(max(row))
        successes = [rnd.random() < p for _ in range(n)]
        nxt, rewards = game.outcome(state, joint_actions[action], successes)
        reward = sum(rewards) / n
        target = reward if nxt == terminal else reward + gamma * max(q.get(nxt, zeros))
        row[action] += alpha * (target - row[action])
        t += 1
        if nxt == terminal or t >= max_trial_steps:
            state, t = start, 0
        else:
            state = nxt
    return steps / (time.process_time() - begin)


@dataclass
class Result:
    name: str
    algorithm: str
    robots: int
    trials: int
    iterations: int
    seconds: float
    baseline_rate: float
    memory_bytes: int
    records: list[int]

    @property
    def rate(self) -> float:
        return self.iterations / self.seconds

    @property
    def ratio(self) -> float:
        return self.rate / self.baseline_rate

    @property
    def bytes_per_record(self) -> float:
        return self.memory_bytes / max(1, sum(self.records))


def measure(name: str, game: GridGame, algorithm: str, iterations: int, repeat: int) -> Result:
    """Best of ``repeat`` runs of the engine, then the baseline for as many steps (best of ``repeat``)."""
    best = None
    for _ in range(repeat):
        engine = make_engine(game, algorithm, Budget(max_iterations=iterations))   # relaxations: not timed
        begin = time.process_time()
        run_trials(engine)
        seconds = time.process_time() - begin
        if best is None or seconds < best[1]:
            best = (engine, seconds)
    engine, seconds = best
    steps = engine.referee.iterations
    baseline = max(baseline_q_learning(game, steps) for _ in range(repeat))
    memory, records = records_memory(engine)
    return Result(name, algorithm, game.num_robots, len(engine.referee.records), steps, seconds, baseline,
                  memory, records)


SCENARIOS = {"paper-2": PAPER_2, "paper-3": PAPER_3}


def child_run(name: str, algorithm: str, iterations: int) -> dict:
    """One timed run of the trial loop in this process (``--child``): what the parent compares."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from fingerprint_core import fingerprint     # noqa: E402 - reads only attributes both engines have
    import liapq_ros
    engine = make_engine(SCENARIOS[name], algorithm, Budget(max_iterations=iterations))
    begin = time.process_time()
    run_trials(engine)
    seconds = time.process_time() - begin
    return {"seconds": seconds, "iterations": engine.referee.iterations, "trials": len(engine.referee.records),
            "fingerprint": fingerprint(engine), "package": str(Path(liapq_ros.__file__).parent)}


def old_engine(ref: str, directory: Path) -> Path:
    """Extract ``liapq_ros`` of commit ``ref`` into ``directory``; return the directory to import it from."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", ref, "liapq_ros"],
                             check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(directory, filter="data")
    return directory


@dataclass
class Comparison:
    name: str
    algorithm: str
    old: dict
    new: dict

    @property
    def old_rate(self) -> float:
        return self.old["iterations"] / self.old["seconds"]

    @property
    def new_rate(self) -> float:
        return self.new["iterations"] / self.new["seconds"]

    @property
    def speedup(self) -> float:
        return self.new_rate / self.old_rate

    @property
    def same_run(self) -> bool:
        return self.old["fingerprint"] == self.new["fingerprint"]


def spawn(root: Path, name: str, algorithm: str, iterations: int) -> dict:
    """Run ``--child`` in a fresh process with the engine of ``root``; return its measurement."""
    env = dict(os.environ, **{ENGINE_ROOT: str(root)})
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", name, algorithm, str(iterations)],
                         check=True, capture_output=True, text=True, env=env)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(result["package"]).resolve() != (root / "liapq_ros").resolve():
        raise RuntimeError(f"the child imported {result['package']}, not the engine under {root}")
    return result


def compare(old_root: Path, name: str, algorithm: str, iterations: int, repeat: int) -> Comparison:
    """Best of ``repeat`` child runs of the old and of the new engine, alternating (old, new, new, old, ...)."""
    best: dict[str, dict] = {}
    for r in range(repeat):
        order = (("old", old_root), ("new", REPO)) if r % 2 == 0 else (("new", REPO), ("old", old_root))
        for label, root in order:
            result = spawn(root, name, algorithm, iterations)
            if label not in best or result["seconds"] < best[label]["seconds"]:
                best[label] = result
    return Comparison(name, algorithm, best["old"], best["new"])


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def compare_with_old_engine(ref: str, budgets: dict[int, int], repeat: int) -> list[Comparison]:
    """Compare the old engine with this one, every scenario, in child processes (module doc)."""
    print(f"\nold engine: liapq_ros of {ref} (git archive), new: {REPO}; best of {repeat} alternating child "
          f"runs each; {load()}", flush=True)
    comparisons = []
    with tempfile.TemporaryDirectory(prefix="bench_core_old_") as directory:
        old_root = old_engine(ref, Path(directory))
        for name, game in SCENARIOS.items():
            for algorithm in ("iapq", "liapq"):
                c = compare(old_root, name, algorithm, budgets[game.num_robots], repeat)
                comparisons.append(c)
                print(f"  {name} {algorithm}: old {c.old_rate:,.0f} it/s, new {c.new_rate:,.0f} it/s, "
                      f"new/old {c.speedup:.2f}, same run: {'yes' if c.same_run else 'NO'}", flush=True)
    header = (f"{'scenario':9s} {'alg':5s} {'iterations':>10s} {'old it/s':>9s} {'new it/s':>9s} "
              f"{'new/old':>7s}  same run")
    print("\n" + header)
    print("-" * len(header))
    for c in comparisons:
        print(f"{c.name:9s} {c.algorithm:5s} {c.new['iterations']:10d} {c.old_rate:9,.0f} {c.new_rate:9,.0f} "
              f"{c.speedup:7.2f}  {'yes' if c.same_run else 'NO (fingerprints differ)'}")
    met = all(c.speedup >= TARGET_SPEEDUP for c in comparisons)
    print(f"new/old = iterations/s of this engine / of {ref[:12]}, CPU time, same budgets and seeds; "
          f"target >= {TARGET_SPEEDUP:g} for all four: {'met' if met else 'NOT met'}; {load()}")
    return comparisons


def large_grid_check(trials: int) -> None:
    """Three robots on 10 x 10 (10^6 joint states x 64 joint actions) under tracemalloc."""
    game = LARGE_3
    tracemalloc.start()
    engine = make_engine(game, "liapq", Budget(max_trials=trials))
    after_construction = tracemalloc.get_traced_memory()[0]
    begin = time.process_time()
    run_trials(engine)
    seconds = time.process_time() - begin
    current, peak = tracemalloc.get_traced_memory()
    largest = max((trace.size for trace in tracemalloc.take_snapshot().traces), default=0)
    tracemalloc.stop()
    records = [len(learner.records) for learner in engine.learners]
    dense = game.num_joint_states * game.num_joint_actions * 8
    print(f"\n10 x 10, 3 robots, LIAPQ ({game.num_joint_states:,} joint states x {game.num_joint_actions} joint "
          f"actions; a dense float64 Q table per learner would be {dense / 2**20:,.0f} MiB):")
    print(f"  {trials} trials, {engine.referee.iterations} iterations in {seconds:.1f} s (under tracemalloc)")
    print(f"  records per learner {records}, solved {[len(getattr(l, 'solved', ())) for l in engine.learners]}")
    print(f"  traced memory: {after_construction / 2**20:.2f} MiB after construction, "
          f"{current / 2**20:.2f} MiB at the end, peak {peak / 2**20:.2f} MiB; "
          f"largest single block {largest / 1024:.1f} KiB")
    print(f"  no dense tables: {'yes' if largest < 1 << 20 and peak < dense / 16 else 'NO'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Speed and memory of the in-process engine.")
    parser.add_argument("--quick", action="store_true", help="smaller budgets and one run each (about a minute)")
    parser.add_argument("--repeat", type=int, default=0, help="runs per measurement, best kept (default 3, quick 1)")
    parser.add_argument("--baseline", default=BASELINE_COMMIT,
                        help=f"commit of the old engine to compare with, or 'none' (default {BASELINE_COMMIT[:12]})")
    parser.add_argument("--child", nargs=3, metavar=("SCENARIO", "ALGORITHM", "ITERATIONS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        name, algorithm, iterations = args.child
        print(json.dumps(child_run(name, algorithm, int(iterations))))
        return 0
    repeat = args.repeat or (1 if args.quick else 3)
    budgets = {2: 15_000, 3: 6_000} if args.quick else {2: 60_000, 3: 25_000}
    large_trials = 300
    print(f"bench_core{' --quick' if args.quick else ''}: Python {sys.version.split()[0]}, seed {SEED}, "
          f"iteration budgets {budgets}, best of {repeat}; {load()}")
    results = []
    for name, game in (("paper-2", PAPER_2), ("paper-3", PAPER_3)):
        for algorithm in ("iapq", "liapq"):
            results.append(measure(name, game, algorithm, budgets[game.num_robots], repeat))
            r = results[-1]
            print(f"  {r.name} {r.algorithm}: {r.iterations} iterations, {r.rate:,.0f} it/s", flush=True)
    header = (f"{'scenario':9s} {'alg':5s} {'n':>1s} {'trials':>7s} {'iterations':>10s} {'it/s':>8s} "
              f"{'baseline/s':>10s} {'ratio':>6s} {'B/record':>8s}  records per learner")
    print("\n" + header)
    print("-" * len(header))
    for r in results:
        print(f"{r.name:9s} {r.algorithm:5s} {r.robots:1d} {r.trials:7d} {r.iterations:10d} {r.rate:8,.0f} "
              f"{r.baseline_rate:10,.0f} {r.ratio:6.3f} {r.bytes_per_record:8,.0f}  {r.records}")
    print("\nratio = engine iterations/s / baseline steps/s (pure-Python tabular Q-learning, same game, "
          "same steps); B/record = tracemalloc'd bytes of the learners' records / number of records")
    if args.baseline.lower() != "none":
        compare_with_old_engine(args.baseline, budgets, repeat)
    large_grid_check(large_trials)
    return 0


if __name__ == "__main__":
    sys.exit(main())

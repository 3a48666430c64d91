#!/usr/bin/env python3
"""
Speed and memory of the in-process engine (``liapq_ros.core``), against a baseline.

Run from the repository root::

    python benchmarks/bench_core.py            # about a minute
    python benchmarks/bench_core.py --quick    # under 30 s

What it measures, for IAPQ and LIAPQ (the paper's parameters, seed 1):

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

Times are CPU times of this process (``time.process_time``), so that time spent waiting
for the CPU on a loaded machine does not count. Speed is reported as a ratio against a
baseline measured in the same run, on the same machine right after the engine: a minimal pure-Python
tabular Q-learning loop on the same
game (one centralized agent choosing the joint action, Q-values in a dict of lists,
epsilon-greedy, the game's pure-Python ``GridGame.outcome`` for the moves and
``random.Random`` for the draws) for the same number of steps. ``ratio`` = engine
iterations/s / baseline steps/s. The engine does much more per step (n learners, each
with adaptive play, joint-action Q-values and labeling), so the ratio is below 1; it is
the number to compare across versions, not the absolute rate.

Finally, the 10 x 10 check: three robots on a 10 x 10 grid (10^6 joint states, 64 joint
actions) run LIAPQ for a few hundred trials under tracemalloc, which reports the peak
traced memory and the largest single allocation (a dense table would be a block of
10^6 x 64 values).
"""

from __future__ import annotations

import argparse
import copy
import random
import sys
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from liapq_ros.core.engine import Engine, RunConfig  # noqa: E402
from liapq_ros.core.game import NUM_ACTIONS, GridGame  # noqa: E402
from liapq_ros.core.learner import LearnerConfig  # noqa: E402
from liapq_ros.core.referee import Budget  # noqa: E402

SEED = 1
PAPER_2 = GridGame(8, 8, ((0, 0), (7, 0)), ((7, 4), (0, 4)), success_probability=0.99)
PAPER_3 = GridGame(8, 8, ((0, 0), (7, 0), (0, 7)), ((7, 4), (0, 4), (7, 7)), success_probability=0.99)
LARGE_3 = GridGame(10, 10, ((0, 0), (9, 0), (0, 9)), ((9, 5), (0, 5), (9, 9)), success_probability=0.99)


def make_engine(game: GridGame, algorithm: str, budget: Budget, seed: int = SEED) -> Engine:
    learners = tuple(LearnerConfig(j, algorithm=algorithm, seed=seed) for j in range(game.num_robots))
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
    parser.add_argument("--quick", action="store_true", help="smaller budgets (under 30 s)")
    parser.add_argument("--repeat", type=int, default=0, help="runs per measurement, best kept (default 1, quick 1)")
    args = parser.parse_args(argv)
    repeat = args.repeat or 1
    budgets = {2: 15_000, 3: 6_000} if args.quick else {2: 60_000, 3: 25_000}
    large_trials = 300
    print(f"bench_core{' --quick' if args.quick else ''}: Python {sys.version.split()[0]}, seed {SEED}, "
          f"iteration budgets {budgets}, best of {repeat}")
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
    large_grid_check(large_trials)
    return 0


if __name__ == "__main__":
    sys.exit(main())

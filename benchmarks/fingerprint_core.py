#!/usr/bin/env python3
"""
Fingerprints of in-process learning runs, to check that an optimization changes nothing.

Runs :class:`liapq_ros.core.engine.Engine` on a fixed set of scenarios and prints one
SHA-256 per scenario over everything a learning run produces:

* every :class:`TrialRecord` (trial, start_state, length, iterations, solved_states,
  start_state_solved);
* for each learner, every state record sorted by joint state (``q.tobytes()``, the update
  counts, the history window H_j(s), Pr_j(Z | s, a_j) and the observed transitions, in
  their insertion order), the solved set, and the learner's generator state;
* the world's generator state.

The time printed is the CPU time of the trial loop (up to the last trial's end), without the final
evaluation of the learned policy.

Usage::

    PYTHONPATH=. python benchmarks/fingerprint_core.py                # print the hashes
    PYTHONPATH=. python benchmarks/fingerprint_core.py --save FILE    # ... and save them
    PYTHONPATH=. python benchmarks/fingerprint_core.py --check FILE   # compare, exit 1 on change
    PYTHONPATH=. python benchmarks/fingerprint_core.py --quick --check benchmarks/fingerprint_core_quick.json

``--quick`` runs ``paper_apq`` for 50 trials instead of 500 (its trials are long: 233k
iterations), the others in full; ``test/test_core_fingerprints.py`` checks that set.

Scenarios (seed 1 everywhere, the paper's parameters otherwise):

* ``paper_liapq``: 8 x 8, robot 0 (0,0)->(7,4), robot 1 (7,0)->(0,4), p = 0.99, LIAPQ, 3000 trials
* ``paper_iapq`` / ``paper_apq``: the same with IAPQ / APQ, 500 trials
* ``paper_p08_liapq``: p = 0.8, LIAPQ, 2000 trials
* ``three_6x6_liapq``: 6 x 6, robots (0,0)->(5,3), (5,0)->(0,3), (0,5)->(5,5), LIAPQ, 300 trials

These five run LIAPQ as the paper has it (``labeling = paper``, no verification trials,
``coordination = adaptive_play``), so their hashes are those of the runs before the default
rule changed. The default stopping rule (Bellman-error labeling with backups, verification
trials before the halt) with the paper's adaptive play (the default until 2026-12-24):

* ``paper_liapq_default``: the paper scenario at p = 0.99, 3000 trials
* ``corridor_liapq_default``: config/corridor.yaml's game (7 x 3, one-cell corridor), 6000 trials
* ``three_6x6_liapq_default``: the three-robot game above, 300 trials

The team learner (``coordination = team``, core/team_learner.py) without the confidence
widths (``confidence = 0``, the default from 2026-12-24 until the widths):

* ``paper_liapq_team``: the paper scenario, 3000 trials
* ``corridor_liapq_team``: the corridor, 3000 trials
* ``three_6x6_liapq_team``: the three-robot game, 300 trials

The defaults (``coordination = team``, ``confidence = 1``):

* ``paper_iapq_team`` / ``paper_apq_team``: IAPQ / APQ, 500 trials (no labeling: no widths)
* ``paper_liapq_widths``: the paper scenario, 3000 trials
* ``corridor_liapq_widths``: the corridor, 3000 trials
* ``door3_liapq_widths``: config/door_three_robots.yaml's game (3 x 5, a wall with a door, three
  robots), 1000 trials (on the 6 x 6 three-robot game the widths change nothing in 2000 trials)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from liapq_ros.core.engine import Engine, RunConfig  # noqa: E402
from liapq_ros.core.game import GridGame  # noqa: E402
from liapq_ros.core.learner import LearnerConfig  # noqa: E402
from liapq_ros.core.referee import Budget  # noqa: E402
from liapq_ros.core.schema import SPECS  # noqa: E402

PAPER_STARTS = ((0, 0), (7, 0))
PAPER_GOALS = ((7, 4), (0, 4))


#: Trial counts of ``--quick`` where they differ from the full run.
QUICK_TRIALS = {"paper_apq": 50, "paper_apq_team": 50}


#: The paper's rule: Definition 1 alone, the halt at Definition 3, the paper's adaptive play.
PAPER_RULE = {"labeling": "paper", "verification_trials": 0, "coordination": "adaptive_play"}
#: The default rule (core/learner.py, core/referee.py): the schema's defaults.
#: (``if name in SPECS``: bench_core's child imports this module beside an older engine for
#: :func:`fingerprint` alone, whose schema may lack a parameter.)
RULE_PARAMETERS = ("labeling", "verification_trials", "verification_value_check", "coordination", "confidence")
DEFAULT_RULE = {name: SPECS[name].default for name in RULE_PARAMETERS if name in SPECS}
#: The default stopping rule with the paper's adaptive play (the default before 2026-12-24).
ADAPTIVE_PLAY_RULE = dict(DEFAULT_RULE, coordination="adaptive_play")
#: The team learner without confidence widths (the default on 2026-12-24 before the widths).
TEAM_RULE = dict(DEFAULT_RULE, confidence=0.0) if "confidence" in SPECS else DEFAULT_RULE


def scenarios(quick: bool = False) -> dict[str, tuple[GridGame, str, int, dict]]:
    """Return name -> (game, algorithm, trials, rule); ``quick``: :data:`QUICK_TRIALS` where given."""
    paper = GridGame(8, 8, PAPER_STARTS, PAPER_GOALS, success_probability=0.99)
    paper_08 = GridGame(8, 8, PAPER_STARTS, PAPER_GOALS, success_probability=0.8)
    three = GridGame(6, 6, ((0, 0), (5, 0), (0, 5)), ((5, 3), (0, 3), (5, 5)), success_probability=0.99)
    door3 = GridGame(3, 5, ((0, 0), (2, 0), (1, 4)), ((2, 4), (0, 4), (1, 0)), obstacles=frozenset({(0, 2), (2, 2)}),
                     success_probability=0.9)
    corridor = GridGame(7, 3, ((0, 1), (6, 1)), ((6, 1), (0, 1)),
                        obstacles=frozenset({(2, 0), (3, 0), (4, 0), (2, 2), (3, 2), (4, 2)}), success_probability=0.95)
    full = {
        "paper_liapq": (paper, "liapq", 3000, PAPER_RULE),
        "paper_iapq": (paper, "iapq", 500, PAPER_RULE),
        "paper_apq": (paper, "apq", 500, PAPER_RULE),
        "paper_p08_liapq": (paper_08, "liapq", 2000, PAPER_RULE),
        "three_6x6_liapq": (three, "liapq", 300, PAPER_RULE),
        "paper_liapq_default": (paper, "liapq", 3000, ADAPTIVE_PLAY_RULE),
        "corridor_liapq_default": (corridor, "liapq", 6000, ADAPTIVE_PLAY_RULE),
        "three_6x6_liapq_default": (three, "liapq", 300, ADAPTIVE_PLAY_RULE),
        "paper_liapq_team": (paper, "liapq", 3000, TEAM_RULE),
        "paper_iapq_team": (paper, "iapq", 500, DEFAULT_RULE),
        "corridor_liapq_team": (corridor, "liapq", 3000, TEAM_RULE),
        "three_6x6_liapq_team": (three, "liapq", 300, TEAM_RULE),
        "paper_apq_team": (paper, "apq", 500, DEFAULT_RULE),
        "paper_liapq_widths": (paper, "liapq", 3000, DEFAULT_RULE),
        "corridor_liapq_widths": (corridor, "liapq", 3000, DEFAULT_RULE),
        "door3_liapq_widths": (door3, "liapq", 1000, DEFAULT_RULE),
    }
    if not quick:
        return full
    return {name: (game, algorithm, QUICK_TRIALS.get(name, trials), rule)
            for name, (game, algorithm, trials, rule) in full.items()}


def make_engine(game: GridGame, algorithm: str, trials: int, rule: dict, seed: int = 1) -> Engine:
    """Return the engine of one scenario (no deployment episodes: the fingerprint is of learning)."""
    extra = {name: rule[name] for name in ("coordination", "confidence") if name in rule}
    learners = tuple(LearnerConfig(j, algorithm=algorithm, seed=seed, labeling=rule["labeling"],
                                   verification_value_check=rule.get("verification_value_check", False), **extra)
                     for j in range(game.num_robots))
    return Engine(RunConfig(game, learners, world_seed=seed, budget=Budget(max_trials=trials),
                            verification_trials=rule["verification_trials"], deployment_episodes=0))


def _feed(h, *parts) -> None:
    for part in parts:
        if isinstance(part, (bytes, bytearray)):
            h.update(part)
        else:
            h.update(repr(part).encode())
        h.update(b"|")


def fingerprint(engine: Engine) -> str:
    """SHA-256 over the run's trial records, every learner's tables and the generators."""
    h = hashlib.sha256()
    for r in engine.referee.records:
        _feed(h, "trial", r.trial, r.start_state, r.length, r.iterations, tuple(r.solved_states),
              tuple(bool(s) for s in r.start_state_solved))
    for learner in engine.learners:
        _feed(h, "learner", learner.robot, len(learner.records))
        for state in sorted(learner.records):
            rec = learner.records[state]
            _feed(h, "state", state, rec.q.dtype.str, rec.q.shape, rec.q.tobytes(),
                  rec.updates.astype("int64").tobytes(), int(rec.total_updates),
                  tuple(rec.history.window), rec.new_successor_probability.tobytes(),
                  [[(nxt, tuple(sorted(others))) for nxt, others in succ.items()]
                   for succ in rec.transitions])
        solved = getattr(learner, "solved", set())
        _feed(h, "solved", tuple(sorted(solved)))
        _feed(h, "rng", json.dumps(learner.rng.bit_generator.state, sort_keys=True, default=str))
    _feed(h, "world_rng", json.dumps(engine.world.rng.bit_generator.state, sort_keys=True, default=str))
    return h.hexdigest()


def run_learning_only(engine: Engine) -> None:
    """
    Return the trial loop of :meth:`Engine.run` without the final policy evaluation.

    The evaluation only reads the learners' tables, so the fingerprint is the same; it is
    skipped because the exact evaluation of a policy that never arrives (APQ) is slow.
    """
    referee = engine.referee
    decision = referee.first_trial()
    while decision.halt_reason is None:
        reports = engine.run_trial(decision)
        decision = referee.decide(reports, 0.0)


def run_scenario(game: GridGame, algorithm: str, trials: int, rule: dict,
                 learning_only: bool = False) -> tuple[str, int, float]:
    """(hash, learning iterations, seconds spent in the trials) of one scenario."""
    engine = make_engine(game, algorithm, trials, rule)
    marks = [time.process_time()]
    if learning_only:
        run_learning_only(engine)
        marks.append(time.process_time())
    else:
        engine.run(progress=lambda referee, reports: marks.append(time.process_time()), compute_optimum=False)
    return fingerprint(engine), engine.referee.iterations, marks[-1] - marks[0]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--save", type=Path, help="write the hashes to this JSON file")
    parser.add_argument("--check", type=Path, help="compare against the hashes in this JSON file")
    parser.add_argument("--only", nargs="*", help="run only these scenarios")
    parser.add_argument("--quick", action="store_true", help="fewer trials for paper_apq (QUICK_TRIALS)")
    parser.add_argument("--learning-only", action="store_true",
                        help="drive the trial loop directly, without Engine.run's final evaluation")
    args = parser.parse_args(argv)
    expected = json.loads(args.check.read_text()) if args.check else {}
    hashes, changed = {}, []
    for name, (game, algorithm, trials, rule) in scenarios(args.quick).items():
        if args.only and name not in args.only:
            continue
        digest, iterations, seconds = run_scenario(game, algorithm, trials, rule, args.learning_only)
        hashes[name] = digest
        status = ""
        if name in expected:
            status = "  same" if expected[name] == digest else "  CHANGED"
            if expected[name] != digest:
                changed.append(name)
        print(f"{name:18s} {digest}  {iterations:8d} it  {seconds:7.2f} s  "
              f"{iterations / seconds:8.0f} it/s{status}", flush=True)
    if args.save:
        args.save.write_text(json.dumps(hashes, indent=2) + "\n")
    if changed:
        print("fingerprints changed:", ", ".join(changed))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

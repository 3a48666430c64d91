#!/usr/bin/env python3
"""
Seeds of LIAPQ (or IAPQ) on coordination games, one JSON line per run: how good the halted team is.

The runs are those of ``liapq reproduce``'s coordination study (``experiments.runs.execute_run``
of ``experiments.coordination.coordination_spec``), without checkpoints: the package's
defaults except what the command line and the environment set. docs/coordination.md's tables
of ``coordination: team`` came from it::

    PYTHONPATH=. python benchmarks/sweep_coordination.py OUT.jsonl team 0.01 1,2,3,4,5,6,7,8,9,10 corridor door
    ALG=iapq MAX_TRIALS=30000 PYTHONPATH=. python benchmarks/sweep_coordination.py OUT.jsonl team 0.1 1,2 door
    CONFIDENCE=0 PYTHONPATH=. python benchmarks/sweep_coordination.py OUT.jsonl team 0.01 1,2,3 pocket

Arguments: the output file (appended to), ``coordination`` (team | adaptive_play), epsilon,
the seeds, then games: a ``config/<name>.yaml`` scenario (``paper`` is ``paper_p099``) or a
variant of ``experiments.coordination.variant_games``. Each line has the halt, trials,
iterations, V*(s0), V^pi(s0), their gap, P(reach), the deployment's success rate (200
episodes), the verification trials and failures, and the wall time of the run.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from liapq_ros.core.learner import LearnerConfig  # noqa: E402
from liapq_ros.experiments.coordination import config_game, coordination_spec, variant_games  # noqa: E402
from liapq_ros.experiments.runs import execute_run, with_seed  # noqa: E402


def main(argv: list[str]) -> int:
    """Run every game and seed of ``argv`` (see the module doc), printing and appending a JSON line each."""
    out, coordination, eps = argv[0], argv[1], float(argv[2])
    seeds = [int(x) for x in argv[3].split(",")]
    algorithm = os.environ.get("ALG", "liapq")
    budget = {"max_trials": int(os.environ["MAX_TRIALS"])} if "MAX_TRIALS" in os.environ else {}
    confidence = float(os.environ.get("CONFIDENCE", LearnerConfig.confidence))   # kappa of the confidence widths
    variants = {v.name: v.game for v in variant_games()}
    for name in argv[4:]:
        game = config_game("paper_p099") if name == "paper" else variants.get(name) or config_game(name)
        for seed in seeds:
            spec = with_seed(coordination_spec("sweep", name, algorithm, game, epsilon=eps, coordination=coordination,
                                               max_wall_time=1200.0, checkpoints_per_decade=0, confidence=confidence,
                                               **budget), seed)
            begin = time.time()
            o = execute_run(spec, None)
            row = dict(game=name, algorithm=algorithm, coordination=coordination, confidence=confidence, eps=eps,
                       seed=seed, halted=o.halted,
                       reason=o.halt_reason, verification=o.verification_trials,
                       verification_failures=o.verification_failures, trials=o.trials, iterations=o.iterations,
                       v_star=o.v_star, v_pi=o.v_pi, gap=(o.v_star - o.v_pi) if o.v_star is not None else None,
                       reach=o.reach_probability_pi, steps=o.expected_steps_pi, steps_star=o.expected_steps_star,
                       deploy=(o.deployment or {}).get("success_rate"), solved=o.solved_states,
                       wall=round(time.time() - begin, 1), error=o.error)
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

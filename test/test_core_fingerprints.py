"""
The core's learning runs are bit for bit those of the committed fingerprints.

``benchmarks/fingerprint_core.py --quick --check benchmarks/fingerprint_core_quick.json``
as a test: each scenario's trial records, every learner's tables and the generators'
states, hashed after a fixed number of trials (the trial loop only; the final evaluation
reads the tables and changes nothing). Any change of a random draw or of the arithmetic
of the learners, the world or the referee changes a hash. The quick set runs every
scenario of the full baseline in full except ``paper_apq`` (50 of its 500 long trials);
the full check stays ``fingerprint_core.py --check benchmarks/fingerprint_core_baseline.json``.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
QUICK = json.loads((BENCHMARKS / "fingerprint_core_quick.json").read_text())
FULL = json.loads((BENCHMARKS / "fingerprint_core_baseline.json").read_text())


def _fingerprint_module():
    spec = importlib.util.spec_from_file_location("fingerprint_core", BENCHMARKS / "fingerprint_core.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


FINGERPRINT = _fingerprint_module()


def test_the_quick_set_is_the_full_baseline_where_it_runs_the_same_trials():
    assert set(QUICK) == set(FULL) == set(FINGERPRINT.scenarios(quick=True))
    for name, (_, _, trials, _) in FINGERPRINT.scenarios(quick=True).items():
        if trials == FINGERPRINT.scenarios()[name][2]:
            assert QUICK[name] == FULL[name], name
    assert set(FINGERPRINT.QUICK_TRIALS) == {name for name in QUICK if QUICK[name] != FULL[name]}


@pytest.mark.parametrize("name", sorted(QUICK))
def test_a_learning_run_matches_its_fingerprint(name):
    game, algorithm, trials, rule = FINGERPRINT.scenarios(quick=True)[name]
    digest, iterations, _ = FINGERPRINT.run_scenario(game, algorithm, trials, rule, learning_only=True)
    assert iterations > 0
    assert digest == QUICK[name], f"{name}: the learning run changed ({trials} trials, {iterations} iterations)"

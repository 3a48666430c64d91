"""
``liapq reproduce --quick``: the tooling end to end, and the pieces it relies on.

The quick run (about a minute on two cores) is made once per session into a temporary
directory; the tests then check that every output exists and is well formed, and that
the numbers of ``results.md`` agree with the per-run CSVs.
"""

from __future__ import annotations

import csv
import gzip
import math
import os
import re
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from liapq_ros.core.engine import Engine, RunConfig  # noqa: E402
from liapq_ros.core.game import GridGame  # noqa: E402
from liapq_ros.core.learner import LearnerConfig  # noqa: E402
from liapq_ros.core.referee import Budget  # noqa: E402
from liapq_ros.experiments.analysis import Censored, median  # noqa: E402
from liapq_ros.experiments.evaluate import FastPolicyEvaluator  # noqa: E402
from liapq_ros.experiments.independent import IndependentQLearner  # noqa: E402
from liapq_ros.experiments.plan import build_runs, make_plan  # noqa: E402
from liapq_ros.experiments.runs import CSV_FIELDS, checkpoint_schedule  # noqa: E402
from liapq_ros.reproduce import CHECKPOINT_FIELDS, RUNS_CSV_FIELDS  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SECTIONS = ("## Command, seeds, machine", "## Setup and definitions", "## The paper's claims, checked",
            "## Figure 2: p = 0.99", "## Figure 3: p = 0.8", "## Initialization gain",
            "## Sensitivity to the ambiguous readings", "## Scale", "## Runs that hit a cap", "## Files")
VERDICTS = {"held", "not held", "partly held", "not checked"}


@pytest.fixture(scope="module")
def quick_out(tmp_path_factory) -> Path:
    existing = os.environ.get("LIAPQ_TEST_REPRODUCE_OUT")   # check an existing quick run's outputs
    if existing:
        return Path(existing)
    out = tmp_path_factory.mktemp("reproduce") / "docs"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), MPLBACKEND="Agg")
    env.pop("LIAPQ_REPRODUCE_CACHE", None)
    proc = subprocess.run([sys.executable, "-m", "liapq_ros.cli", "reproduce", "--quick", "--jobs", "2",
                           "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # one progress line per finished run on stderr
    assert len(re.findall(r"^\[\s*\d+/\d+\] ", proc.stderr, flags=re.M)) == len(quick_specs())
    return out


def quick_specs():
    return build_runs(make_plan(True, "all", 10))


def read_runs(out: Path) -> list[dict[str, str]]:
    with open(out / "data" / "runs.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == RUNS_CSV_FIELDS
        return list(reader)


def read_gz_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with gzip.open(path, "rt", newline="") as handle:
        reader = csv.DictReader(handle)
        return list(reader.fieldnames), list(reader)


@pytest.mark.ros
def test_report_sections_and_claims(quick_out):
    text = (quick_out / "results.md").read_text()
    positions = [text.find(s) for s in SECTIONS]
    assert all(p >= 0 for p in positions), [s for s, p in zip(SECTIONS, positions) if p < 0]
    assert positions == sorted(positions)
    assert "liapq reproduce --figure all --seeds 10 --jobs 2 --out" in text and "--quick" in text
    assert "Mode: **quick" in text
    claims = text.split("## The paper's claims, checked")[1].split("\n## ")[0]
    rows = [line for line in claims.splitlines() if line.startswith("| ") and not line.startswith("| claim |")]
    assert len(rows) == 6
    for row in rows:
        verdict = re.search(r"\*\*([a-z ]+)\*\*", row).group(1)
        assert verdict in VERDICTS, row
    without = text.split("### Without the confidence widths (`confidence: 0`)")[1].split("\n## ")[0]
    assert "| pocket/liapq-eps0.01 |" in without and "| pocket/liapq-eps0.01-no-widths |" in without
    assert "| pocket/liapq-eps0.1 |" in without and "| pocket/liapq-eps0.1-no-widths |" in without


@pytest.mark.ros
def test_figures_exist_and_decode(quick_out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    text = (quick_out / "results.md").read_text()
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    expected = {"figures/figure2.png", "figures/figure3.png", "figures/value_p0.99.png", "figures/value_p0.8.png",
                "figures/init_gain_p0.99.png", "figures/init_gain_p0.8.png", "figures/sweep.png",
                "figures/scale.png"}
    assert expected <= set(images)
    for name in images:
        path = quick_out / name
        assert path.read_bytes()[:8] == PNG_SIGNATURE, name
        image = mpimg.imread(path)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 400, (name, image.shape)
        assert float(np.std(image)) > 0.01, f"{name} looks blank"


@pytest.mark.ros
def test_runs_csv_matches_plan_and_trial_csvs(quick_out):
    runs = read_runs(quick_out)
    specs = quick_specs()
    assert [r["key"] for r in runs] == [s.key for s in specs]
    for row, spec in zip(runs, specs):
        assert row["halt_reason"] != "error"
        robots = int(row["robots"])
        fields, trials = read_gz_csv(quick_out / row["trials_csv"])
        assert tuple(fields) == CSV_FIELDS
        last = trials[-1]
        assert int(last["trial"]) == int(row["trials"]), row["key"]
        assert int(last["iterations"]) == int(row["iterations"]), row["key"]
        iterations = [int(t["iterations"]) for t in trials]
        assert iterations == sorted(iterations)
        assert all(len(t["solved_states"].split()) == robots for t in trials)
        assert all(len(t["start_state_solved"].split()) == robots for t in trials)
        # window columns: every trial counted once; the lengths add up to the joint steps
        # (learning iterations and the steps of the verification trials that passed)
        assert sum(int(t["window_trials"]) for t in trials) == int(row["trials"])
        total_length = sum(int(t["window_trials"]) * float(t["window_mean_length"]) for t in trials)
        steps = int(row["iterations"]) + int(row["verification_steps"])
        assert total_length == pytest.approx(steps, rel=1e-4, abs=1.0)
        # the final V^pi(s0) is in the last row and in runs.csv
        assert float(last["v_pi_start"]) == pytest.approx(float(row["v_pi"]), abs=1e-12)
        halted = row["halt_reason"] == "all_start_states_solved"
        assert int(row["halted"]) == int(halted)
        if halted:
            assert last["start_state_solved"] == " ".join(["1"] * robots)
        assert spec.max_trials == 0 or int(row["trials"]) <= spec.max_trials
        if row["v_star"]:
            assert float(row["v_pi"]) <= float(row["v_star"]) + 1e-9
        assert 0.0 <= float(row["reach_probability_pi"]) <= 1.0 + 1e-12


@pytest.mark.ros
def test_checkpoints_csv(quick_out):
    fields, rows = read_gz_csv(quick_out / "data" / "checkpoints.csv.gz")
    assert tuple(fields) == CHECKPOINT_FIELDS
    runs = {r["key"]: r for r in read_runs(quick_out)}
    by_key: dict[str, list[dict[str, str]]] = {}
    for row in rows:
        by_key.setdefault(row["key"], []).append(row)
    assert set(by_key) == set(runs)
    for key, checkpoints in by_key.items():
        trials = [int(c["trial"]) for c in checkpoints]
        assert trials == sorted(trials) and trials[-1] == int(runs[key]["trials"])
        assert float(checkpoints[-1]["v_pi"]) == pytest.approx(float(runs[key]["v_pi"]), abs=1e-12)


def _table_row(text: str, setting: str) -> list[str]:
    for line in text.splitlines():
        if line.startswith(f"| {setting} |"):
            return [c.strip() for c in line.strip().strip("|").split("|")]
    raise AssertionError(f"no table row for {setting}")


def _fmt_int(x: float) -> str:
    return f"{round(x):,}"


@pytest.mark.ros
def test_report_numbers_match_csvs(quick_out):
    text = (quick_out / "results.md").read_text()
    runs = read_runs(quick_out)
    for setting in ("p0.99/iapq", "p0.99/liapq-eps0.1", "p0.99/liapq-eps0.01", "p0.8/iapq", "p0.8/liapq-eps0.1",
                    "p0.8/liapq-eps0.01"):
        rows = [r for r in runs if r["group"] == "figures" and r["setting"] == setting]
        assert len(rows) == 3
        cells = _table_row(text, setting)
        assert cells[1] == "3"
        assert cells[2] == f"{sum(int(r['halted']) for r in rows)}/3"
        assert cells[3].split(" [")[0] == _fmt_int(statistics.median(int(r["trials"]) for r in rows))
        assert cells[4].split(" [")[0] == _fmt_int(statistics.median(int(r["iterations"]) for r in rows))
        assert cells[5].split(" (")[0] == f"{statistics.median(float(r['v_pi']) for r in rows):,.5f}"
        assert cells[6] == f"{float(rows[0]['v_star']):,.5f}"
    # LIAPQ's halting numbers in the prose agree with the CSVs
    for p, pl in ((0.99, "p0.99"), (0.8, "p0.8")):
        rows = [r for r in runs if r["setting"] == f"{pl}/liapq-eps0.1" and r["group"] == "figures"]
        if all(int(r["halted"]) for r in rows):
            med = statistics.median(int(r["trials"]) for r in rows)
            assert f"ε = 0.1: LIAPQ halted in 3/3 runs after a median of {_fmt_int(med)} trials" in text


@pytest.mark.ros
def test_quick_writes_nothing_big(quick_out):
    total = sum(p.stat().st_size for p in quick_out.rglob("*") if p.is_file())
    assert total < 5_000_000


# ----------------------------------------------------------------------------------------
# The pieces
# ----------------------------------------------------------------------------------------
def small_game(p=0.99):
    return GridGame(4, 4, ((0, 0), (3, 0)), ((3, 2), (0, 2)), success_probability=p)


@pytest.mark.parametrize("algorithm,p", [("iapq", 0.99), ("liapq", 0.8), ("apq", 0.99)])
def test_fast_evaluator_agrees_with_the_referee(algorithm, p):
    game = small_game(p)
    learners = tuple(LearnerConfig(j, algorithm=algorithm, seed=3) for j in range(2))
    evaluators = [FastPolicyEvaluator(game), FastPolicyEvaluator(game, use_sparse=False)]
    for fast, trials in zip(evaluators * 2, (5, 40, 400, 120)):
        engine = Engine(RunConfig(game, learners, world_seed=3, budget=Budget(max_trials=trials),
                                  deployment_episodes=0))           # the evaluators are what is tested
        engine.run(compute_optimum=False)
        a = fast.evaluate(engine.learners, engine.referee)
        b = engine.referee.evaluate(engine.policy_tables())
        assert a.start_value == pytest.approx(b.start_value, abs=1e-8)
        assert a.reach_probability == pytest.approx(b.reach_probability, abs=1e-8)
        assert a.reachable_states == b.reachable_states
        if b.reach_probability > 1e-6:
            assert a.expected_steps == pytest.approx(b.expected_steps, rel=1e-6)


def test_independent_learners_run_through_the_engine():
    game = small_game()
    configs = tuple(LearnerConfig(j, algorithm="iapq", seed=5) for j in range(2))
    engine = Engine(RunConfig(game, configs, world_seed=5, budget=Budget(max_trials=300)))
    engine.learners = [IndependentQLearner(game, c, learner.relaxation_q)
                       for c, learner in zip(configs, engine.learners)]
    result = engine.run()
    assert result.summary.trials == 300 and not result.summary.halted
    for learner in engine.learners:
        assert learner.records and all(r.q.shape == (4,) for r in learner.records.values())
        assert learner.stats.iterations == result.summary.iterations
    # initialized with Q*: the learned policy reaches the terminal state
    assert result.summary.reach_probability_pi > 0.9


def test_checkpoint_schedule_and_censored_median():
    schedule = checkpoint_schedule(10, 12, 10_000)
    assert schedule[0] == 10 and schedule[-1] == 10_000 and schedule == sorted(set(schedule))
    assert 35 <= len(schedule) <= 38
    assert checkpoint_schedule(10, 0, 100) == []
    assert median([1.0, 2.0, 3.0]) == 2.0
    assert median([1.0, 2.0, Censored(5.0)]) == 2.0
    assert isinstance(median([1.0, Censored(4.0), Censored(5.0)]), Censored)
    assert median([1.0, Censored(4.0), Censored(5.0)]).bound == 4.0
    assert math.isnan(median([]))


def test_plan_full_and_quick_shapes():
    full = build_runs(make_plan(False, "all", 10))
    figures = [s for s in full if s.group == "figures"]
    assert len(figures) == 2 * 3 * 10
    assert {s.seed for s in figures} == set(range(1, 11))
    assert all((s.width, s.height) == (8, 8) for s in figures)
    only2 = build_runs(make_plan(False, "2", 10))
    assert {s.success_probability for s in only2 if s.group != "scale"} == {0.99}
    quick = quick_specs()
    assert len({s.seed for s in quick if s.group == "figures"}) == 3
    # the default rule without its confidence widths beside the default, at both eps, on the two-robot scenarios
    without = [s for s in full if s.group == "coordination-confidence"]
    assert len(without) == 3 * 2 * 10 and {s.setting.split("/")[0] for s in without} == {"corridor", "door", "pocket"}
    assert {(s.confidence, s.coordination) for s in without} == {(0.0, "team")}
    assert {s.epsilon for s in without} == {0.1, 0.01}
    liapq_figures = [s for s in figures if s.algorithm == "liapq"]
    iapq_figures = [s for s in figures if s.algorithm == "iapq"]
    # the widths are in the keys of the runs that read them; the runs before them keep their keys
    assert liapq_figures[0].to_dict()["confidence"] == 1.0 and "confidence" not in iapq_figures[0].to_dict()
    assert "confidence" not in without[0].to_dict()
    quick_without = [s.setting for s in quick if s.group == "coordination-confidence"]
    assert sorted(quick_without) == ["pocket/liapq-eps0.01-no-widths"] * 2 + ["pocket/liapq-eps0.1-no-widths"] * 2


def test_a_cached_spec_from_before_the_confidence_widths_reads_as_without_them():
    import pickle

    liapq = next(s for s in build_runs(make_plan(False, "all", 10)) if s.algorithm == "liapq" and
                 s.coordination == "team")
    assert liapq.confidence == LearnerConfig.confidence > 0
    object.__delattr__(liapq, "confidence")         # as pickled before the field existed
    assert pickle.loads(pickle.dumps(liapq)).confidence == 0.0


def test_the_cache_keeps_outcomes_of_this_engine_only(tmp_path, monkeypatch):
    from liapq_ros import reproduce

    spec = build_runs(make_plan(True, "2", 1))[0]
    baseline = tmp_path / "fingerprint_core_baseline.json"
    monkeypatch.setattr(reproduce, "FINGERPRINT_BASELINE", baseline)

    def path_for(content: str) -> Path:
        baseline.write_text(content)
        reproduce.engine_version.cache_clear()
        return reproduce._cache_path(tmp_path / "cache", spec)

    try:
        first = path_for('{"paper_liapq": "228dfeff"}')
        assert path_for('{"paper_liapq": "228dfeff"}') == first       # the same runs: the same entry
        assert path_for('{"paper_liapq": "0badc0de"}') != first       # an engine whose runs changed: not reused
        assert first.name.startswith(reproduce.spec_digest(spec))
    finally:
        reproduce.engine_version.cache_clear()


def test_the_full_plan_has_the_sweep_only_when_asked():
    without = build_runs(make_plan(False, "all", 10))
    with_sweep = build_runs(make_plan(False, "all", 10, sweep=True))
    assert not [s for s in without if s.group == "sweep"]
    sweep = [s for s in with_sweep if s.group == "sweep"]
    assert len(sweep) == 54 and {s.seed for s in sweep} == {1, 2, 3}
    assert [s.key for s in with_sweep if s.group != "sweep"] == [s.key for s in without]


def test_a_reused_run_puts_its_trial_csv_and_team_picture_in_the_new_output(tmp_path):
    import shutil

    from liapq_ros.reproduce import run_all
    spec = next(s for s in quick_specs() if s.team_picture)
    cache = tmp_path / "cache"
    (first,), reused = run_all([spec], 1, tmp_path / "a" / "data", cache)
    assert reused == 0 and Path(first.picture_path).is_file() and Path(first.csv_path).is_file()
    csv_bytes, picture = Path(first.csv_path).read_bytes(), Path(first.picture_path).read_bytes()
    for name in ("b", "c"):             # c: the first output is gone, only the cache has them
        (again,), reused = run_all([spec], 1, tmp_path / name / "data", cache)
        assert reused == 1
        assert Path(again.csv_path).parent.is_relative_to(tmp_path / name / "data")
        assert Path(again.csv_path).read_bytes() == csv_bytes
        assert Path(again.picture_path) == tmp_path / name / "figures" / "teams" / Path(first.picture_path).name
        assert Path(again.picture_path).read_bytes() == picture
        shutil.rmtree(tmp_path / "a", ignore_errors=True)


def test_a_reused_run_takes_v_star_afresh(tmp_path):
    # An older cache could hold the V* of another game of the same size (its key ignored the walls).
    import pickle

    from liapq_ros import reproduce
    from liapq_ros.core.evaluation import solve_team_optimum
    spec = next(s for s in quick_specs() if s.group == "coordination" and s.algorithm == "liapq")
    cache = tmp_path / "cache"
    (first,), _ = reproduce.run_all([spec], 1, tmp_path / "a" / "data", cache)
    exact = solve_team_optimum(spec.game())
    assert first.v_star == exact.start_value
    path = reproduce._cache_path(cache, spec)
    payload = pickle.loads(path.read_bytes())
    payload["outcome"].v_star, payload["outcome"].expected_steps_star = -9.0, 99.0
    path.write_bytes(pickle.dumps(payload))
    (again,), reused = reproduce.run_all([spec], 1, tmp_path / "b" / "data", cache)
    assert reused == 1
    assert (again.v_star, again.expected_steps_star) == (exact.start_value, exact.expected_steps)
    assert again.v_pi == first.v_pi and again.iterations == first.iterations

"""The in-process engine (lock-step protocol), the referee, result tables (tables.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from liapq_ros.core.engine import Engine, RunConfig
from liapq_ros.core.evaluation import evaluate_joint_policy
from liapq_ros.core.errors import ParameterError
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LabeledAdaptivePlayQLearner, LearnerConfig, make_learner
from liapq_ros.core.relaxation import solve_relaxation
from liapq_ros.core.protocol import NO_ACTION, NO_STATE, ActionReply, TrialReport
from liapq_ros.core.referee import (HALT_MAX_ITERATIONS, HALT_MAX_TRIALS, HALT_SOLVED, Budget, TrialRecord,
                                    TrialReferee, choose_start_state)
from liapq_ros.core.results import TRIALS_CSV, TrialsCsvWriter, trials_csv_text
from liapq_ros.core.scenario import scenario_from_files
from liapq_ros.core.tables import learner_arrays, restore_learner, save_learner
from liapq_ros.core.world import WorldSimulation


def small_game(p: float = 0.9) -> GridGame:
    # 3 x 2, crossing: robot 0 (0,0) -> (2,1), robot 1 (2,0) -> (0,1)
    return GridGame(3, 2, ((0, 0), (2, 0)), ((2, 1), (0, 1)), success_probability=p)


def run_config(algorithm: str, seed: int = 3, game: GridGame | None = None, max_trials: int = 40,
               max_trial_steps: int = 60, verification_trials: int = 50, deployment_episodes: int = 0,
               **learner_kwargs) -> RunConfig:
    game = game or small_game()
    learners = tuple(LearnerConfig(robot_index=j, algorithm=algorithm, seed=seed, **learner_kwargs)
                     for j in range(game.num_robots))
    return RunConfig(game=game, learners=learners, world_seed=seed, max_trial_steps=max_trial_steps,
                     budget=Budget(max_trials=max_trials), verification_trials=verification_trials,
                     deployment_episodes=deployment_episodes)


def rows(records):
    return [r.csv_row() for r in records]


def assert_same_learner(a, b):
    assert a.records.keys() == b.records.keys()
    for s, ra in a.records.items():
        rb = b.records[s]
        assert np.array_equal(ra.q, rb.q), s
        assert np.array_equal(ra.updates, rb.updates)
        assert ra.total_updates == rb.total_updates
        assert list(ra.history.window) == list(rb.history.window)
        assert np.array_equal(ra.history.counts, rb.history.counts)
        assert np.array_equal(ra.new_successor_probability, rb.new_successor_probability)
        assert ra.transitions == rb.transitions
        assert np.array_equal(ra.reward_sums, rb.reward_sums)
    assert getattr(a, "solved", None) == getattr(b, "solved", None)
    assert getattr(a, "solved_at", None) == getattr(b, "solved_at", None)
    assert a.rng.bit_generator.state == b.rng.bit_generator.state
    assert a.stats.iterations == b.stats.iterations


def summary_without_wall_time(summary):
    d = summary.to_json_dict()
    d.pop("wall_s")
    return d


# --------------------------------------------------------------------------------------
# Reproducibility
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("algorithm", ["iapq", "liapq", "apq"])
def test_same_seed_same_run_bit_for_bit(algorithm):
    a = Engine(run_config(algorithm)).run()
    b = Engine(run_config(algorithm)).run()
    assert rows(a.referee.records) == rows(b.referee.records)
    assert summary_without_wall_time(a.summary) == summary_without_wall_time(b.summary)
    assert a.summary.v_pi_start == b.summary.v_pi_start
    for la, lb in zip(a.learners, b.learners):
        assert_same_learner(la, lb)
    assert a.summary.iterations > 0


@pytest.mark.parametrize("algorithm", ["iapq", "liapq", "apq"])
def test_different_seeds_differ(algorithm):
    a = Engine(run_config(algorithm, seed=3)).run()
    b = Engine(run_config(algorithm, seed=4)).run()
    assert rows(a.referee.records) != rows(b.referee.records) or any(
        a.learners[j].records.keys() != b.learners[j].records.keys()
        or any(not np.array_equal(a.learners[j].records[s].q, b.learners[j].records[s].q)
               for s in a.learners[j].records if s in b.learners[j].records)
        for j in range(2))


def test_world_seed_alone_changes_the_run():
    config = run_config("iapq", seed=3)
    other = RunConfig(game=config.game, learners=config.learners, world_seed=11,
                      max_trial_steps=config.max_trial_steps, budget=config.budget)
    a, b = Engine(config).run(), Engine(other).run()
    assert rows(a.referee.records) != rows(b.referee.records)


# --------------------------------------------------------------------------------------
# Quality of learned policies and budgets
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("algorithm", ["iapq", "liapq", "apq"])
@pytest.mark.parametrize("p", [0.99, 0.8])
def test_learned_policy_is_never_better_than_the_optimum(algorithm, p):
    result = Engine(run_config(algorithm, game=small_game(p), max_trials=30)).run()
    assert result.optimum is not None
    assert result.summary.v_pi_start <= result.summary.v_star_start + 1e-12
    assert result.evaluation.start_value == result.summary.v_pi_start
    assert 0.0 <= result.summary.reach_probability_pi <= 1.0
    assert result.summary.v_star_start == pytest.approx(result.optimum.start_value)


def test_iapq_stops_at_max_trials():
    result = Engine(run_config("iapq", max_trials=25)).run()
    assert result.summary.halt_reason == HALT_MAX_TRIALS
    assert not result.summary.halted
    assert result.summary.trials == 25 == len(result.referee.records)
    assert [r.trial for r in result.referee.records] == list(range(1, 26))
    # IAPQ trials all start in s0 and never label anything
    assert all(r.start_state == small_game().start_state for r in result.referee.records)
    assert result.summary.solved_states == [0, 0]


def test_max_iterations_budget():
    config = run_config("iapq", max_trials=0)
    config = RunConfig(game=config.game, learners=config.learners, world_seed=3, max_trial_steps=60,
                       budget=Budget(max_iterations=200))
    result = Engine(config).run()
    assert result.summary.halt_reason == HALT_MAX_ITERATIONS
    assert result.summary.iterations >= 200
    # it halts after the first trial that reaches the budget
    assert result.referee.records[-2].iterations < 200


def test_trial_lengths_respect_max_trial_steps():
    result = Engine(run_config("apq", max_trials=10, max_trial_steps=7)).run()
    assert all(1 <= r.length <= 7 for r in result.referee.records)
    assert result.summary.iterations == sum(r.length for r in result.referee.records)


def test_liapq_halts_by_itself_on_the_default_scenario():
    scenario = scenario_from_files(None)
    assert scenario.run.run_algorithm == "liapq"
    epsilon = scenario.run.learners[0].epsilon
    result = Engine(scenario.run).run()
    summary = result.summary
    assert summary.halted and summary.halt_reason == HALT_SOLVED
    assert all(learner.start_state_solved for learner in result.learners)
    assert summary.trials < scenario.run.budget.max_trials or scenario.run.budget.max_trials == 0
    assert summary.v_pi_start >= summary.v_star_start - epsilon
    assert summary.v_pi_start <= summary.v_star_start + 1e-12
    assert summary.reach_probability_pi >= 0.99
    assert math.isfinite(summary.expected_steps_pi)
    assert summary.solved_states == [len(learner.solved) for learner in result.learners]
    # the last trial's record shows every learner has solved s0
    assert all(result.referee.records[-1].start_state_solved)


def test_liapq_start_states_follow_the_proposals():
    # Trial 1 starts in s0; every later trial starts where choose_start_state says.
    engine = Engine(run_config("liapq", max_trials=30))
    referee = engine.referee
    decision = referee.first_trial()
    assert decision.start_state == engine.config.game.start_state
    for _ in range(30):
        reports = engine.run_trial(decision)
        expected = choose_start_state(reports, engine.config.game.start_state)
        decision = referee.decide(reports, 0.0)
        assert decision.start_state == expected
        if decision.halt_reason:
            break
        for report in reports:
            if report.proposal != NO_STATE:
                assert report.proposal not in engine.learners[report.robot].solved


def test_a_start_state_that_is_already_terminal():
    # Every robot starts on its goal. Either the game is refused as a configuration error
    # (SPEC: start and goal cells "all distinct"), or every algorithm runs: the trials are
    # empty and nothing crashes.
    try:
        game = GridGame(3, 2, ((0, 0), (2, 0)), ((0, 0), (2, 0)))
    except ParameterError as error:
        assert error.parameter in ("starts", "goals")
        return
    assert game.start_state == game.terminal_state
    for algorithm in ("iapq", "liapq", "apq"):
        result = Engine(run_config(algorithm, game=game, max_trials=3)).run()
        assert result.summary.trials <= 3
        assert result.summary.iterations == 0
        assert result.summary.v_pi_start == 0.0


def test_choose_start_state_rule():
    def report(robot, proposal, updates):
        return TrialReport(trial=1, robot=robot, steps=1, iterations=1, start_state_solved=False,
                           proposal=proposal, proposal_updates=updates, solved_states=0, known_states=1)

    assert choose_start_state([report(0, NO_STATE, 0), report(1, NO_STATE, 0)], 5) == 5
    assert choose_start_state([report(0, 7, 3), report(1, 9, 2)], 5) == 9     # fewest updates
    assert choose_start_state([report(0, 7, 2), report(1, 9, 2)], 5) == 7     # tie: lowest robot
    assert choose_start_state([report(1, 9, 2), report(0, 7, 2)], 5) == 7
    assert choose_start_state([report(0, NO_STATE, 0), report(1, 9, 4)], 5) == 9


def test_three_robots_on_a_10x10_grid_without_dense_tables():
    game = GridGame(10, 10, ((0, 0), (9, 0), (0, 9)), ((9, 9), (0, 9), (9, 0)), success_probability=0.9)
    assert game.num_joint_states == 10 ** 6
    engine = Engine(run_config("liapq", game=game, max_trials=3, max_trial_steps=100))
    decision = engine.referee.first_trial()
    steps = 0
    for _ in range(3):
        reports = engine.run_trial(decision)
        steps += max(r.steps for r in reports)
        decision = engine.referee.decide(reports, 0.0)
    assert len(engine.referee.records) == 3
    limit = 10 ** 6

    def big_arrays(obj, seen=None):
        seen = set() if seen is None else seen
        if id(obj) in seen:
            return []
        seen.add(id(obj))
        if isinstance(obj, np.ndarray):
            return [obj.shape] if obj.size > limit else []
        if isinstance(obj, dict):
            return [x for v in obj.values() for x in big_arrays(v, seen)]
        if isinstance(obj, (list, tuple, set, frozenset)):
            return [x for v in obj for x in big_arrays(v, seen)]
        if hasattr(obj, "__dict__") or hasattr(obj, "__slots__"):
            out = []
            for name in list(getattr(obj, "__dict__", {})) + list(getattr(type(obj), "__slots__", ())):
                if hasattr(obj, name):
                    out += big_arrays(getattr(obj, name), seen)
            return out
        return []

    for learner in engine.learners:
        assert 0 < len(learner.records) <= steps
        assert big_arrays(learner) == []
        for record in learner.records.values():
            assert record.q.shape == (4, 16)
    assert big_arrays(engine.world) == [] and big_arrays(engine.referee) == []
    assert big_arrays(game) == []


# --------------------------------------------------------------------------------------
# The lock-step protocol pieces
# --------------------------------------------------------------------------------------
def test_world_trial_protocol():
    game = small_game(1.0)
    world = WorldSimulation(game, seed=0, max_trial_steps=3)
    first = world.start_trial(1, game.start_state)
    assert first.step == 0 and first.joint_action == NO_ACTION and not first.has_transition
    assert first.next_state == game.start_state and not first.trial_end
    # both robots bump walls (robot 0 W, robot 1 E): nothing moves; ends after 3 steps
    replies = [ActionReply(1, 0, 0, 1, False), ActionReply(1, 0, 1, 0, False)]
    for step in (1, 2, 3):
        obs = world.advance(replies)
        assert obs.step == step and obs.joint_action == game.encode_action([1, 0])
        assert obs.state == obs.next_state == game.start_state
        assert obs.rewards == (game.step_reward, game.step_reward)
        assert obs.trial_end == (step == 3)
    with pytest.raises(RuntimeError):
        world.advance(replies)
    # every learner in a solved state: the trial ends without a transition
    world.start_trial(2, game.start_state)
    obs = world.advance([ActionReply(2, 0, 0, 0, True), ActionReply(2, 0, 1, 0, True)])
    assert obs.trial_end and obs.joint_action == NO_ACTION and not obs.terminal


def test_terminal_start_ends_the_trial_at_once():
    game = small_game()
    world = WorldSimulation(game, seed=0, max_trial_steps=3)
    obs = world.start_trial(1, game.terminal_state)
    assert obs.terminal and obs.trial_end


def test_referee_evaluates_unknown_states_with_the_relaxation_policy():
    # With empty tables every robot plays its relaxation's greedy action (lowest index on ties).
    game = small_game(0.9)
    engine = Engine(run_config("iapq", game=game))
    evaluation = engine.referee.evaluate([{}, {}])
    greedy = [np.argmax(solve_relaxation(game, j), axis=1) for j in range(2)]

    def policy(state):
        cells = game.robot_cells(state)
        return game.encode_action([int(greedy[j][cells[j]]) for j in range(2)])

    expected = evaluate_joint_policy(game, policy)
    assert evaluation == expected
    # a table entry overrides the fallback in its state
    s0 = game.start_state
    override = engine.referee.evaluate([{s0: 1}, {}])        # robot 0 bumps W in s0

    def policy2(state):
        a = game.decode_action(policy(state))
        return game.encode_action([1, a[1]]) if state == s0 else policy(state)

    assert override == evaluate_joint_policy(game, policy2)


def test_a_streaming_referee_keeps_one_record_and_writes_the_same_trials_csv(tmp_path):
    # The coordinator's referee hands each record to a sink (trials.csv) instead of keeping
    # it: same decisions, same rows, v_pi_start of a checkpoint included, one record held.
    game = small_game(0.9)
    engine = Engine(run_config("liapq", game=game))
    writer = TrialsCsvWriter(tmp_path)
    streaming = TrialReferee(game, "liapq", engine.referee.budget, record_sink=writer.write,
                             verification_trials=engine.referee.verification_required)
    decision = engine.referee.first_trial()
    for trial in range(1, 31):
        reports = engine.run_trial(decision)
        decision = engine.referee.decide(reports, 0.0)
        assert streaming.decide(reports, 0.0) == decision
        assert len(streaming.records) == 1 and streaming.trials_recorded == trial
        if trial in (10, 30):
            evaluation = engine.referee.evaluate([learner.policy_table() for learner in engine.learners])
            engine.referee.record_evaluation(evaluation)
            streaming.record_evaluation(evaluation)
    assert not (tmp_path / TRIALS_CSV).exists()        # nothing under the final name before the commit
    streaming.flush_records()
    assert streaming.records == [] and writer.rows == 30
    writer.commit()
    text = (tmp_path / TRIALS_CSV).read_text()
    assert text == trials_csv_text(engine.referee.records)
    v_pi_column = TrialRecord.CSV_FIELDS.index("v_pi_start")
    assert text.count("\n") == 31 and sum(1 for line in text.splitlines() if line.split(",")[v_pi_column]) == 3
    assert [p.name for p in tmp_path.iterdir()] == [TRIALS_CSV]


def test_a_discarded_trials_csv_leaves_no_file_and_a_new_writer_clears_stale_temporaries(tmp_path):
    (tmp_path / ".trials.csv.killed.tmp").write_text("trial\n1\n")     # a coordinator killed mid-run
    writer = TrialsCsvWriter(tmp_path)
    assert len(list(tmp_path.iterdir())) == 1                         # only the new writer's temporary
    writer.write(TrialRecord(trial=1, start_state=0, length=3, iterations=3, solved_states=(0, 0),
                             start_state_solved=(False, False)))
    writer.discard()
    assert list(tmp_path.iterdir()) == []


def test_a_summary_says_which_final_policies_its_evaluation_lacked():
    engine = Engine(run_config("liapq", game=small_game(0.9)))
    evaluation = engine.referee.evaluate([{}, {}])
    complete = engine.referee.summary(1, "max_trials", evaluation, None, 0.0, [])
    assert complete.to_json_dict()["final_policies_missing"] == []
    partial = engine.referee.summary(1, "max_trials", evaluation, None, 0.0, [], final_policies_missing=(1, 0))
    assert partial.to_json_dict()["final_policies_missing"] == [0, 1]


# --------------------------------------------------------------------------------------
# tables.py: saving and restoring learners
# --------------------------------------------------------------------------------------
def _run_trials(engine, decision, count):
    for _ in range(count):
        reports = engine.run_trial(decision)
        decision = engine.referee.decide(reports, 0.0)
    return decision


@pytest.mark.parametrize("algorithm", ["liapq", "iapq"])
def test_save_and_restore_learners_continue_identically(tmp_path, algorithm):
    # Without verification trials: a fresh referee continues the same trials (no referee state).
    config = run_config(algorithm, max_trials=0, exploration=0.2, verification_trials=0)
    a = Engine(config)
    decision = _run_trials(a, a.referee.first_trial(), 15)
    paths = [save_learner(learner, tmp_path / f"robot_{learner.robot}.npz") for learner in a.learners]

    b = Engine(config)
    for learner, path in zip(b.learners, paths):
        restore_learner(learner, path)
    for la, lb in zip(a.learners, b.learners):
        assert_same_learner(la, lb)
    b.world.rng.bit_generator.state = a.world.rng.bit_generator.state
    b.referee.next_start = decision.start_state      # the referee's record of the trial it commanded

    done = len(a.referee.records)
    decision_a = _run_trials(a, decision, 15)
    decision_b = _run_trials(b, decision, 15)
    assert rows(a.referee.records[done:]) == rows(b.referee.records)
    assert decision_a == decision_b
    for la, lb in zip(a.learners, b.learners):
        assert_same_learner(la, lb)
        assert la.policy_table() == lb.policy_table()
        if isinstance(la, LabeledAdaptivePlayQLearner):
            assert la.propose_start_state() == lb.propose_start_state()


def test_restore_into_a_used_learner_replaces_everything(tmp_path):
    config = run_config("liapq", max_trials=0, exploration=0.2)
    a = Engine(config)
    _run_trials(a, a.referee.first_trial(), 12)
    paths = [save_learner(learner, tmp_path / f"robot_{learner.robot}.npz") for learner in a.learners]
    other = RunConfig(game=config.game, learners=config.learners, world_seed=99,
                      max_trial_steps=config.max_trial_steps, budget=config.budget)
    b = Engine(other)
    _run_trials(b, b.referee.first_trial(), 7)           # learn something else first
    for learner, path in zip(b.learners, paths):
        restore_learner(learner, path)
    for la, lb in zip(a.learners, b.learners):
        assert_same_learner(la, lb)
        assert la.policy_table() == lb.policy_table()
        assert la.propose_start_state() == lb.propose_start_state()
        assert la.reachable_states() == lb.reachable_states()


def test_saved_tables_load_without_pickle(tmp_path):
    engine = Engine(run_config("liapq", max_trials=5))
    engine.run()
    learner = engine.learners[0]
    path = save_learner(learner, tmp_path / "sub" / "tables.npz")
    assert path.is_file()
    assert [p.name for p in path.parent.iterdir()] == ["tables.npz"]     # no temporary left
    with np.load(path, allow_pickle=False) as arrays:
        names = set(arrays.files)
        for name in names:
            assert arrays[name].dtype != object
        assert np.array_equal(arrays["states"], np.array(list(learner.records), dtype=np.int64))
        assert np.array_equal(arrays["relaxation_q"], learner.relaxation_q)
    assert names >= set(learner_arrays(learner))


def test_restore_refuses_another_configuration(tmp_path):
    game = small_game()
    learner = make_learner(game, LearnerConfig(robot_index=0, seed=1))
    learner.observe(game.start_state, 0, -0.04, game.start_state)
    path = save_learner(learner, tmp_path / "t.npz")
    other = make_learner(game, LearnerConfig(robot_index=0, seed=2))
    with pytest.raises(ValueError):
        restore_learner(other, path)


def test_forgotten_labels_are_decided_again():
    # A LIAPQ run to its halt; then robot 0 forgets its labels (as after a partner's
    # restart): s0 is no longer solved for it, the run goes on, and labeling solves s0 again.
    config = run_config("liapq", max_trials=0)
    engine = Engine(config)
    first = engine.run(compute_optimum=False)
    assert first.summary.halted
    learner = engine.learners[0]
    solved = learner.num_solved
    assert solved > 0 and learner.start_state_solved
    assert learner.forget_labels() == solved
    assert learner.num_solved == 0 and not learner.start_state_solved
    decision = engine.referee.first_trial()
    for _ in range(5000):
        reports = engine.run_trial(decision)
        if all(r.start_state_solved for r in reports):
            break
        decision = engine.referee.decide(reports, 0.0)
    assert learner.start_state_solved and learner.num_solved > 0

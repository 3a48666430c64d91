"""
Coordination: the Bellman-error labeling, verification trials, deployment, diagnostics.

Hand-made cases with exact values first, then properties of whole runs on the pocket game
(config/pocket.yaml: a one-cell-wide corridor with one side pocket, where one robot must
step aside for the other), where the paper's rule certifies teams that never arrive.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from liapq_ros.core.deployment import summarize_outcomes, wilson_interval
from liapq_ros.core.diagnostics import learner_view, most_likely_path
from liapq_ros.core.engine import Engine, RunConfig
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LearnerConfig, make_learner
from liapq_ros.core.protocol import VERIFICATION_LOOP_VISITS, TrialKind, TrialOutcome, TrialReport
from liapq_ros.core.referee import HALT_MAX_TRIALS, HALT_SOLVED, Budget, TrialReferee
from liapq_ros.core.scenario import scenario_from_files
from liapq_ros.core.tables import load_learner, save_learner
from liapq_ros.core.world import WorldSimulation
from rosgraph_util import CONFIG

E, W, N, S = 0, 1, 2, 3
S1, S2, S3, TERMINAL = 1, 2, 3, 4
#: The hand-made cases here are of the paper's learners (test_team_coordination.py: the team's)
PAPER_PLAY = "adaptive_play"


def chain_game() -> GridGame:
    """Return the labeling tests' chain: robot 1 sits on its goal (0,0), robot 0 goes (1,0) -> (4,0)."""
    return GridGame(5, 1, ((1, 0), (0, 0)), ((4, 0), (0, 0)), success_probability=1.0, discount=0.9)


def chain_learner(labeling: str):
    config = LearnerConfig(robot_index=0, algorithm="liapq", epsilon=0.1, labeling=labeling, coordination=PAPER_PLAY)
    return make_learner(chain_game(), config)


def stale_chain(labeling: str):
    """
    Return a learner whose S2 was learned while S3 looked good, then S3 turned out bad.

    40 x (S2, E) -> S3 with S3 unknown: Q(S2, E, W) = -0.04 + 0.9 Q*(S3, E) = -0.076 exactly.
    Then 40 x (S3, E) -> terminal with reward -0.3 (as if it always collided):
    Q(S3, E, W) = (-0.04 + 40 x -0.3) / 41 = -0.293659; S3's best is now N/S, Q* = -0.076.
    """
    learner = chain_learner(labeling)
    for _ in range(40):
        learner.observe(S2, E + 4 * W, -0.04, S3)
    for _ in range(40):
        learner.observe(S3, E + 4 * W, -0.3, TERMINAL)
    return learner


# --------------------------------------------------------------------------------------
# Bellman error and backups (labeling = bellman)
# --------------------------------------------------------------------------------------
def test_the_bellman_error_of_a_stale_value_by_hand():
    learner = stale_chain("bellman")
    assert learner.records[S3].q[E, W] == pytest.approx((-0.04 - 12.0) / 41, abs=1e-12)
    assert learner.state_value(S3) == pytest.approx(-0.076, abs=1e-12)        # N and S keep Q*
    # S2: V = U(E) = -0.076; backups: E -> -0.04 + 0.9 V(S3) = -0.1084; the others are not
    # observed and keep Q*: N, S -0.1084, W -0.13756. Error |-0.076 - (-0.1084)| = 0.0324.
    assert learner.state_value(S2) == pytest.approx(-0.076, abs=1e-12)
    backups = learner.model_backups(S2)
    assert backups[E, W] == pytest.approx(-0.1084, abs=1e-12)
    assert np.isnan(backups[N, W]) and np.isnan(backups[E, E])
    assert learner.bellman_error(S2) == pytest.approx(0.0324, abs=1e-12)
    assert learner.bellman_tolerance == pytest.approx(0.01, abs=1e-15)       # eps (1 - gamma)


def test_the_paper_rule_calls_a_stale_state_converged_and_the_bellman_rule_does_not():
    paper, bellman = stale_chain("paper"), stale_chain("bellman")
    # The bound test alone: Pr(Z | S2, E) = 0.9^39, lower(E) + eps/2 = -0.0742 >= max upper - eps/2
    assert paper.summary(S2).converged and paper.converged(S2)
    assert bellman.summary(S2).converged and not bellman.converged(S2)


def test_a_failed_check_solved_backs_up_the_states_it_examined():
    learner = stale_chain("bellman")
    assert not learner.check_solved(S2)
    # S2 was examined and failed: Q(S2, E, W) <- its backup, the model's value
    assert learner.records[S2].q[E, W] == pytest.approx(-0.1084, abs=1e-12)
    assert learner.bellman_error(S2) == pytest.approx(0.0, abs=1e-12)
    # The paper's rule changes no value in CheckSolved
    paper = stale_chain("paper")
    paper.check_solved(S2)
    assert paper.records[S2].q[E, W] == pytest.approx(-0.076, abs=1e-12)


def test_a_consistent_chain_is_labeled_by_both_rules():
    for labeling in ("paper", "bellman"):
        learner = chain_learner(labeling)
        for state in (S3, S2, S1):      # 40 successful E moves in each state, from the end back
            for _ in range(40):
                learner.observe(state, E + 4 * W, -0.04, state + 1)
        assert learner.bellman_error(S1) == pytest.approx(0.0, abs=1e-12), labeling
        assert learner.check_solved(S1), labeling
        assert learner.solved == {S1, S2, S3}
        assert learner.solved_at == {S1: 1, S2: 1, S3: 1}      # labeled at the end of trial 1


def stale_side_action(labeling: str):
    """
    Return a learner whose S2 has a fresh greedy action (E) and a stale other one (W).

    40 x (S3, E) -> terminal: Q(S3, E, W) = -0.04 exactly. 40 x (S2, E) -> S3:
    Q(S2, E, W) = -0.04 + 0.9 (-0.04) = -0.076, its backup too. 40 x (S2, W) -> S1 while S1
    is unknown: Q(S2, W, W) = -0.04 + 0.9 Q*(S1, E) = -0.04 + 0.9 (-0.1084) = -0.13756.
    Then 40 x (S1, E) -> S2 with reward -0.3 (as if it always collided): V(S1) is now
    Q*(S1, N) = -0.04 + 0.9 (-0.1084) = -0.13756 (N and S unobserved), so W's backup in S2
    is -0.04 + 0.9 (-0.13756) = -0.163804: W's Q-value is 0.026244 too high. S2's value,
    -0.076 (E), and its backup agree.
    """
    learner = chain_learner(labeling)
    for _ in range(40):
        learner.observe(S3, E + 4 * W, -0.04, TERMINAL)
    for _ in range(40):
        learner.observe(S2, E + 4 * W, -0.04, S3)
    for _ in range(40):
        learner.observe(S2, W + 4 * W, -0.04, S1)
    for _ in range(40):
        learner.observe(S1, E + 4 * W, -0.3, S2)
    return learner


def test_the_q_value_bellman_error_of_a_stale_side_action_by_hand():
    learner = stale_side_action("bellman_q")
    assert learner.records[S2].q[W, W] == pytest.approx(-0.13756, abs=1e-12)
    assert learner.state_value(S1) == pytest.approx(-0.13756, abs=1e-12)
    backups = learner.model_backups(S2)
    assert backups[E, W] == pytest.approx(-0.076, abs=1e-12) and backups[W, W] == pytest.approx(-0.163804, abs=1e-12)
    assert learner.greedy_action(S2) == E and learner.state_value(S2) == pytest.approx(-0.076, abs=1e-12)
    assert learner.bellman_error(S2) == pytest.approx(0.0, abs=1e-12)            # the value's: E is fresh
    assert learner.q_bellman_error(S2) == pytest.approx(0.026244, abs=1e-12)     # W's Q-value is not
    assert learner.summary(S2).converged                                        # the bound test passes


def test_a_stale_side_action_is_labeled_by_the_value_test_and_not_by_the_q_value_test():
    value_test, q_test = stale_side_action("bellman"), stale_side_action("bellman_q")
    assert value_test.converged(S2) and value_test.check_solved(S2)
    assert value_test.solved == {S2, S3}
    assert value_test.records[S2].q[W, W] == pytest.approx(-0.13756, abs=1e-12)    # left stale under the label
    assert not q_test.converged(S2) and not q_test.check_solved(S2)
    assert q_test.solved == set()
    # The failed check backed S2 up: W now has its model's value, and the next check labels S2.
    assert q_test.records[S2].q[W, W] == pytest.approx(-0.163804, abs=1e-12)
    assert q_test.q_bellman_error(S2) == pytest.approx(0.0, abs=1e-12)
    assert q_test.check_solved(S2) and q_test.solved == {S2, S3}


def test_the_q_value_test_labels_a_consistent_chain_as_the_value_test_does():
    learner = chain_learner("bellman_q")
    for state in (S3, S2, S1):
        for _ in range(40):
            learner.observe(state, E + 4 * W, -0.04, state + 1)
    assert learner.q_bellman_error(S1) == pytest.approx(0.0, abs=1e-12)
    assert learner.check_solved(S1) and learner.solved == {S1, S2, S3}


# --------------------------------------------------------------------------------------
# Verification trials: a hand-made deadlock in front of a door
# --------------------------------------------------------------------------------------
def door_game() -> GridGame:
    """3 x 3, a wall at y = 1 with the door (1, 1); robot 0 (0,0) -> (0,2), robot 1 (2,0) -> (2,2)."""
    return GridGame(3, 3, ((0, 0), (2, 0)), ((0, 2), (2, 2)), obstacles=frozenset({(0, 1), (2, 1)}),
                    success_probability=1.0)


def deadlocked_team():
    """
    Return two learners that have labeled s0 solved and wait for each other there forever.

    Each one's history says the other steps towards the door (robot 1 W, robot 0 E), and a
    collision there cost -0.3; so each best-responds by waiting (a move into the edge: robot
    0 W, robot 1 E). Frozen, neither ever moves.
    """
    game = door_game()
    s0 = game.start_state
    team = [make_learner(game, LearnerConfig(robot_index=j, algorithm="liapq", coordination=PAPER_PLAY))
            for j in range(2)]
    for _ in range(10):      # both stepped towards the door at once and collided
        for learner in team:
            learner.observe(s0, game.encode_action([E, W]), -0.3, s0)
    for learner in team:
        assert learner.greedy_action(s0) == (W if learner.robot == 0 else E)     # wait
        learner.solved.add(s0)      # as if labeling had certified it
    return game, team


def run_trial(world, team, trial, kind, start=None):
    observation = world.start_trial(trial, world.game.start_state if start is None else start, kind)
    while True:
        replies = [learner.handle(observation) for learner in team]
        if observation.trial_end:
            return observation, replies
        observation = world.advance(replies)


def test_a_frozen_deadlock_fails_its_verification_trial_and_loses_its_labels():
    game, team = deadlocked_team()
    world = WorldSimulation(game, seed=1, max_trial_steps=500)
    draws_before = [learner.rng.bit_generator.state for learner in team]
    updates_before = [learner.records[game.start_state].total_updates for learner in team]
    last, reports = run_trial(world, team, 1, TrialKind.VERIFY)
    # The world ends the trial when s0 comes back the 11th time: 10 steps, no arrival
    assert last.trial_end and not last.terminal
    assert world.outcome == TrialOutcome(trial=1, kind=TrialKind.VERIFY, steps=VERIFICATION_LOOP_VISITS,
                                         reached_terminal=False, collisions=0,
                                         discounted_return=sum(-0.04 * 0.9 ** t for t in range(10)))
    assert world.iterations == VERIFICATION_LOOP_VISITS        # a failed verification is learned from
    for learner, before, updates in zip(team, draws_before, updates_before):
        assert learner.rng.bit_generator.state == before          # the frozen policy draws nothing
        assert not learner.start_state_solved and learner.solved == set()
        # ... and the learner learned from the 10 waits (the other waited: W/E each time)
        record = learner.records[game.start_state]
        assert record.total_updates == updates + VERIFICATION_LOOP_VISITS
    assert all(isinstance(r, TrialReport) and not r.start_state_solved for r in reports)
    assert [r.steps for r in reports] == [VERIFICATION_LOOP_VISITS] * 2


def test_the_others_waiting_goes_into_the_histories_and_breaks_the_deadlock():
    game, team = deadlocked_team()
    world = WorldSimulation(game, seed=1, max_trial_steps=500)
    run_trial(world, team, 1, TrialKind.VERIFY)
    s0 = game.start_state
    # robot 0 saw robot 1 wait (E) ten times: its window is all E now, and so it moves
    assert list(team[0].records[s0].history.window) == [E] * 10
    assert list(team[1].records[s0].history.window) == [W] * 10
    assert team[0].greedy_action(s0) == E and team[1].greedy_action(s0) == W


def passing_door_team(value_check: bool):
    """Return a team trained to the halt on the door game (p = 1: all frozen trials alike), value check on or off."""
    game = door_game()
    config = RunConfig(game, tuple(LearnerConfig(j, seed=2, verification_value_check=value_check) for j in range(2)),
                       world_seed=2, budget=Budget(max_trials=20_000), deployment_episodes=0, verification_trials=0)
    engine = Engine(config)      # the paper's halt: no verification trial yet
    result = engine.run()
    assert result.summary.halted and result.summary.reach_probability_pi == 1.0
    return game, engine.learners


def test_the_value_check_keeps_the_labels_of_a_team_that_gets_what_it_claims():
    game, team = passing_door_team(value_check=True)
    world = WorldSimulation(game, seed=9, max_trial_steps=500)
    last, _ = run_trial(world, team, 1, TrialKind.VERIFY)
    steps = last.step
    # p = 1 and no collision: this robot's return is -0.04 (1 + 0.9 + ... + 0.9^(steps - 1)), exactly summed
    expected = 0.0
    for t in range(steps):
        expected += 0.9 ** t * -0.04
    assert [learner.verification_returns for learner in team] == [[pytest.approx(expected, abs=1e-15)]] * 2
    for trial in range(2, 41):
        run_trial(world, team, trial, TrialKind.VERIFY)
    for learner in team:
        assert learner.start_state_solved and learner.stats.value_check_failures == 0
        assert len(learner.verification_returns) == 40
        # what it claims is what the team gets (within eps / 2 = 0.05: the check passes)
        assert abs(max(learner.utilities(game.start_state)) - expected) < 0.05


@pytest.mark.parametrize("value_check", [True, False])
def test_the_value_check_drops_the_labels_of_a_learner_that_claims_more_than_its_team_gets(value_check):
    game, team = passing_door_team(value_check)
    s0 = game.start_state
    team[0].records[s0].q += 1.0        # the same greedy action; V_0(s0) claims 1 more than the team gets
    team[0].records[s0].utilities = team[0].records[s0].summary = team[0].records[s0].greedy_successors = None
    world = WorldSimulation(game, seed=9, max_trial_steps=500)
    for trial in range(1, 20):          # 19 frozen trials: too few to test
        run_trial(world, team, trial, TrialKind.VERIFY)
        assert all(learner.start_state_solved for learner in team)
    _, reports = run_trial(world, team, 20, TrialKind.VERIFY)
    assert reports[1].start_state_solved and team[1].stats.value_check_failures == 0
    if value_check:
        assert not reports[0].start_state_solved and not team[0].start_state_solved
        assert team[0].stats.value_check_failures == 1 and team[0].verification_returns == []
    else:
        assert reports[0].start_state_solved and team[0].verification_returns == []


def test_a_learning_trial_ends_the_run_of_verification_returns():
    game, team = passing_door_team(value_check=True)
    world = WorldSimulation(game, seed=9, max_trial_steps=500)
    for trial in range(1, 4):
        run_trial(world, team, trial, TrialKind.VERIFY)
    run_trial(world, team, 4, TrialKind.VERIFY_PLAY)       # deployed: not a sample of the frozen team
    assert [len(learner.verification_returns) for learner in team] == [3, 3]
    run_trial(world, team, 5, TrialKind.LEARN)
    assert [learner.verification_returns for learner in team] == [[], []]


def test_a_passing_team_keeps_its_labels_and_changes_nothing_in_a_verification_trial():
    # The door game has p = 1: a frozen team that passed once passes every time. A halted
    # run's team passed its frozen verification trials, so one more must pass and change nothing.
    game = door_game()
    config = RunConfig(game, tuple(LearnerConfig(j, seed=2) for j in range(2)), world_seed=2,
                       budget=Budget(max_trials=20_000), deployment_episodes=0)
    engine = Engine(config)
    result = engine.run()
    assert result.summary.halted and result.summary.reach_probability_pi == 1.0
    team = engine.learners
    before = [{s: (r.q.copy(), list(r.history.window)) for s, r in learner.records.items()} for learner in team]
    labels = [set(learner.solved) for learner in team]
    last, reports = run_trial(WorldSimulation(game, seed=9, max_trial_steps=500), team, 1, TrialKind.VERIFY)
    assert last.terminal
    for learner, tables, solved in zip(team, before, labels):
        assert learner.solved == solved and learner.start_state_solved
        assert set(learner.records) == set(tables)
        for state, (q, window) in tables.items():
            assert np.array_equal(learner.records[state].q, q) and list(learner.records[state].history.window) == window
    assert all(report.start_state_solved for report in reports)


def test_a_learning_trial_ends_when_all_stand_in_solved_states_a_verification_trial_does_not():
    game, team = deadlocked_team()
    world = WorldSimulation(game, seed=1, max_trial_steps=500)
    last, _ = run_trial(world, team, 1, TrialKind.LEARN)
    assert last.step == 1 and last.trial_end and world.outcome.steps == 0     # stopped at once, no move
    last, _ = run_trial(world, team, 2, TrialKind.VERIFY)
    assert world.outcome.steps == VERIFICATION_LOOP_VISITS


# --------------------------------------------------------------------------------------
# The referee's stopping rule
# --------------------------------------------------------------------------------------
def reports_for(trial, solved, steps=5, robots=2):
    return [TrialReport(trial=trial, robot=j, steps=steps, iterations=100 + trial, start_state_solved=solved,
                        proposal=-1, proposal_updates=0, solved_states=3, known_states=9) for j in range(robots)]


def test_the_referee_verifies_n_times_in_a_row_first_deployed_then_frozen():
    game = door_game()
    referee = TrialReferee(game, "liapq", Budget(), verification_trials=4)
    decision = referee.decide(reports_for(1, solved=True), 0.0)      # Definition 3 holds: test the team
    kinds = [decision.kind]
    for trial in range(2, 6):
        assert decision.halt_reason is None and decision.start_state == game.start_state
        decision = referee.decide(reports_for(trial, solved=True, steps=7), 0.0)
        kinds.append(decision.kind)
    # The frozen trials come last, together: the deployed ones change the histories, so only
    # then do all frozen trials test the one greedy policy the halt leaves.
    assert kinds[:4] == [TrialKind.VERIFY_PLAY, TrialKind.VERIFY_PLAY, TrialKind.VERIFY, TrialKind.VERIFY]
    assert decision.halt_reason == HALT_SOLVED
    assert (referee.verification_trials, referee.verification_failures, referee.verification_steps) == (4, 0, 28)
    assert [r.kind for r in referee.records] == ["learn", "verify_play", "verify_play", "verify", "verify"]


@pytest.mark.parametrize("required, kinds", [(1, "F"), (2, "DF"), (3, "DFF"), (5, "DDFFF")])
def test_an_odd_number_of_verification_trials_has_one_frozen_trial_more(required, kinds):
    game = door_game()
    referee = TrialReferee(game, "liapq", Budget(), verification_trials=required)
    decision = referee.decide(reports_for(1, solved=True), 0.0)
    commanded = []
    for trial in range(2, required + 2):
        commanded.append("D" if decision.kind == TrialKind.VERIFY_PLAY else "F")
        decision = referee.decide(reports_for(trial, solved=True), 0.0)
    assert "".join(commanded) == kinds and decision.halt_reason == HALT_SOLVED


def test_a_failed_verification_sends_the_team_back_to_learning_and_the_count_starts_again():
    game = door_game()
    referee = TrialReferee(game, "liapq", Budget(), verification_trials=2)
    decision = referee.decide(reports_for(1, solved=True), 0.0)
    assert decision.kind == TrialKind.VERIFY_PLAY
    decision = referee.decide(reports_for(2, solved=True), 0.0)
    assert decision.kind == TrialKind.VERIFY
    decision = referee.decide(reports_for(3, solved=False), 0.0)          # the frozen team failed
    assert decision.kind == TrialKind.LEARN and decision.halt_reason is None
    decision = referee.decide(reports_for(4, solved=True), 0.0)           # Definition 3 again
    assert decision.kind == TrialKind.VERIFY_PLAY
    decision = referee.decide(reports_for(5, solved=True), 0.0)
    decision = referee.decide(reports_for(6, solved=True), 0.0)
    assert decision.halt_reason == HALT_SOLVED
    assert (referee.verification_trials, referee.verification_failures) == (4, 1)      # trials 2, 3, 5, 6


def test_without_verification_the_referee_halts_at_definition_3_and_a_budget_beats_verification():
    game = door_game()
    assert TrialReferee(game, "liapq", Budget()).decide(reports_for(1, True), 0.0).halt_reason == HALT_SOLVED
    referee = TrialReferee(game, "liapq", Budget(max_trials=2), verification_trials=10)
    assert referee.decide(reports_for(1, True), 0.0).kind == TrialKind.VERIFY_PLAY
    assert referee.decide(reports_for(2, True), 0.0).halt_reason == HALT_MAX_TRIALS


# --------------------------------------------------------------------------------------
# Deployment
# --------------------------------------------------------------------------------------
def test_the_wilson_interval_by_hand():
    low, high = wilson_interval(200, 200)
    assert low == pytest.approx(0.981154, abs=1e-6) and high == 1.0
    low, high = wilson_interval(5, 10)
    assert (low, high) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_deployment_statistics_of_given_episodes():
    outcomes = [TrialOutcome(1, TrialKind.PLAY, 4, True, 0, -0.1), TrialOutcome(2, TrialKind.PLAY, 6, True, 2, -0.3),
                TrialOutcome(3, TrialKind.PLAY, 500, False, 1, -0.4)]
    report = summarize_outcomes(outcomes)
    assert (report.episodes, report.successes) == (3, 2)
    assert report.success_rate == pytest.approx(2 / 3)
    assert report.mean_steps == 5.0 and report.collisions_per_episode == 1.0
    assert report.mean_return == pytest.approx(-0.8 / 3)


def pocket_run(seed: int, **overrides) -> Engine:
    values = [("seed", seed), *overrides.items()]
    return Engine(scenario_from_files([CONFIG / "pocket.yaml"], values).run)


def test_deployment_leaves_the_learners_as_they_are_and_repeats_for_a_seed():
    engine = pocket_run(1, deployment_episodes=0)
    engine.run()
    tables = [learner.policy_table() for learner in engine.learners]
    windows = [{s: list(r.history.window) for s, r in learner.records.items()} for learner in engine.learners]
    a = engine.deploy(40, seed=7)
    b = engine.deploy(40, seed=7)
    assert a == b
    assert [learner.policy_table() for learner in engine.learners] == tables
    assert [{s: list(r.history.window) for s, r in learner.records.items()} for learner in engine.learners] == windows
    assert a.episodes == 40 and 0.0 <= a.success_rate <= 1.0


# --------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------
def test_the_most_likely_path_of_a_deadlock_loops_at_once():
    game, team = deadlocked_team()
    path = most_likely_path(game, team)
    assert path.states == (game.start_state, game.start_state)
    assert path.loops and path.loop_start == 0 and not path.reached_terminal
    assert path.loop_states == (game.start_state,)
    assert path.actions == ((W, E),)


def test_a_learner_view_names_what_decides_its_label():
    game, team = deadlocked_team()
    view = learner_view(team[0], game.start_state)
    assert view["greedy_action"] == "W" and view["history"] == ["W"] * 10
    assert view["pi_hat"] == {"W": 1.0}
    assert view["solved"] is True and view["solved_after_trial"] is None     # labeled by hand here
    assert set(view) >= {"q", "upper", "lower", "new_successor_probability", "bellman_error", "tr_successors"}


# --------------------------------------------------------------------------------------
# Whole runs on the pocket game: the paper's rule and the default one
# --------------------------------------------------------------------------------------
def test_the_paper_rule_certifies_a_pocket_team_that_never_arrives():
    engine = pocket_run(3, labeling="paper", verification_trials=0, deployment_episodes=0, coordination=PAPER_PLAY)
    result = engine.run()
    assert result.summary.halted
    assert result.summary.reach_probability_pi < 0.01          # the frozen team never gets through
    assert most_likely_path(engine.config.game, engine.learners).loops


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_the_default_rule_leaves_a_pocket_team_that_gets_through(seed):
    result = pocket_run(seed, deployment_episodes=100).run()
    summary = result.summary
    assert summary.halted and summary.halt_reason == HALT_SOLVED
    assert summary.verification_trials >= 1000
    assert summary.v_star_start - summary.v_pi_start <= 0.1
    assert summary.reach_probability_pi >= 0.99
    assert summary.deployment["success_rate"] >= 0.99


def test_every_frozen_trial_of_the_passing_series_tests_the_team_the_halt_leaves():
    engine = pocket_run(1, deployment_episodes=0, verification_trials=40)

    def histories():
        return [{s: tuple(r.history.window) for s, r in learner.records.items()} for learner in engine.learners]

    series = []          # (kind, histories after the trial) of the verification trials in a row

    def progress(referee, reports):
        kind = referee.records[-1].kind
        if kind == "learn" or referee.verified_in_a_row == 0:
            series.clear()
        else:
            series.append((kind, histories()))

    result = engine.run(progress=progress)
    assert result.summary.halt_reason == HALT_SOLVED and len(series) == 40
    assert [kind for kind, _ in series] == ["verify_play"] * 20 + ["verify"] * 20
    final = histories()
    assert all(seen == final for kind, seen in series if kind == "verify")
    assert series[0][1] != final        # the deployed trials did change what the team believes


# --------------------------------------------------------------------------------------
# Table files of format 2
# --------------------------------------------------------------------------------------
def test_a_table_file_keeps_the_model_and_the_labels_and_knows_its_game(tmp_path):
    engine = pocket_run(1, deployment_episodes=0)
    engine.run()
    learner = engine.learners[0]
    path = save_learner(learner, tmp_path / "robot_0_tables.npz")
    loaded = load_learner(engine.config.game, path)
    assert loaded.config == learner.config
    assert loaded.solved == learner.solved and loaded.solved_at == learner.solved_at
    for state, record in learner.records.items():
        assert np.array_equal(loaded.records[state].reward_sums, record.reward_sums)
        assert loaded.records[state].transitions == record.transitions
    assert loaded.policy_table() == learner.policy_table()
    other = GridGame(5, 2, ((0, 0), (4, 0)), ((4, 0), (0, 0)), obstacles=frozenset({(0, 1), (1, 1), (3, 1), (4, 1)}),
                     success_probability=0.9)
    with pytest.raises(ValueError, match="learned on another game"):
        load_learner(other, path)


def test_a_run_config_knows_the_stopping_rule_defaults():
    config = RunConfig(door_game(), tuple(LearnerConfig(j) for j in range(2)))
    assert config.verification_trials == 1000 and config.deployment_episodes == 200
    assert LearnerConfig(0).labeling == "bellman" and LearnerConfig(0).verification_value_check
    assert math.isclose(door_game().discount, 0.9)


# --------------------------------------------------------------------------------------
# liapq train --out / play / trace (in-process)
# --------------------------------------------------------------------------------------

POCKET = str(CONFIG / "pocket.yaml")


def test_train_then_play_and_trace_a_pocket_team(tmp_path, cli):
    out_dir = tmp_path / "pocket"
    status, out, _ = cli(["train", "--params-file", POCKET, "--out", str(out_dir), "--json"])
    assert status == 0
    summary = json.loads(out)
    assert summary["deployment"]["episodes"] == 200 and summary["verification_trials"] >= 1000
    assert (out_dir / "team.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    status, out, _ = cli(["play", "--params-file", POCKET, "--tables", str(out_dir), "--json"])
    assert status == 0
    played = json.loads(out)
    # the summary's deployment is the same episodes (seed 1, 200 episodes) played from the files
    assert {k: played[k] for k in summary["deployment"]} == summary["deployment"]
    assert played["v_pi_start"] == summary["v_pi_start"]
    status, out, _ = cli(["play", "--params-file", POCKET, "--tables", str(out_dir), "--episodes", "30",
                          "--seed", "5", "--out", str(out_dir / "play")])
    assert status == 0 and "success" in out and "30 episodes" in out
    assert json.loads((out_dir / "play" / "play_summary.json").read_text())["episodes"] == 30
    status, out, _ = cli(["trace", "--params-file", POCKET, "--tables", str(out_dir)])
    assert status == 0 and "reaches the goals" in out and "Bellman error" in out


def test_trace_shows_where_a_team_of_the_paper_rule_loops(tmp_path, cli):
    out_dir = tmp_path / "paper"
    status, _, _ = cli(["train", "--params-file", POCKET, "--set", "seed=3", "--set", "labeling=paper",
                        "--set", "verification_trials=0", "--set", "deployment_episodes=0",
                        "--set", f"coordination={PAPER_PLAY}", "--out", str(out_dir)])
    assert status == 0
    status, out, _ = cli(["trace", "--params-file", POCKET, "--tables", str(out_dir), "--json"])
    trace = json.loads(out)
    assert not trace["reached_terminal"] and trace["loop_start"] is not None
    assert all(view["solved"] for views in trace["states"] for view in views)     # certified, yet looping


@pytest.mark.parametrize("argv, names", [
    (["play", "--params-file", POCKET, "--tables", "/nonexistent"], ("--tables", "does not exist")),
    (["play", "--params-file", POCKET, "--tables", ".", "--episodes", "0"], ("--episodes", ">= 1")),
    (["trace", "--params-file", POCKET, "--tables", "/nonexistent"], ("--tables",)),
])
def test_play_and_trace_refuse_bad_input_with_one_line(cli, argv, names):
    status, out, err = cli(argv)
    assert status == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and all(name in err for name in names)


def test_tables_of_another_game_are_refused_with_one_line(tmp_path, cli):
    out_dir = tmp_path / "pocket"
    cli(["train", "--params-file", POCKET, "--set", "deployment_episodes=0", "--out", str(out_dir)])
    status, _, err = cli(["play", "--params-file", POCKET, "--set", "success_probability=0.9",
                          "--tables", str(out_dir)])
    assert status == 2 and "learned on another game" in err and len(err.strip().splitlines()) == 1

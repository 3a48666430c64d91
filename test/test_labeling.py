"""LIAPQ labeling (SPEC section 4): bounds, Converged, Tr, CheckSolved (Algorithm 1)."""

from __future__ import annotations

import numpy as np
import pytest

from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LabeledAdaptivePlayQLearner, LabelingSummary, LearnerConfig, make_learner
from liapq_ros.core.protocol import NO_STATE

E, W, N, S = 0, 1, 2, 3
EW = E + 4 * W          # joint action (robot 0: E, robot 1: W); a_-0 = W = 1

# The chain game: a 5 x 1 corridor, robot 1 sits on its goal (0,0), robot 0 goes from
# (1,0) to (4,0). With robot 1 in cell 0 the joint state index is robot 0's cell:
#   s1 = 1 -> s2 = 2 -> s3 = 3 -> terminal 4.
# Robot 0's relaxation for p = 1, gamma = 0.9, r = -0.04 (distance d to cell 4):
#   V_0 = 0, V_1 = -0.04, V_2 = -0.076, V_3 = -0.1084, V_4 = -0.13756
#   Q*(3, E) = -0.04, Q*(3, W) = -0.04 + 0.9 V_2 = -0.1084, Q*(3, N) = Q*(3, S) = -0.076
# U_L = R_L / (1 - gamma) = -0.3 / 0.1 = -3.
S1, S2, S3, TERMINAL = 1, 2, 3, 4


def chain_game(p: float = 1.0) -> GridGame:
    return GridGame(5, 1, ((1, 0), (0, 0)), ((4, 0), (0, 0)), success_probability=p, discount=0.9)


def liapq(game=None, **kwargs) -> LabeledAdaptivePlayQLearner:
    config = dict(robot_index=0, algorithm="liapq", epsilon=0.1, delta=0.15, smoothing=0.1,
                  memory=10, sample_size=5, coordination="adaptive_play")
    config.update(kwargs)
    learner = make_learner(game or chain_game(), LearnerConfig(**config))
    assert isinstance(learner, LabeledAdaptivePlayQLearner)
    return learner


def drive(learner, state, times, reward=-0.04):
    """Observe ``times`` successful E moves from ``state`` (robot 1 bumps W into the wall)."""
    for _ in range(times):
        learner.observe(state, EW, reward, state + 1)


def test_chain_game_indices():
    game = chain_game()
    assert game.start_state == S1 and game.terminal_state == TERMINAL
    assert liapq().lowest_utility == pytest.approx(-3.0, abs=1e-12)
    assert liapq().relaxation_q[S3] == pytest.approx([-0.04, -0.1084, -0.076, -0.076], abs=1e-12)


def test_action_bounds_by_hand():
    agent = liapq()
    # unknown state: Pr = 1 everywhere: upper = Q*(s_j, .), lower = U_L
    upper, lower = agent.action_bounds(S3)
    assert upper == pytest.approx([-0.04, -0.1084, -0.076, -0.076], abs=1e-12)
    assert lower == pytest.approx([-3.0] * 4, abs=1e-12)
    assert not agent.converged(S3)
    # three E moves into the terminal state: observation 1 is new (Pr stays 1),
    # observations 2 and 3 repeat (0.9, then 0.81).
    # Q(S3, E, W) stays -0.04 (target -0.04, no max term), U = Q*(3, .) with H = [W, W, W].
    drive(agent, S3, 3)
    upper, lower = agent.action_bounds(S3)
    # upper(E) = 0.19 * -0.04 + 0.81 * -0.04 = -0.04; the others keep Pr = 1 -> Q*
    assert upper == pytest.approx([-0.04, -0.1084, -0.076, -0.076], abs=1e-12)
    # lower(E) = 0.19 * -0.04 + 0.81 * -3 = -0.0076 - 2.43 = -2.4376
    assert lower == pytest.approx([-2.4376, -3.0, -3.0, -3.0], abs=1e-12)


def test_converged_boundary_by_hand():
    # Converged iff lower(E) + eps/2 >= max upper - eps/2, i.e.
    #   -0.04 - 2.96 Pr + 0.05 >= -0.04 - 0.05   <=>   Pr <= 0.1 / 2.96 = 0.033784
    # After k observations Pr = 0.9^(k-1): k = 33 -> 0.9^32 = 0.03434 (not converged),
    # k = 34 -> 0.9^33 = 0.03090 (converged).
    agent = liapq()
    drive(agent, S3, 33)
    assert agent.records[S3].new_successor_probability[E] == pytest.approx(0.9 ** 32, rel=1e-12)
    assert not agent.converged(S3)
    assert not agent.check_solved(S3)
    assert agent.solved == set()
    drive(agent, S3, 1)
    assert agent.converged(S3)
    assert agent.summary(S3).greedy_action == E
    assert agent.tr_successors(S3) == (TERMINAL,)
    assert agent.check_solved(S3)
    assert agent.solved == {S3}
    assert agent.is_solved(S3) and agent.num_solved == 1


def test_epsilon_moves_the_boundary():
    # eps = 0.2: Pr <= 0.2 / 2.96 = 0.06757 -> k - 1 >= 26 (0.9^26 = 0.0646, 0.9^25 = 0.0718)
    agent = liapq(epsilon=0.2)
    drive(agent, S3, 26)
    assert not agent.converged(S3)
    drive(agent, S3, 1)
    assert agent.converged(S3)


def test_terminal_state_is_solved_without_labeling():
    agent = liapq()
    assert agent.is_solved(TERMINAL)
    assert TERMINAL not in agent.solved
    assert agent.check_solved(TERMINAL)
    assert agent.solved == set()


def test_a_state_with_an_unconverged_tr_successor_is_not_solved():
    agent = liapq()
    drive(agent, S3, 5)         # S3 is far from converged (Pr = 0.9^4)
    drive(agent, S2, 40)        # S2 is converged, its only Tr-successor is S3
    assert agent.converged(S2) and not agent.converged(S3)
    assert agent.tr_successors(S2) == (S3,)
    assert not agent.check_solved(S2)
    assert agent.solved == set()
    drive(agent, S3, 40)
    assert agent.check_solved(S2)
    assert agent.solved == {S2, S3}


def record_examined(monkeypatch, learner) -> list[int]:
    """
    Record the states whose Definition-1 data are looked at (in order, without repeats).

    Wraps ``summary``, ``converged`` and ``tr_successors`` on the instance, whichever of
    them the implementation calls.
    """
    examined: list[int] = []

    def note(state):
        if not examined or examined[-1] != state:
            examined.append(state)

    for name in ("summary", "converged", "tr_successors"):
        original = getattr(learner, name)

        def wrapper(state, _original=original):
            note(state)
            return _original(state)

        monkeypatch.setattr(learner, name, wrapper)
    return examined


def fake_graph(monkeypatch, learner, graph, converged) -> list[int]:
    """Replace the learner's view of Tr and Converged by a made-up graph; returns the calls."""
    calls: list[int] = []

    def note(state):
        if not calls or calls[-1] != state:
            calls.append(state)

    def summary(state):
        note(state)
        return LabelingSummary(0, converged[state], tuple(graph[state]))

    def is_converged(state):
        note(state)
        return converged[state]

    def successors(state):
        note(state)
        return tuple(graph[state])

    monkeypatch.setattr(learner, "summary", summary)
    monkeypatch.setattr(learner, "converged", is_converged)
    monkeypatch.setattr(learner, "tr_successors", successors)
    return calls


def test_check_solved_stops_at_the_first_unconverged_state(monkeypatch):
    # chain s1 -> s2 -> s3 with s2 unconverged: nothing is labeled, s3 is never examined.
    agent = liapq()
    drive(agent, S3, 40)
    drive(agent, S2, 5)
    drive(agent, S1, 40)
    assert agent.converged(S1) and not agent.converged(S2) and agent.converged(S3)
    assert agent.tr_successors(S1) == (S2,) and agent.tr_successors(S2) == (S3,)
    examined = record_examined(monkeypatch, agent)
    assert not agent.check_solved(S1)
    assert examined == [S1, S2]
    assert agent.solved == set()


def test_check_solved_on_an_abstract_graph(monkeypatch):
    # Algorithm 1 on a made-up Tr graph:
    # 10 -> {11, 12}, 11 -> {10} (a cycle), 12 -> {13}, 13 -> {} ; all converged: all labeled,
    # each examined once. Then with 12 unconverged nothing is labeled and the search stops
    # the moment 12 is examined.
    agent = liapq()
    graph = {10: (11, 12), 11: (10,), 12: (13,), 13: ()}
    converged = {10: True, 11: True, 12: True, 13: True}
    calls = fake_graph(monkeypatch, agent, graph, converged)
    assert agent.check_solved(10)
    assert agent.solved == {10, 11, 12, 13}
    assert sorted(calls) == [10, 11, 12, 13]

    agent.solved.clear()
    calls.clear()
    converged[12] = False
    assert not agent.check_solved(10)
    assert agent.solved == set()
    assert calls[-1] == 12 and 13 not in calls

    # already solved states are not searched again
    agent.solved.add(12)
    calls.clear()
    assert agent.check_solved(10)
    assert agent.solved == {10, 11, 12}
    assert sorted(calls) == [10, 11]


def test_end_trial_labels_in_reverse_order_and_stops_at_the_first_failure(monkeypatch):
    # Trial s1 -> s2 -> s3 -> terminal with s2 unconverged: in reverse order the terminal
    # state is skipped, s3 is labeled, s2 fails and CheckSolved is never called on s1.
    agent = liapq()
    drive(agent, S3, 40)
    drive(agent, S2, 5)
    drive(agent, S1, 40)
    agent.stats.trial_states = [S1, S2, S3, TERMINAL]
    checked = []
    original = agent.check_solved

    def recording(state):
        checked.append(state)
        return original(state)

    monkeypatch.setattr(agent, "check_solved", recording)
    report = agent.end_trial(7)
    assert checked == [S3, S2]
    assert agent.solved == {S3}
    assert report.trial == 7 and report.solved_states == 1 and not report.start_state_solved


def test_end_trial_labels_the_start_state():
    agent = liapq()
    drive(agent, S3, 40)
    drive(agent, S2, 40)
    drive(agent, S1, 40)
    agent.stats.trial_states = [S1, S2, S3, TERMINAL]
    report = agent.end_trial(1)
    assert agent.solved == {S1, S2, S3}
    assert agent.start_state_solved and report.start_state_solved
    assert report.proposal == NO_STATE
    assert report.known_states == 3


def test_tr_excludes_successors_seen_only_with_unlikely_opponent_actions():
    # p = 0.9. In s3, once robot 0's E failed while robot 1 played N (s' = s3), then nine
    # E moves with robot 1 playing W reached the terminal state. H(s3) = [N, W x 9]:
    # Pi(N) = 0.1 < delta = 0.15, so Tr(s3, E, s3) = 0 and only the terminal state counts.
    game = chain_game(p=0.9)
    agent = liapq(game=game)
    agent.observe(S3, E + 4 * N, -0.04, S3)
    drive(agent, S3, 9)
    assert agent.records[S3].transitions[E] == {S3: {N: 1}, TERMINAL: {W: 9}}
    assert agent.greedy_action(S3) == E
    assert agent.tr_successors(S3) == (TERMINAL,)
    # two more N among the last ten: H = [W x 8, N, N], Pi(N) = 0.2 >= delta
    agent.observe(S3, E + 4 * N, -0.04, S3)
    agent.observe(S3, E + 4 * N, -0.04, S3)
    assert list(agent.records[S3].history.window).count(N) == 2
    assert set(agent.tr_successors(S3)) == {S3, TERMINAL}


def test_tr_threshold_is_inclusive():
    # memory 20: H = [W x 18, N, N] gives Pi(N) = 2/20 = 0.1 < delta (excluded); one more N
    # evicts a W: [W x 17, N, N, N], Pi(N) = 3/20 = 0.15 = delta (included: "at least").
    game = chain_game(p=0.9)
    agent = liapq(game=game, memory=20, sample_size=5)
    drive(agent, S3, 18)
    agent.observe(S3, E + 4 * N, -0.04, S3)
    agent.observe(S3, E + 4 * N, -0.04, S3)
    assert list(agent.records[S3].history.window).count(N) == 2
    assert agent.tr_successors(S3) == (TERMINAL,)
    agent.observe(S3, E + 4 * N, -0.04, S3)
    assert len(agent.records[S3].history) == 20
    assert list(agent.records[S3].history.window).count(N) == 3
    assert agent.tr_successors(S3) == (TERMINAL, S3)


def test_tr_uses_the_greedy_action_only():
    # Successors seen after other own actions do not count.
    agent = liapq()
    drive(agent, S3, 40)
    agent.observe(S3, N + 4 * W, -0.04, S3)          # robot 0 bumps the north wall
    assert agent.greedy_action(S3) == E
    assert agent.tr_successors(S3) == (TERMINAL,)


def test_labels_are_permanent():
    game = chain_game(p=0.9)
    agent = liapq(game=game)
    drive(agent, S3, 40)
    assert agent.check_solved(S3) and agent.solved == {S3}
    # a new successor after labeling: Pr(E) jumps up, S3 is no longer converged...
    agent.observe(S3, EW, -0.04, S3)
    agent.observe(S3, EW, -0.3, S2)
    assert not agent.converged(S3)
    # ... but it stays solved
    assert agent.is_solved(S3)
    assert agent.check_solved(S3)
    assert agent.solved == {S3}
    agent.stats.trial_states = [S3, S2, S3]
    agent.end_trial(2)
    assert S3 in agent.solved


def test_propose_start_state_prefers_the_least_updated_reachable_state():
    # s1 (40 updates) -> s2 (5 updates) -> s3 (no record): s3 reachable through Tr, 0 updates.
    agent = liapq()
    drive(agent, S2, 5)
    drive(agent, S1, 40)
    assert agent.reachable_states() == [S1, S2, S3]
    assert agent.propose_start_state() == (S3, 0)
    drive(agent, S3, 40)
    agent.check_solved(S3)
    # s3 solved: the least-updated unsolved reachable state is s2
    assert agent.propose_start_state() == (S2, 5)
    assert S3 in agent.reachable_states()


def test_summary_cache_is_invalidated_by_a_new_observation():
    agent = liapq()
    drive(agent, S3, 33)
    first = agent.summary(S3)
    assert agent.summary(S3) is first and not first.converged
    drive(agent, S3, 1)
    assert agent.summary(S3).converged


def test_unlabeled_learners_never_label():
    game = chain_game()
    agent = make_learner(game, LearnerConfig(robot_index=0, algorithm="iapq", coordination="adaptive_play"))
    for _ in range(50):
        agent.observe(S3, EW, -0.04, TERMINAL)
    agent.stats.trial_states = [S3, TERMINAL]
    report = agent.end_trial(1)
    assert not report.start_state_solved and report.solved_states == 0
    assert report.proposal == NO_STATE
    assert not agent.is_solved(S3) and agent.is_solved(TERMINAL)


# --------------------------------------------------------------------------------------
# The shortcuts of the labeling are the plain formulas
# --------------------------------------------------------------------------------------
def plain_model_backups(learner, state):
    """B = (reward_sums + gamma * expected) / n(s, a) as numpy arrays, NaN where n(s, a) = 0."""
    record = learner.records[state]
    expected = np.zeros(record.q.shape)
    for own, successors in enumerate(record.transitions):
        for nxt, others in successors.items():
            value = learner.state_value(nxt)
            for other, count in others.items():
                expected[own, other] += count * value
    backups = (record.reward_sums + learner.game.discount * expected) / np.where(record.updates > 0, record.updates, 1)
    return np.where(record.updates > 0, backups, np.nan)


@pytest.mark.parametrize("num_robots", [2, 3])
def test_the_backups_are_the_array_formula_bit_for_bit(num_robots):
    game = GridGame(4, 3, ((0, 0), (3, 0), (0, 2))[:num_robots], ((3, 1), (0, 1), (3, 2))[:num_robots],
                    success_probability=0.9)
    learner = liapq(game)
    rng = np.random.default_rng(7)
    states = [int(s) for s in rng.integers(0, game.num_joint_states - 1, size=12)]
    for _ in range(600):
        state = states[int(rng.integers(len(states)))]
        nxt = states[int(rng.integers(len(states)))] if rng.random() < 0.9 else game.terminal_state
        learner.observe(state, int(rng.integers(game.num_joint_actions)), float(rng.normal()), nxt)
    for state in learner.records:
        expected = plain_model_backups(learner, state)
        assert learner.model_backups(state).tobytes() == expected.tobytes()
        q = learner.records[state].q.copy()
        learner.backup(state)
        backed_up = learner.records[state].q
        assert backed_up.tobytes() == np.where(np.isnan(expected), q, expected).tobytes()


@pytest.mark.parametrize("config_file, trials", [("door.yaml", 1500), ("door_three_robots.yaml", 300)])
def test_the_maintained_reachable_set_is_a_fresh_search_after_every_trial(config_file, trials):
    # ReachableStates updates the set from the states that changed (a tree of first-reached
    # edges: only a removed tree edge takes states out); a search from scratch must find
    # the same states, the same successors and the same proposal after every trial.
    from liapq_ros.core.engine import Engine
    from liapq_ros.core.reachable import ReachableStates
    from liapq_ros.core.scenario import config_directory, scenario_from_files

    engine = Engine(scenario_from_files([config_directory() / config_file]).run)
    start = engine.config.game.start_state
    decision, checked, left = engine.referee.first_trial(), 0, 0
    previous = [set() for _ in engine.learners]
    while decision.halt_reason is None and checked < trials:
        decision = engine.referee.decide(engine.run_trial(decision), 0.0)
        for learner, before in zip(engine.learners, previous):
            if learner.start_state_solved:
                continue
            maintained = learner._reachable
            proposal = learner.propose_start_state()            # brings the maintained set up to date
            fresh = ReachableStates(learner)
            fresh.rebuild()
            assert proposal == fresh.least_updated()
            assert maintained.reached == fresh.reached and maintained.expanded == fresh.expanded
            assert {s: p for s, p in maintained.predecessors.items() if p} == \
                   {s: p for s, p in fresh.predecessors.items() if p}
            assert set(maintained.parent) == maintained.reached - {start}
            for state in maintained.parent:                     # a tree of current edges, rooted at s0
                path = [state]
                while path[-1] != start:
                    via = maintained.parent[path[-1]]
                    assert path[-1] in maintained.expanded[via] and len(path) < len(fresh.reached)
                    path.append(via)
            left += bool(before - maintained.reached)
            before.clear()
            before.update(maintained.reached)
        checked += 1
    assert checked == trials and left > 10         # states left the set: the removals were exercised

"""
Team coordination (``coordination = team``, core/team_learner.py).

One update by hand, the convention, every learner holding the same table, the door
deadlock, tables on disk.
"""

from __future__ import annotations

import numpy as np
import pytest

from liapq_ros.core.engine import Engine, RunConfig
from liapq_ros.core.game import GridGame
from liapq_ros.core.learner import LearnerConfig, make_learner
from liapq_ros.core.referee import Budget
from liapq_ros.core.relaxation import solve_relaxation
from liapq_ros.core.tables import load_learner, save_learner
from liapq_ros.core.learner import TeamAdaptivePlayQLearner, TeamLabeledLearner
from liapq_ros.experiments.coordination import config_game
from rosgraph_util import CONFIG

E, W, N, S = 0, 1, 2, 3


def door_game() -> GridGame:
    """3 x 3, a wall at y = 1 with the door (1, 1); robot 0 (0,0) -> (0,2), robot 1 (2,0) -> (2,2)."""
    return GridGame(3, 3, ((0, 0), (2, 0)), ((0, 2), (2, 2)), obstacles=frozenset({(0, 1), (2, 1)}),
                    success_probability=1.0)


def team(game: GridGame, algorithm: str = "liapq", **kwargs):
    return [make_learner(game, LearnerConfig(robot_index=j, algorithm=algorithm, coordination="team", **kwargs))
            for j in range(game.num_robots)]


def joint_table(learner, state: int) -> np.ndarray:
    """Return the learner's Q(s, .) by joint action index (its records are in its own layout)."""
    q = learner.q_values(state)
    table = np.empty(learner.game.num_joint_actions)
    for joint in range(learner.game.num_joint_actions):
        table[joint] = q[learner.split_action(joint)]
    return table


def test_make_learner_picks_the_team_classes():
    game = door_game()
    assert isinstance(team(game)[0], TeamLabeledLearner)
    assert isinstance(team(game, "iapq")[0], TeamAdaptivePlayQLearner)
    assert make_learner(game, LearnerConfig(0)).team                 # the default
    assert not make_learner(game, LearnerConfig(0, coordination="adaptive_play")).team


def test_the_initial_values_are_the_mean_of_every_robots_relaxation():
    game = door_game()
    relaxations = [solve_relaxation(game, k) for k in range(2)]
    s0 = game.start_state
    cells = game.robot_cells(s0)
    for learner in team(game):
        table = joint_table(learner, s0)
        for joint in range(game.num_joint_actions):
            a0, a1 = game.decode_action(joint)
            assert table[joint] == (relaxations[0][cells[0], a0] + relaxations[1][cells[1], a1]) / 2


def test_apq_team_learners_start_from_zeros_and_learn_otherwise_than_iapq():
    # The reproduction's "initialization gives a gain" compares APQ with IAPQ: with the team
    # learner APQ once started from the relaxation too, and its runs were IAPQ's.
    game = door_game()
    s0 = game.start_state
    for learner in team(game, "apq"):
        assert not joint_table(learner, s0).any()
        assert learner.utilities(s0) == [0.0] * 4
    for learner in team(game, "iapq"):
        assert joint_table(learner, s0).max() < 0.0          # every step costs: the relaxation is negative

    def run(algorithm):
        learners = tuple(LearnerConfig(robot_index=j, algorithm=algorithm, seed=3, coordination="team")
                         for j in range(2))
        config = RunConfig(game=game, learners=learners, world_seed=3, budget=Budget(max_trials=30),
                           deployment_episodes=0)
        engine = Engine(config)
        engine.run(compute_optimum=False)
        return engine.referee.iterations, joint_table(engine.learners[0], s0)

    apq_iterations, apq_q = run("apq")
    iapq_iterations, iapq_q = run("iapq")
    assert apq_iterations != iapq_iterations or not np.array_equal(apq_q, iapq_q)


def test_one_update_by_hand_learns_the_team_reward_with_the_max_over_joint_actions():
    game = door_game()
    s0 = game.start_state
    learners = team(game)
    nxt = game.encode_cells([game.cell_index((1, 0)), game.cell_index((2, 0))])    # robot 0 moved E
    joint = game.encode_action([E, S])
    q0 = joint_table(learners[0], s0)[joint]
    best_next = joint_table(learners[0], nxt).max()
    for learner in learners:
        # rewards of both robots: their mean is the team's reward
        learner.observe(s0, joint, learner.reward_of((-0.04, -0.3)), nxt)
    alpha = 0.5 * 2.0 / (2.0 + 0)
    expected = (1 - alpha) * q0 + alpha * ((-0.04 + -0.3) / 2 + 0.9 * best_next)
    for learner in learners:
        assert joint_table(learner, s0)[joint] == pytest.approx(expected, abs=1e-15)
        own, _ = learner.split_action(joint)
        pr = learner.records[s0].new_successor_probability
        # every robot's Pr(Z | s0, a_k): 0.9 * 1 + 0.1 * new for the action it played, 1 elsewhere
        assert pr[0].tolist() == [1.0, 1.0, 1.0, 1.0] and pr[1].tolist() == [1.0, 1.0, 1.0, 1.0]
    for learner in learners:
        learner.observe(s0, joint, -0.17, nxt)        # the same successor again: not new
        assert learner.records[s0].new_successor_probability[0, E] == pytest.approx(0.9)
        assert learner.records[s0].new_successor_probability[1, S] == pytest.approx(0.9)
        assert learner.records[s0].new_successor_probability[1, N] == 1.0


def test_the_convention_picks_the_lowest_joint_index_among_the_maxima_and_each_robot_plays_its_part():
    game = door_game()
    s0 = game.start_state
    learners = team(game)
    tied = [game.encode_action([N, E]), game.encode_action([W, S])]     # joint indices 8 and 13
    for learner in learners:
        record = learner.empty_record(np.full(learner.initial_q(s0).shape, -1.0))
        for joint in tied:
            record.q[learner.split_action(joint)] = -0.1
        learner.records[s0] = record
    assert [learner.conventional_action(s0) for learner in learners] == [min(tied)] * 2
    assert [learner.greedy_action(s0) for learner in learners] == list(game.decode_action(min(tied)))
    assert [learner.play(s0) for learner in learners] == list(game.decode_action(min(tied)))


@pytest.mark.parametrize("robots", [2, 3])
def test_the_choice_kept_up_to_date_by_each_update_is_the_one_computed_from_scratch(robots):
    # Values from a few levels, so that ties (within the tolerance) come and go: the
    # incremental update of observe() must give the utilities and the convention's choice
    # that the learner computes from the whole table.
    game = door_game() if robots == 2 else config_game("door_three_robots")
    rng = np.random.default_rng(7)
    for learner in team(game):
        s0 = game.start_state
        record = learner.empty_record(learner.initial_q(s0).copy())
        levels = np.array([-1.0, -0.5, 0.0, 0.6e-12, 1.2e-12]) + learner.initial_q(s0).max()
        weights = [0.5, 0.3, 0.1, 0.05, 0.05]
        record.q[:] = rng.choice(levels, size=record.q.shape, p=weights)
        learner._choice(record)
        for _ in range(3000):
            own, others = int(rng.integers(record.q.shape[0])), int(rng.integers(record.q.shape[1]))
            old, new = record.q.item(own, others), float(rng.choice(levels, p=weights))
            record.q[own, others] = new
            learner._update_choice(record, own, others, old, new)
            assert (record.utilities, record.choice[1]) == (record.q.max(axis=1).tolist(), learner._choose(record.q))
            assert record.choice[0] is record.utilities and record.choice[2] == max(record.utilities)


def test_every_learner_holds_the_same_table_and_labels_after_a_corridor_run():
    game = config_game("corridor")
    config = RunConfig(game, tuple(LearnerConfig(j, seed=3, epsilon=0.1, coordination="team") for j in range(2)),
                       world_seed=3, budget=Budget(max_trials=20_000), deployment_episodes=0)
    result = Engine(config).run()
    first, second = result.learners
    assert result.summary.halted
    assert first.records.keys() == second.records.keys() and first.solved == second.solved
    for state in first.records:
        # bit for bit: the same floats whatever the robot's own layout
        assert np.array_equal(joint_table(first, state), joint_table(second, state))
        assert np.array_equal(first.records[state].new_successor_probability,
                              second.records[state].new_successor_probability)
        assert first.conventional_action(state) == second.conventional_action(state)
    # the frozen team gets through the corridor within eps of the team optimum
    assert result.summary.reach_probability_pi > 0.99
    assert result.summary.v_star_start - result.summary.v_pi_start <= 0.1


def deadlock_observations(game: GridGame, learners) -> None:
    """Both robots stepped towards the door at once and collided ten times: the paper's learners then wait."""
    s0 = game.start_state
    for _ in range(10):
        for learner in learners:
            learner.observe(s0, game.encode_action([E, W]), learner.reward_of((-0.3, -0.3)), s0)


def test_the_paper_learners_wait_for_each_other_at_the_door_and_the_team_learners_do_not():
    game = door_game()
    s0 = game.start_state
    paper = [make_learner(game, LearnerConfig(robot_index=j, coordination="adaptive_play")) for j in range(2)]
    deadlock_observations(game, paper)
    assert [learner.greedy_action(s0) for learner in paper] == [W, E]        # both wait: into the edge
    learners = team(game)
    deadlock_observations(game, learners)
    actions = [learner.greedy_action(s0) for learner in learners]
    assert actions != [W, E] and actions != [E, W]
    # one robot steps towards the door, the other does not follow into it
    assert actions.count(E) + actions.count(W) >= 1
    outcomes = game.transitions(s0, actions)
    assert len(outcomes) == 1 and outcomes[0][1] != s0 and min(outcomes[0][2]) > -0.3


def test_a_team_waiting_in_front_of_the_door_is_not_labeled_and_a_team_that_passes_is():
    game = door_game()
    s0 = game.start_state
    learners = team(game, epsilon=0.1)
    wait = game.encode_action([W, E])
    for learner in learners:
        # as if waiting looked best: the team's Q of every other joint action made low
        record = learner.empty_record(np.full(learner.initial_q(s0).shape, -5.0))
        learner.records[s0] = record
        learner.invalidate_reachable()
        for _ in range(60):
            learner.observe(s0, wait, -0.04, s0)
        assert learner.conventional_action(s0) == wait
        assert learner.summary(s0).successors == (s0,)
        # the others' ways through the door are untried: their relaxation bound stays above the wait's value
        assert not learner.check_solved(s0) and s0 not in learner.solved
    config = RunConfig(game, tuple(LearnerConfig(j, seed=2, coordination="team") for j in range(2)),
                       world_seed=2, budget=Budget(max_trials=20_000), deployment_episodes=0, verification_trials=0)
    result = Engine(config).run()
    assert result.summary.halted and result.summary.reach_probability_pi == 1.0
    assert all(learner.start_state_solved for learner in result.learners)
    assert result.summary.v_star_start - result.summary.v_pi_start <= 0.1


def test_team_tables_go_to_disk_and_back_with_the_coordination(tmp_path):
    game = config_game("pocket")
    config = RunConfig(game, tuple(LearnerConfig(j, seed=1, coordination="team") for j in range(2)),
                       world_seed=1, budget=Budget(max_trials=300), deployment_episodes=0)
    learners = Engine(config).run().learners
    path = save_learner(learners[1], tmp_path / "robot_1_tables.npz")
    loaded = load_learner(game, path)
    assert isinstance(loaded, TeamLabeledLearner) and loaded.config.coordination == "team"
    original = learners[1]
    assert loaded.records.keys() == original.records.keys() and loaded.solved == original.solved
    for state, record in original.records.items():
        twin = loaded.records[state]
        assert np.array_equal(twin.q, record.q)
        assert np.array_equal(twin.new_successor_probability, record.new_successor_probability)
        assert twin.robot_successors == record.robot_successors
        assert loaded.greedy_action(state) == original.greedy_action(state)
        assert loaded.summary(state) == original.summary(state)


def test_tables_saved_before_coordination_existed_load_as_adaptive_play(tmp_path):
    import json
    game = door_game()
    learner = make_learner(game, LearnerConfig(0, coordination="adaptive_play"))
    learner.observe(game.start_state, 0, -0.04, game.start_state)
    path = save_learner(learner, tmp_path / "robot_0_tables.npz")
    arrays = dict(np.load(path))
    meta = json.loads(arrays["meta"].tobytes())
    del meta["config"]["coordination"]
    from liapq_ros.core.tables import arrays_digest
    del meta["sha256"]
    arrays.pop("meta")
    meta["sha256"] = arrays_digest(arrays)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(path, **arrays)
    loaded = load_learner(game, path)
    assert loaded.config.coordination == "adaptive_play" and not loaded.team


def test_a_robot_file_with_another_coordination_is_refused_with_its_name(tmp_path, cli):
    robot_file = tmp_path / "robot_1.yaml"
    robot_file.write_text("/robot_1/learner:\n  ros__parameters:\n    coordination: adaptive_play\n")
    status, out, err = cli(["train", "--params-file", str(CONFIG / "pocket.yaml"), "--params-file", str(robot_file)])
    assert status == 2 and out == ""
    assert "coordination" in err and "adaptive_play" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_the_paper_coordination_is_one_parameter_away(tmp_path, cli):
    status, _, _ = cli(["train", "--params-file", str(CONFIG / "pocket.yaml"), "--set", "coordination=adaptive_play",
                        "--set", "deployment_episodes=0", "--max-trials", "200", "--out", str(tmp_path)])
    assert status == 0
    learner = load_learner(config_game("pocket"), tmp_path / "robot_0_tables.npz")
    assert learner.config.coordination == "adaptive_play" and not learner.team
    assert all(record.new_successor_probability.shape == (4,) for record in learner.records.values())

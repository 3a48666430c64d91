# The paper's scenario (Section 6, SPEC section 1), p = 0.8: 8 x 8 grid, robot 0 from
# (0, 0) to (7, 4), robot 1 from (7, 0) to (0, 4), Manhattan distance 11 for both.
# Reconstructed values (the paper's text lost digits): step_reward -0.04,
# collision_reward -0.3, discount 0.9, learning_rate_decay 2, smoothing 0.1.
# Use it in place of default_game.yaml:
#   liapq train --params-file paper_p08.yaml
#   liapq launch --params-file paper_p08.yaml --params-file robot_0.yaml \
#       --params-file robot_1.yaml --params-file coordinator.yaml
/**:
  ros__parameters:
    width: 8
    height: 8
    obstacles: []
    starts: [0, 0, 7, 0]
    goals: [7, 4, 0, 4]
    success_probability: 0.8
    step_reward: -0.04
    collision_reward: -0.3
    discount: 0.9
    max_trial_steps: 500
    seed: 1
    algorithm: liapq
    epsilon: 0.1
    delta: 0.15
    smoothing: 0.1
    learning_rate: 0.5
    learning_rate_decay: 2.0
    exploration: 0.1
    memory: 10
    sample_size: 5

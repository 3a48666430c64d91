# Coordination: a corridor with one side pocket; a joint plan that is no robot's shortest path.
#
# 5 x 2 grid: the bottom row is a one-cell-wide corridor, the top row is wall except the
# pocket (2, 1) above its middle. The robots start at the two ends and swap places. Each
# one's shortest path is straight through; the team's plan sends one of them into the
# pocket (two steps more for it) while the other passes.
#
#   map (y up; # wall, 0/1/2 starts, a/b/c the goals of robots 0/1/2):
#     ##.##
#     0...1
#   (robot 1's goal is robot 0's start; robot 0's goal is robot 1's start)
#
# Team optimum (liapq optimum --params-file config/pocket.yaml): V*(s0) = -0.21493,
# 6.378 expected joint steps (gamma = 0.9, p = 0.95).
#
#   liapq train --params-file config/pocket.yaml --out /tmp/pocket
#   liapq play --params-file config/pocket.yaml --tables /tmp/pocket
#   liapq launch --params-file config/pocket.yaml
/**:
  ros__parameters:
    width: 5
    height: 2
    obstacles: [0, 1, 1, 1, 3, 1, 4, 1]
    starts: [0, 0, 4, 0]
    goals: [4, 0, 0, 0]
    success_probability: 0.95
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

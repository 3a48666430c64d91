# Coordination: a one-cell-wide corridor two robots pass in opposite directions.
#
# 7 x 3 grid; the three middle columns are walled above and below, so only the middle
# row passes. The robots start at the two ends, each with its goal at the other end:
# one must step out of the row at its end and wait there while the other comes through.
#
#   map (y up; # wall, 0/1/2 starts, a/b/c the goals of robots 0/1/2):
#     ..###..
#     0.....1
#     ..###..
#   (robot 1's goal is robot 0's start; robot 0's goal is robot 1's start)
#
# Team optimum (liapq optimum --params-file config/corridor.yaml): V*(s0) = -0.28902,
# 11.581 expected joint steps (gamma = 0.9, p = 0.95).
#
#   liapq train --params-file config/corridor.yaml --out /tmp/corridor
#   liapq play --params-file config/corridor.yaml --tables /tmp/corridor
#   liapq launch --params-file config/corridor.yaml
/**:
  ros__parameters:
    width: 7
    height: 3
    obstacles: [2, 0, 2, 2, 3, 0, 3, 2, 4, 0, 4, 2]
    starts: [0, 1, 6, 1]
    goals: [6, 1, 0, 1]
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

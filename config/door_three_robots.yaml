# Coordination: three robots cross through one door, two one way and one the other.
#
# 3 x 5 grid, a wall across the middle row with the door at (1, 2). Robots 0 and 1 go up
# through it and cross each other's path on both sides; robot 2 starts above the door and
# must come down through it while they go up.
#
#   map (y up; # wall, 0/1/2 starts, a/b/c the goals of robots 0/1/2):
#     b2a
#     ...
#     #.#
#     ...
#     0c1
#
# Team optimum (liapq optimum --params-file config/door_three_robots.yaml): V*(s0) = -0.28675,
# 11.151 expected joint steps (gamma = 0.9, p = 0.9).
#
#   liapq train --params-file config/door_three_robots.yaml --out /tmp/door_three_robots
#   liapq play --params-file config/door_three_robots.yaml --tables /tmp/door_three_robots
#   liapq launch --params-file config/door_three_robots.yaml
/**:
  ros__parameters:
    width: 3
    height: 5
    obstacles: [0, 2, 2, 2]
    starts: [0, 0, 2, 0, 1, 4]
    goals: [2, 4, 0, 4, 1, 0]
    success_probability: 0.9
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

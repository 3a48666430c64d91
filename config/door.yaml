# Coordination: a wall with a one-cell door between the robots' starts and goals.
#
# 5 x 5 grid; a wall across the middle row with the door at (2, 2). Both robots must go
# through the door, one after the other, and their paths cross on both sides of it.
#
#   map (y up; # wall, 0/1/2 starts, a/b/c the goals of robots 0/1/2):
#     b...a
#     .....
#     ##.##
#     .....
#     0...1
#
# Team optimum (liapq optimum --params-file config/door.yaml): V*(s0) = -0.27622,
# 11.204 expected joint steps (gamma = 0.9, p = 0.9).
#
#   liapq train --params-file config/door.yaml --out /tmp/door
#   liapq play --params-file config/door.yaml --tables /tmp/door
#   liapq launch --params-file config/door.yaml
/**:
  ros__parameters:
    width: 5
    height: 5
    obstacles: [0, 2, 1, 2, 3, 2, 4, 2]
    starts: [0, 0, 4, 0]
    goals: [4, 4, 0, 4]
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

# Default scenario: a small two-robot crossing that LIAPQ solves over ROS in about a minute.
# Run it in-process with `liapq train`, over ROS with `liapq launch`.
# Parameters shared by every node: the game, the learning algorithm and its settings.
/**:
  ros__parameters:
    # The game (read-only in every node; the world and every learner must agree on it)
    width: 5
    height: 3
    obstacles: []
    starts: [0, 0, 4, 0]          # robot 0 at (0, 0), robot 1 at (4, 0)
    goals: [4, 2, 0, 2]           # robot 0 to (4, 2), robot 1 to (0, 2): crossing paths
    success_probability: 0.99
    step_reward: -0.04
    collision_reward: -0.3
    discount: 0.9
    max_trial_steps: 500
    seed: 1
    # Learning (SPEC sections 3 and 4)
    algorithm: liapq
    epsilon: 0.1
    delta: 0.15
    smoothing: 0.1
    learning_rate: 0.5
    learning_rate_decay: 2.0
    exploration: 0.1
    memory: 10
    sample_size: 5

/coordinator:
  ros__parameters:
    max_trials: 100000
    max_iterations: 0
    max_wall_time: 0.0
    evaluation_interval: 0

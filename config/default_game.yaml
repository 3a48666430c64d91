# The default scenario: a small two-robot crossing that LIAPQ solves over ROS in about a
# minute. Shared by every node (/**): the game, which must be the same everywhere, and the
# learning settings. Per-robot files (robot_<j>.yaml) and the coordinator's file
# (coordinator.yaml) come after this one and win where they set the same name.
#
#   liapq train                      # in-process, these files by default
#   liapq launch                     # the ROS graph, the same files
#   ros2 run liapq_ros learner --ros-args -r __ns:=/robot_0 \
#       --params-file default_game.yaml --params-file robot_0.yaml
/**:
  ros__parameters:
    # --- the game (read-only; world, learners and coordinator must agree) ---
    width: 5
    height: 3
    obstacles: []
    starts: [0, 0, 4, 0]          # robot 0 at (0, 0), robot 1 at (4, 0)
    goals: [4, 2, 0, 2]           # robot 0 to (4, 2), robot 1 to (0, 2): the paths cross
    success_probability: 0.99
    step_reward: -0.04
    collision_reward: -0.3
    discount: 0.9
    max_trial_steps: 500
    # --- the run ---
    seed: 1                       # world: stream [seed, 0]; learner j: [seed, 1, j]
    algorithm: liapq              # liapq | iapq | apq
    # --- learning (SPEC sections 3 and 4) ---
    epsilon: 0.1                  # labeling error
    delta: 0.15                   # Tr threshold
    smoothing: 0.1                # mu of Pr(Z)
    learning_rate: 0.5            # alpha0
    learning_rate_decay: 2.0      # tau
    exploration: 0.1
    memory: 10
    sample_size: 5

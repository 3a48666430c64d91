# Three robots on a 3 x 2 grid, each heading for the next one's start: robot 0 from (0, 0)
# to (2, 1), robot 1 from (2, 0) to (0, 1), robot 2 from (0, 1) to (2, 0). Every path
# crosses the others, so the robots must learn to coordinate; LIAPQ halts by the stopping
# criterion in about 3,500 trials and 11,000 learning iterations (a minute or two over ROS).
# A whole scenario in one file (the game, the learning settings, the coordinator's budget):
#
#   liapq train  --params-file three_robots.yaml
#   liapq launch --params-file three_robots.yaml
#   ros2 launch liapq_ros liapq.launch.py game:=three_robots.yaml
#
# Each learner j runs in namespace robot_<j> and controls robot j (a robot_<j>.yaml of its
# own is optional).
/**:
  ros__parameters:
    # --- the game (read-only; world, learners and coordinator must agree) ---
    width: 3
    height: 2
    obstacles: []
    starts: [0, 0, 2, 0, 0, 1]    # robot 0 at (0, 0), robot 1 at (2, 0), robot 2 at (0, 1)
    goals: [2, 1, 0, 1, 2, 0]     # robot 0 to (2, 1), robot 1 to (0, 1), robot 2 to (2, 0)
    success_probability: 0.99
    step_reward: -0.04
    collision_reward: -0.3
    discount: 0.9
    max_trial_steps: 100
    # --- the run ---
    seed: 1
    algorithm: liapq
    # --- learning (SPEC sections 3 and 4) ---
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
    max_trials: 20000             # a safety cap: LIAPQ halts long before

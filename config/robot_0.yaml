# Robot 0's learner (namespace robot_0). Anything set here applies to this robot only,
# for example a different exploration rate or its own seed:
#     exploration: 0.2
#     seed: 7
/robot_0/learner:
  ros__parameters:
    robot_index: 0

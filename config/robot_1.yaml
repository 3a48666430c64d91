# Robot 1's learner (namespace robot_1). Anything set here applies to this robot only,
# for example a different exploration rate or its own seed:
#     exploration: 0.2
#     seed: 7
/robot_1/learner:
  ros__parameters:
    robot_index: 1

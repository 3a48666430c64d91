# The coordinator: budgets for the halt. LIAPQ halts by itself when every learner has
# solved s0 (Definition 3); IAPQ and APQ have no stopping rule and run to a budget.
# 0 means no limit.
/coordinator:
  ros__parameters:
    max_trials: 100000
    max_iterations: 0
    max_wall_time: 0.0
    evaluation_interval: 0        # evaluate V^pi(s0) every this many trials (0: at halt)

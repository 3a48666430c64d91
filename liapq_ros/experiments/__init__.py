"""
The paper reproduction (``liapq reproduce``): runs, analysis, figures and the report.

Nothing here changes the algorithm: every run goes through the core's in-process engine.
"""

"""
What the ``liapq`` subcommands share: their ``--set`` overrides and the summary they print.

Used by ``cli`` (the in-process commands) and ``bringup`` (``liapq launch``); it imports
neither, so they do not import each other.
"""

from __future__ import annotations

import math


def parameter_overrides(args) -> list[tuple[str, object]]:
    """Return the ``--set NAME=VALUE`` options of ``args`` as (name, value) pairs."""
    from .core.parameters import parse_set_option

    return [parse_set_option(text) for text in args.set]


def format_summary(s: dict) -> str:
    """Return the lines a run's summary (``summary.json``'s keys) is printed as."""
    def num(x, digits=5):
        return "n/a" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) and math.isfinite(x) else str(x))

    lines = [f"algorithm {s['algorithm']}  seed {s['seed']}  halted {s['halted']} ({s['halt_reason']})",
             f"trials {s['trials']}  iterations {s['iterations']}  wall {s['wall_s']:.1f} s",
             f"V*(s0) {num(s['v_star_start'])}  V^pi(s0) {num(s['v_pi_start'])}  "
             f"P(reach terminal) {num(s['reach_probability_pi'], 6)}",
             f"expected steps: optimum {num(s['expected_steps_star'], 3)}  learned {num(s['expected_steps_pi'], 3)}",
             f"solved states per robot {s['solved_states']}  known states per robot {s['known_states']}"]
    return "\n".join(lines)

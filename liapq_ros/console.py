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
    if s.get("verification_required"):
        lines.append(f"verification: {s['verification_trials']} trials, {s['verification_failures']} failed, "
                     f"{s['verification_steps']} steps (the halt needs {s['verification_required']} in a row)")
    deployment = s.get("deployment")
    if deployment:
        lines.append(f"deployed team: success {deployment['successes']}/{deployment['episodes']} "
                     f"(95% CI {deployment['success_ci95_low']:.3f}-{deployment['success_ci95_high']:.3f}), "
                     f"mean steps {num(deployment['mean_steps'], 2)}, collisions per episode "
                     f"{deployment['collisions_per_episode']:.3f}")
    return "\n".join(lines)


def format_deployment(r: dict) -> str:
    """Return the lines a deployment's result (``liapq play``, mode play) is printed as."""
    def num(x, digits=3):
        return "n/a" if x is None else f"{x:.{digits}f}"

    return "\n".join([
        f"deployed team, {r['episodes']} episodes from s0 (seed {r['seed']}):",
        f"  success {r['successes']}/{r['episodes']} = {r['success_rate']:.3f} "
        f"(95% CI {r['success_ci95_low']:.3f}-{r['success_ci95_high']:.3f})",
        f"  mean steps of the arriving episodes {num(r['mean_steps'], 2)} "
        f"(optimum {num(r['expected_steps_star'], 2)})",
        f"  mean discounted return {r['mean_return']:.5f}   collisions per episode {r['collisions_per_episode']:.3f}",
        f"frozen greedy policy: V^pi(s0) {num(r['v_pi_start'], 5)} (V*(s0) {num(r['v_star_start'], 5)}), "
        f"P(reach) {num(r['reach_probability_pi'], 6)}"])


def finite_values(d: dict) -> dict:
    """Return ``d`` with NaN and infinite floats as None (JSON has no NaN)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def team_picture_title(d: dict, play: bool) -> str:
    """Return the title of ``team.png`` from a summary (or, ``play``, a deployment's result)."""
    if play:
        return f"deployed: success {d['success_rate']:.3f} over {d['episodes']} episodes"
    text = (f"{d['algorithm']} seed {d['seed']}: V^pi(s0) {d['v_pi_start']:.4f}, "
            f"P(reach) {d['reach_probability_pi']:.3f}")
    if d.get("deployment"):
        text += f", deployed success {d['deployment']['success_rate']:.3f}"
    return text


def write_team_picture(out_dir, game, learners, title: str) -> None:
    """
    Draw ``out_dir/team.png``: the most likely path of the learners' frozen greedy policy.

    matplotlib is a dependency of the package (setup.py, package.xml) but not of the
    nodes; where it is missing (a ROS machine set up without rosdep) the picture is left
    out with one line on stderr, and every other result is written.
    """
    import sys
    from pathlib import Path

    from .core.diagnostics import most_likely_path
    from .picture import team_picture

    path = Path(out_dir) / "team.png"
    try:
        import matplotlib  # noqa: F401 - only the picture needs it
    except ImportError:
        print(f"liapq: {path} not drawn: matplotlib is not installed (pip install matplotlib, "
              "or apt install python3-matplotlib)", file=sys.stderr)
        return
    team_picture(game, most_likely_path(game, learners), path, title)


def progress_text(trials: int, iterations: int, solved_states, start_state_solved, steps_per_s: float | None,
                  elapsed_s: float, width: int | None = None) -> str:
    """
    Return the one-line progress of a run (``liapq train``, ``liapq launch``), cut to ``width``.

    Every number says what it is: ``solved states: robot 0 164, robot 1 161`` (states each
    learner has labeled solved, not a fraction), ``s0 solved by: robot 0`` (Definition 2).
    """
    solved = ", ".join(f"robot {j} {n}" for j, n in enumerate(solved_states))
    by = [f"robot {j}" for j, flag in enumerate(start_state_solved) if flag]
    rate = "" if steps_per_s is None else f"{steps_per_s:,.0f} steps/s | "
    text = (f"trials {trials:,} | iterations {iterations:,} | {rate}solved states: {solved} | "
            f"s0 solved by: {', '.join(by) or 'none'} | {elapsed_s:.1f} s")
    return text if width is None or len(text) < width else text[:max(0, width - 2)] + "…"


def terminal_columns(stream) -> int:
    """Return the width of the terminal ``stream`` is on (else what the environment says, or 80)."""
    import os
    import shutil

    try:
        return os.get_terminal_size(stream.fileno()).columns or 80
    except (OSError, ValueError, AttributeError):
        return shutil.get_terminal_size().columns

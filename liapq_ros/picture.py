"""
A picture of a learned team: the grid, its walls, starts, goals and the team's most likely path.

``team_picture(game, path, out)`` draws the most likely joint path of the frozen greedy
policy (``core.diagnostics.most_likely_path``) as one coloured track per robot, with the
time step at every cell it occupies, and marks the cells of a loop when the team never
arrives. ``liapq train --out``, ``liapq launch --out`` and ``liapq play --out`` write it as
``team.png``; ``liapq reproduce`` puts one per coordination scenario in ``docs/figures``.
Needs matplotlib (not the core).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

from .core.diagnostics import JointPath
from .core.game import GridGame

#: Robot colours (matplotlib's tab10), robot j gets COLOURS[j % 10].
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#7f7f7f",
           "#bcbd22", "#17becf")


#: Where robot j's track runs and where its step numbers go, relative to a cell's centre.
TRACK_OFFSETS = ((-0.07, 0.07), (0.07, -0.07), (0.07, 0.07), (-0.07, -0.07))
LABEL_OFFSETS = ((-0.27, 0.3), (0.27, -0.3), (0.27, 0.3), (-0.27, -0.3))


def robot_tracks(game: GridGame, path: JointPath) -> list[list[tuple[tuple[int, int], list[int]]]]:
    """Per robot, its cells along the path in order, each with the time steps spent there."""
    tracks: list[list[tuple[tuple[int, int], list[int]]]] = [[] for _ in range(game.num_robots)]
    for t, state in enumerate(path.states):
        for j, cell in enumerate(game.decode_state(state)):
            track = tracks[j]
            if track and track[-1][0] == cell:
                track[-1][1].append(t)
            else:
                track.append((cell, [t]))
    return tracks


def _steps_label(steps: list[int]) -> str:
    """``0,2,3`` for a few steps, ``4-9`` for a run of consecutive ones, ``4,6,...,15`` else."""
    if len(steps) <= 3:
        return ",".join(map(str, steps))
    if steps[-1] - steps[0] == len(steps) - 1:
        return f"{steps[0]}-{steps[-1]}"
    return f"{steps[0]},{steps[1]},...,{steps[-1]}"


#: Title font size (points), and the mean width of one of its characters in inches (DejaVu
#: Sans, matplotlib's default, averages about 0.6 em over digits, letters and punctuation).
TITLE_FONT_SIZE = 8
TITLE_CHARACTER_IN = 0.6 * TITLE_FONT_SIZE / 72


def wrap_title(text: str, width_in: float) -> str:
    """
    Return ``text`` with its lines broken at spaces so that each fits ``width_in`` inches.

    A narrow grid (3 cells) gives a figure under 4 inches wide, where one line of a run's
    title (rule, seed, V^pi, V*, P(reach), deployment) would be cut at both edges.
    """
    columns = max(20, int(0.95 * width_in / TITLE_CHARACTER_IN))
    return "\n".join(wrapped for line in text.split("\n")
                     for wrapped in (textwrap.wrap(line, columns, break_long_words=False) or [""]))


def draw_team(game: GridGame, path: JointPath, title: str = ""):
    """Return a matplotlib figure of ``path`` on ``game``'s grid (close it after use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    cell = 0.9
    width_in = 1.0 + cell * game.width
    fig, ax = plt.subplots(figsize=(width_in, 1.4 + cell * game.height), dpi=110)
    ax.set_xlim(-0.5, game.width - 0.5)
    ax.set_ylim(-0.5, game.height - 0.5)
    ax.set_aspect("equal")
    ax.set_xticks(range(game.width))
    ax.set_yticks(range(game.height))
    ax.tick_params(length=0, labelsize=7)
    for x in range(game.width + 1):
        ax.axvline(x - 0.5, color="#cccccc", lw=0.8, zorder=0)
    for y in range(game.height + 1):
        ax.axhline(y - 0.5, color="#cccccc", lw=0.8, zorder=0)
    for x, y in game.obstacles:
        ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, color="#444444", zorder=1))
    loop_cells = {c for s in path.loop_states for c in game.decode_state(s)}
    for x, y in loop_cells:
        ax.add_patch(Rectangle((x - 0.47, y - 0.47), 0.94, 0.94, fill=False, ls="--", lw=2.0, ec="#e41a1c",
                               zorder=2))
    tracks = robot_tracks(game, path)
    for j, track in enumerate(tracks):
        colour = COLOURS[j % len(COLOURS)]
        # Per-robot offsets keep crossing tracks, their step labels and markers apart.
        dx, dy = TRACK_OFFSETS[j % len(TRACK_OFFSETS)]
        lx, ly = LABEL_OFFSETS[j % len(LABEL_OFFSETS)]
        xs = [c[0] + dx for c, _ in track]
        ys = [c[1] + dy for c, _ in track]
        ax.plot(xs, ys, "-", color=colour, lw=2.2, alpha=0.75, zorder=3)
        ax.plot(xs[-1:], ys[-1:], "o", color=colour, ms=4, zorder=3)
        steps_in_cell: dict[tuple[int, int], list[int]] = {}
        for cell_xy, steps in track:
            steps_in_cell.setdefault(cell_xy, []).extend(steps)
        for (cx, cy), steps in steps_in_cell.items():
            ax.text(cx + lx, cy + ly, _steps_label(sorted(steps)), color=colour, fontsize=7, ha="center",
                    va="center", zorder=5, fontweight="bold")
        (sx, sy), (gx, gy) = game.starts[j], game.goals[j]
        ax.add_patch(Circle((sx + dx, sy + dy), 0.13, color=colour, zorder=4))
        ax.text(sx + dx, sy + dy, f"S{j}", color="white", fontsize=6, ha="center", va="center", zorder=6,
                fontweight="bold")
        ax.add_patch(Rectangle((gx - dx - 0.13, gy - dy - 0.13), 0.26, 0.26, fill=False, ec=colour, lw=1.8,
                               zorder=4))
        ax.text(gx - dx, gy - dy, f"G{j}", color=colour, fontsize=6, ha="center", va="center", zorder=6,
                fontweight="bold")
    if path.reached_terminal:
        status = f"arrives in {len(path.states) - 1} steps (most likely path)"
    elif path.loops:
        status = f"loops from step {path.loop_start} and never arrives (dashed: the loop's cells)"
    else:
        status = f"has not arrived after {len(path.states) - 1} steps"
    text = (title + "\n" if title else "") + "the team " + status + "\nnumbers: time steps in a cell"
    ax.set_title(wrap_title(text, width_in), fontsize=TITLE_FONT_SIZE)
    fig.tight_layout()
    return fig


def team_picture(game: GridGame, path: JointPath, out: str | Path, title: str = "") -> Path:
    """Draw ``path`` on ``game``'s grid (:func:`draw_team`) and save it as a PNG at ``out`` (written atomically)."""
    import matplotlib.pyplot as plt

    from .core.tables import atomic_write

    fig = draw_team(game, path, title)
    try:
        return atomic_write(out, lambda handle: fig.savefig(handle, format="png"))
    finally:
        plt.close(fig)

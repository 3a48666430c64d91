"""The team picture (``liapq_ros.picture``): what it draws and that its title fits the figure."""

from __future__ import annotations

import pytest

pytest.importorskip("matplotlib")

from liapq_ros.core.diagnostics import most_likely_path  # noqa: E402
from liapq_ros.core.learner import LearnerConfig, make_learner  # noqa: E402
from liapq_ros.core.scenario import config_directory, scenario_from_files  # noqa: E402
from liapq_ros.picture import draw_team, team_picture, wrap_title  # noqa: E402

#: A reproduction's title, as long as they come (experiments/runs.py).
LONG_TITLE = ("LIAPQ eps = 0.01, the default rule with the value check, seed 10: V^pi(s0) -0.35231 "
              "(V* -0.28675), P(reach) 0.9950, deployed success 0.975 over 200 episodes")


def untrained_team(config_file: str):
    game = scenario_from_files([config_directory() / config_file]).run.game
    learners = [make_learner(game, LearnerConfig(j, algorithm="iapq")) for j in range(game.num_robots)]
    return game, most_likely_path(game, learners)


def test_wrap_title_breaks_at_spaces_and_keeps_every_word():
    text = wrap_title(LONG_TITLE + "\nthe team arrives in 12 steps", 3.7)
    lines = text.split("\n")
    assert len(lines) > 3 and max(map(len, lines)) <= 60
    assert " ".join(text.split()) == " ".join((LONG_TITLE + " the team arrives in 12 steps").split())
    assert wrap_title("short", 3.7) == "short"


@pytest.mark.parametrize("config_file", ["door_three_robots.yaml", "pocket.yaml", "door.yaml"])
def test_the_title_of_a_narrow_grid_stays_inside_the_figure(config_file):
    import matplotlib.pyplot as plt

    game, path = untrained_team(config_file)
    fig = draw_team(game, path, LONG_TITLE)
    try:
        fig.canvas.draw()
        box = fig.axes[0].title.get_window_extent(fig.canvas.get_renderer())
        assert 0 <= box.x0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height
    finally:
        plt.close(fig)


def test_team_picture_writes_a_png(tmp_path):
    game, path = untrained_team("door.yaml")
    out = team_picture(game, path, tmp_path / "team.png", LONG_TITLE)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

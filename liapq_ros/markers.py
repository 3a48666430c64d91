"""
RViz markers of the grid world (``visualization_msgs/MarkerArray`` on ``/world/markers``).

Frame ``map``, one metre per cell, cell (x, y) centred at (x + 0.5, y + 0.5). Namespaces:
``grid`` (cell lines), ``obstacles``, ``goals`` (one flat square per robot, in its colour),
``robots`` (one cylinder per robot) and ``labels`` (robot numbers).
"""

from __future__ import annotations

from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from .core.game import GridGame

FRAME = "map"
PALETTE = ((0.90, 0.30, 0.20), (0.20, 0.45, 0.90), (0.20, 0.70, 0.30), (0.85, 0.65, 0.10),
           (0.60, 0.30, 0.80), (0.10, 0.70, 0.75))


def _color(i: int, alpha: float = 1.0) -> ColorRGBA:
    r, g, b = PALETTE[i % len(PALETTE)]
    return ColorRGBA(r=r, g=g, b=b, a=alpha)


def _marker(ns: str, marker_id: int, kind: int, stamp: Time) -> Marker:
    m = Marker()
    m.header.frame_id = FRAME
    m.header.stamp = stamp
    m.ns, m.id, m.type, m.action = ns, marker_id, kind, Marker.ADD
    m.pose.orientation.w = 1.0
    return m


def world_markers(game: GridGame, state: int, stamp: Time) -> MarkerArray:
    """Every marker of the world in ``state``."""
    markers = []
    grid = _marker("grid", 0, Marker.LINE_LIST, stamp)
    grid.scale.x = 0.02
    grid.color = ColorRGBA(r=0.6, g=0.6, b=0.6, a=1.0)
    for x in range(game.width + 1):
        grid.points += [Point(x=float(x), y=0.0), Point(x=float(x), y=float(game.height))]
    for y in range(game.height + 1):
        grid.points += [Point(x=0.0, y=float(y)), Point(x=float(game.width), y=float(y))]
    markers.append(grid)

    obstacles = _marker("obstacles", 0, Marker.CUBE_LIST, stamp)
    obstacles.scale.x = obstacles.scale.y = 1.0
    obstacles.scale.z = 0.5
    obstacles.color = ColorRGBA(r=0.2, g=0.2, b=0.2, a=1.0)
    obstacles.pose.position.z = 0.25
    obstacles.points = [Point(x=x + 0.5, y=y + 0.5) for x, y in sorted(game.obstacles)]
    markers.append(obstacles)

    for j, (x, y) in enumerate(game.goals):
        goal = _marker("goals", j, Marker.CUBE, stamp)
        goal.scale.x = goal.scale.y = 0.9
        goal.scale.z = 0.02
        goal.pose.position.x, goal.pose.position.y = x + 0.5, y + 0.5
        goal.color = _color(j, 0.35)
        markers.append(goal)

    for j, (x, y) in enumerate(game.decode_state(state)):
        robot = _marker("robots", j, Marker.CYLINDER, stamp)
        robot.scale.x = robot.scale.y = 0.6
        robot.scale.z = 0.3
        robot.pose.position.x, robot.pose.position.y, robot.pose.position.z = x + 0.5, y + 0.5, 0.15
        robot.color = _color(j)
        markers.append(robot)
        label = _marker("labels", j, Marker.TEXT_VIEW_FACING, stamp)
        label.text = str(j)
        label.scale.z = 0.4
        label.pose.position.x, label.pose.position.y, label.pose.position.z = x + 0.5, y + 0.5, 0.6
        label.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        markers.append(label)
    return MarkerArray(markers=markers)

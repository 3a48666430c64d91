"""
The lock-step messages as std_msgs arrays and as their serialized bytes (``liapq_ros.messages``).

The nodes write and read the lock-step topics as bytes (``RawArray``): those bytes must be
what rclpy serializes for the message object, but for the alignment padding, which the type
support leaves unset (so ``ros2 topic echo`` and any subscriber see the documented message),
and every field is checked as before.
"""

from __future__ import annotations

import math

import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, Int64MultiArray

from rosgraph_util import TINY_GAME

from liapq_ros import messages as m
from liapq_ros.core.game import GridGame
from liapq_ros.core.parameters import parse_set_option
from liapq_ros.core.protocol import ActionReply, TrialKind, TrialReport
from liapq_ros.core.world import WorldSimulation
from liapq_ros.lockstep.checks import MalformedMessage


def same_bytes(raw: bytes, wire: bytes, codec: m.RawArray) -> bool:
    """Whether two serializations of one message agree but for their padding bytes."""
    assert codec.fast
    prefix = len(codec.prefix)
    return len(raw) == len(wire) and codec._has_prefix(wire) and codec._has_prefix(raw) \
        and raw[prefix:] == wire[prefix:]


def _tiny_game(num_robots: int = 2) -> GridGame:
    values = dict(parse_set_option(s) for s in TINY_GAME)
    if num_robots == 2:
        return GridGame.from_flat(width=values["width"], height=values["height"], starts=values["starts"],
                                  goals=values["goals"], success_probability=0.9)
    return GridGame.from_flat(width=4, height=4, starts=[0, 0, 3, 0, 0, 3], goals=[3, 3, 0, 3, 3, 0],
                              success_probability=0.8)


@pytest.mark.parametrize("num_robots", [2, 3])
def test_every_observation_of_a_run_travels_as_the_bytes_of_its_message_and_back(num_robots):
    game = _tiny_game(num_robots)
    codec = m.step_codec(game)
    world = WorldSimulation(game, 5, 12)
    seen = 0
    for trial, kind in enumerate([TrialKind.LEARN, TrialKind.VERIFY, TrialKind.PLAY] * 4, start=1):
        obs = world.start_trial(trial, game.start_state, kind)
        while True:
            msg = m.encode_step(game, obs, 4242)
            raw = codec.encode_raw(obs, 4242)
            assert same_bytes(raw, serialize_message(msg), codec.raw)     # the same message on the wire
            assert deserialize_message(raw, Float64MultiArray) == msg
            assert codec.decode_raw(raw) == m.decode_step(game, msg) == (obs, 4242)
            assert msg.layout.dim[0].label == m.step_label(num_robots) and len(msg.data) == m.step_size(num_robots)
            seen += 1
            if obs.trial_end:
                break
            obs = world.advance([ActionReply(trial, obs.step, j, (obs.step + j) % 4, False)
                                 for j in range(num_robots)])
    assert seen > 30


def test_actions_and_reports_travel_as_the_bytes_of_their_messages_and_back():
    game = _tiny_game()
    reply = ActionReply(7, 3, 1, 2, True)
    raw = m.encode_action_raw(reply, 99)
    actions = m.raw_array(Int64MultiArray, m.ACTION_LABEL, 6)
    assert same_bytes(raw, serialize_message(m.encode_action(reply, 99)), actions)
    assert m.decode_action_raw(game, raw) == m.decode_action(game, m.encode_action(reply, 99)) == (reply, 99)
    report = TrialReport(7, 1, 4, 100, True, 5, 3, 12, 40)
    raw = m.encode_report_raw(report, 99)
    reports = m.raw_array(Int64MultiArray, m.REPORT_LABEL, 10)
    assert same_bytes(raw, serialize_message(m.encode_report(report, 99)), reports)
    assert deserialize_message(raw, Int64MultiArray) == m.encode_report(report, 99)
    assert m.decode_report_raw(game, raw) == (report, 99)


def test_bytes_of_another_layout_are_read_as_the_message_and_checked_and_garbage_is_malformed():
    game = _tiny_game()
    codec = m.step_codec(game)
    obs = WorldSimulation(game, 5, 12).start_trial(1, game.start_state)
    unlabelled = Float64MultiArray(data=list(codec.values(obs, 7)))           # no layout: another prefix
    assert codec.decode_raw(serialize_message(unlabelled)) == (obs, 7)
    with pytest.raises(MalformedMessage):
        codec.decode_raw(b"\x00\x01\x00\x00garbage")
    short = Int64MultiArray(data=[1, 2, 3])
    with pytest.raises(MalformedMessage, match="3 values"):
        m.decode_action_raw(game, serialize_message(short))


def test_the_step_checks_refuse_what_the_world_cannot_send():
    game = _tiny_game()
    codec = m.step_codec(game)
    obs = WorldSimulation(game, 5, 12).start_trial(1, game.start_state)
    good = list(codec.values(obs, 7))
    codec.decode(good)
    n = game.num_robots
    bad = {"trial": (0, -1.0), "step": (1, 0.5), "state.x0": (2, float(game.width)), "state.y1": (5, math.nan),
           "mix": (2 + 2 * n, 1.0), "action": (2 + 2 * n, 7.0), "rewards": (2 + 3 * n, math.inf),
           "terminal": (2 + 6 * n, 1.0), "trial_end": (3 + 6 * n, 2.0), "kind": (4 + 6 * n, 9.0),
           "world": (5 + 6 * n, -3.0)}
    for name, (index, value) in bad.items():
        data = list(good)
        data[index] = value
        with pytest.raises(MalformedMessage):
            codec.decode(data)
        with pytest.raises(MalformedMessage):
            codec.decode_raw(codec.raw.encode(data))
    with pytest.raises(MalformedMessage, match="values"):
        codec.decode(good[:-1])

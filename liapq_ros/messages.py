"""
The protocol objects of ``liapq_ros.core.protocol`` as standard ROS messages.

Only common_interfaces types are used (an ament_python package cannot generate messages).
Array layouts are fixed and documented in docs/topics.md; the one ``layout.dim`` label of each
array names its fields so that ``ros2 topic echo`` shows what they are. Decoding checks
every field and raises :class:`MalformedMessage`, so nodes can drop and count bad input.

The lock-step topics (observations, actions, reports) also travel as their serialized
bytes (:class:`RawArray`): the same std_msgs message on the wire, written and read with
``struct`` instead of building Python message objects, which cost more than learning a step.
"""

from __future__ import annotations

import math
import secrets
import struct
from dataclasses import dataclass
from typing import Sequence

from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, MultiArrayLayout

from .core.game import NUM_ACTIONS, GridGame
from .core.protocol import NO_ACTION, NO_STATE, ActionReply, StepObservation, TrialKind, TrialOutcome, TrialReport
from .lockstep.checks import (HALT_REASONS, MalformedMessage, is_possible_outcome,  # noqa: F401 - re-exported
                              next_observation_problem, start_observation_problem)
from .lockstep.membership import TrialCommand, halt_text, parse_halt  # noqa: F401 - re-exported


def _layout(label: str, size: int) -> MultiArrayLayout:
    return MultiArrayLayout(dim=[MultiArrayDimension(label=label, size=size, stride=size)])


def _labelled(msg, label: str, size: int):
    msg.layout = _layout(label, size)
    return msg


class RawArray:
    """
    A ``Float64MultiArray`` or ``Int64MultiArray`` of ``size`` values labelled ``label``, as serialized bytes.

    What DDS carries is the message's CDR serialization: a fixed prefix (the encapsulation,
    the layout with its label, the array's length, alignment padding) and the values.
    :meth:`encode` packs values after the prefix; :meth:`values` unpacks bytes that carry
    this prefix (padding bytes are not compared: the type support leaves them as they
    were) and reads anything else (another layout, another byte order) as a message. The
    prefix is checked against rclpy's own serialization of the message and read back by
    its type support, so the bytes are the message ``ros2 topic echo`` shows; should that
    check fail (another encoding), every message goes through the type support instead.
    """

    def __init__(self, msg_type, label: str, size: int):
        from rclpy.serialization import deserialize_message, serialize_message

        self.msg_type = msg_type
        code = "d" if msg_type is Float64MultiArray else "q"
        kind = float if code == "d" else int
        template = msg_type(layout=_layout(label, size), data=[kind(i + 1) for i in range(size)])
        wire = serialize_message(template)
        order = "<" if wire[1] == 1 else ">"          # the encapsulation: CDR little or big endian
        self.struct = struct.Struct(f"{order}{size}{code}")
        self.prefix, self.fields = _cdr_array_prefix(label, size, order, self.struct.size // size)
        self.length = len(self.prefix) + self.struct.size
        packed = self.struct.pack(*template.data)
        self.fast = (len(wire) == self.length and self._has_prefix(wire) and wire[len(self.prefix):] == packed
                     and deserialize_message(self.prefix + packed, msg_type) == template)

    def _has_prefix(self, raw: bytes) -> bool:
        prefix = self.prefix
        return all(raw[a:b] == prefix[a:b] for a, b in self.fields)

    def encode(self, values: Sequence) -> bytes:
        """Return the serialized message of ``values`` (exactly ``size`` of them)."""
        if self.fast:
            return self.prefix + self.struct.pack(*values)
        from rclpy.serialization import serialize_message

        msg = self.msg_type(data=values)
        msg.layout = _layout(*self._label_and_size())
        return serialize_message(msg)

    def _label_and_size(self) -> tuple[str, int]:
        from rclpy.serialization import deserialize_message

        dim = deserialize_message(self.prefix + bytes(self.struct.size), self.msg_type).layout.dim[0]
        return dim.label, dim.size

    def values(self, raw: bytes) -> tuple:
        """Return the values of a serialized message (:class:`MalformedMessage` if it is not one)."""
        if self.fast and len(raw) == self.length and self._has_prefix(raw):
            return self.struct.unpack_from(raw, len(self.prefix))
        from rclpy.serialization import deserialize_message

        try:
            return tuple(deserialize_message(raw, self.msg_type).data)
        except Exception as exc:  # noqa: BLE001 - whatever the type support says of bad bytes
            raise MalformedMessage(f"not a {self.msg_type.__name__}: {exc}") from None


def _cdr_array_prefix(label: str, size: int, order: str, element: int) -> tuple[bytes, list[tuple[int, int]]]:
    """
    Return the CDR bytes of a one-dimension ``*MultiArray`` before its values, and where its fields are.

    The encapsulation (plain CDR, the byte order), the layout (one dimension: its label,
    size and stride; ``data_offset`` 0) and the values' count, each aligned to its size
    from the end of the encapsulation, the padding zero; then the padding to the values.
    """
    out = bytearray(b"\x00\x01\x00\x00" if order == "<" else b"\x00\x00\x00\x00")
    fields = [(0, 4)]

    def put(data: bytes, align: int) -> None:
        out.extend(bytes(-(len(out) - 4) % align))
        start = len(out)
        out.extend(data)
        if fields[-1][1] == start:
            fields[-1] = (fields[-1][0], len(out))
        else:
            fields.append((start, len(out)))

    text = label.encode() + b"\x00"
    put(struct.pack(order + "I", 1), 4)                             # one dimension
    put(struct.pack(order + "I", len(text)) + text, 4)              # its label
    put(struct.pack(order + "4I", size, size, 0, size), 4)          # size, stride, data_offset, the values' count
    out.extend(bytes(-(len(out) - 4) % element))
    return bytes(out), fields


_RAW_ARRAYS: dict[tuple, RawArray] = {}


def raw_array(msg_type, label: str, size: int) -> RawArray:
    """Return the (shared) :class:`RawArray` of that message type, label and size."""
    key = (msg_type, label, size)
    codec = _RAW_ARRAYS.get(key)
    if codec is None:
        codec = _RAW_ARRAYS[key] = RawArray(msg_type, label, size)
    return codec


def step_label(num_robots: int) -> str:
    n = num_robots
    return (f"trial,step,state_xy[{2 * n}],actions[{n}],rewards[{n}],next_state_xy[{2 * n}],"
            "terminal,trial_end,kind,world")


def step_size(num_robots: int) -> int:
    return 6 + 6 * num_robots


#: The trial kinds a message may carry (``core.protocol.TrialKind``).
KINDS = tuple(int(k) for k in TrialKind)


def _kind(value, name: str = "kind") -> TrialKind:
    if value not in KINDS or (isinstance(value, float) and value != int(value)):
        raise MalformedMessage(f"{name}={value!r} is not a trial kind (one of {', '.join(map(str, KINDS))})")
    return TrialKind(int(value))


class StepCodec:
    """
    ``/world/step`` of one game: an observation to its values and back, with every field checked.

    The cells of a joint state and the actions of a joint action are remembered once
    computed (at most :data:`CODEC_MEMORY` states), so a step is encoded and checked
    without a loop per robot; what is not remembered is checked field by field.
    """

    def __init__(self, game: GridGame):
        self.game = game
        n = self.num_robots = game.num_robots
        self.size = step_size(n)
        self.label = step_label(n)
        self._xy: dict[int, tuple[float, ...]] = {}         # joint state -> its cells, as floats
        self._state_of: dict[tuple, int] = {}               # cells (floats) -> joint state, checked
        actions = {NO_ACTION: (float(NO_ACTION),) * n}
        for joint in range(game.num_joint_actions):
            actions[joint] = tuple(float(a) for a in game.decode_action(joint))
        self._actions = actions                             # joint action -> every robot's action
        self._joint_of = {v: k for k, v in actions.items()}  # and back (only these are well formed)
        self._raw: RawArray | None = None

    @property
    def raw(self) -> RawArray:
        """Return the serialized form of this game's steps (made on first use: it needs the type support)."""
        if self._raw is None:
            self._raw = RawArray(Float64MultiArray, self.label, self.size)
        return self._raw

    def cells(self, state: int) -> tuple[float, ...]:
        """Return ``x0, y0, x1, y1, ...`` of a joint state."""
        xy = self._xy.get(state)
        if xy is None:
            xy = tuple(float(v) for cell in self.game.decode_state(state) for v in cell)
            if len(self._xy) < CODEC_MEMORY:
                self._xy[state] = xy
        return xy

    def values(self, obs: StepObservation, world: int = 0) -> tuple[float, ...]:
        """Return the values of ``/world/step`` for ``obs`` of world process ``world``."""
        return (float(obs.trial), float(obs.step), *self.cells(obs.state), *self._actions[obs.joint_action],
                *obs.rewards, *self.cells(obs.next_state), float(obs.terminal), float(obs.trial_end),
                float(obs.kind), float(world))

    def encode(self, obs: StepObservation, world: int = 0) -> Float64MultiArray:
        """Return the ``/world/step`` message of ``obs``."""
        return _labelled(Float64MultiArray(data=self.values(obs, world)), self.label, self.size)

    def encode_raw(self, obs: StepObservation, world: int = 0) -> bytes:
        """Return the serialized ``/world/step`` message of ``obs`` (what the world publishes)."""
        return self.raw.encode(self.values(obs, world))

    def decode_raw(self, raw: bytes) -> tuple[StepObservation, int]:
        """Return the observation of serialized ``/world/step`` bytes and the sending world's instance."""
        return self.decode(self.raw.values(raw))

    def _state(self, values: tuple, name: str) -> int:
        state = self._state_of.get(values)
        if state is None:
            state = _cells(self.game, values, name)         # MalformedMessage if it is not a joint state
            if len(self._state_of) < CODEC_MEMORY:
                self._state_of[values] = state
        return state

    def decode(self, data: Sequence[float]) -> tuple[StepObservation, int]:
        """Return the observation of ``/world/step`` values and the sending world's instance."""
        n = self.num_robots
        if len(data) != self.size:
            raise MalformedMessage(f"step has {len(data)} values, expected {self.size}")
        data = tuple(data)
        trial = _as_int(data[0], "trial", 0, 2**53)
        step = _as_int(data[1], "step", 0, 2**53)
        k = 2 + 2 * n
        state = self._state(data[2:k], "state")
        joint_action = self._joint_of.get(data[k:k + n])
        if joint_action is None:
            actions = [_as_int(v, f"action{j}", NO_ACTION, NUM_ACTIONS - 1) for j, v in enumerate(data[k:k + n])]
            raise MalformedMessage(f"actions {actions} mix played and missing actions")
        k += n
        rewards = data[k:k + n]
        if not all(map(math.isfinite, rewards)):
            raise MalformedMessage(f"rewards {rewards} are not finite")
        k += n
        next_state = self._state(data[k:k + 2 * n], "next_state")
        k += 2 * n
        terminal = _FLAGS.get(data[k])
        if terminal is None:
            terminal = _as_int(data[k], "terminal", 0, 1) == 1
        trial_end = _FLAGS.get(data[k + 1])
        if trial_end is None:
            trial_end = _as_int(data[k + 1], "trial_end", 0, 1) == 1
        kind = _KIND_OF.get(data[k + 2])
        if kind is None:
            kind = _kind(data[k + 2])
        world = _as_int(data[k + 3], "world", 0, 2**53)
        if terminal != (next_state == self.game.terminal_state):
            raise MalformedMessage("terminal flag does not match next_state")
        return StepObservation(trial, step, state, joint_action, rewards, next_state, terminal, trial_end,
                               kind), world


#: A step codec remembers the cells of at most this many joint states (both ways).
CODEC_MEMORY = 1 << 17
_FLAGS = {0.0: False, 1.0: True}
_KIND_OF = {float(k): TrialKind(k) for k in KINDS}
_CODECS: dict[int, tuple[GridGame, StepCodec]] = {}


def step_codec(game: GridGame) -> StepCodec:
    """Return the (shared) :class:`StepCodec` of ``game``."""
    entry = _CODECS.get(id(game))
    if entry is None or entry[0] is not game:
        entry = _CODECS[id(game)] = (game, StepCodec(game))
    return entry[1]


def encode_step(game: GridGame, obs: StepObservation, world: int = 0) -> Float64MultiArray:
    """``/world/step``: one observation of world process ``world``, all fields in one array (atomic)."""
    return step_codec(game).encode(obs, world)


def _as_int(value: float, name: str, lo: int, hi: int) -> int:
    if not math.isfinite(value) or value != int(value) or not (lo <= value <= hi):
        raise MalformedMessage(f"{name}={value!r} is not an integer in [{lo}, {hi}]")
    return int(value)


def _cells(game: GridGame, values: Sequence[float], name: str) -> int:
    cells = []
    for j in range(game.num_robots):
        x = _as_int(values[2 * j], f"{name}.x{j}", 0, game.width - 1)
        y = _as_int(values[2 * j + 1], f"{name}.y{j}", 0, game.height - 1)
        cells.append((x, y))
    return game.encode_state(cells)


def decode_step(game: GridGame, msg: Float64MultiArray) -> tuple[StepObservation, int]:
    """Return the observation and the sending world's instance."""
    return step_codec(game).decode(msg.data)


ACTION_LABEL = "trial,step,robot,action,in_solved_state,instance"


def action_values(reply: ActionReply, instance: int = 0) -> tuple[int, ...]:
    """Return the values of ``/robot_<j>/action`` for ``reply`` of learner process ``instance``."""
    return (reply.trial, reply.step, reply.robot, reply.action, int(reply.in_solved_state), instance)


def encode_action(reply: ActionReply, instance: int = 0) -> Int64MultiArray:
    """``/robot_<j>/action``: learner process ``instance``'s action for the observed step."""
    return _labelled(Int64MultiArray(data=action_values(reply, instance)), ACTION_LABEL, 6)


def encode_action_raw(reply: ActionReply, instance: int = 0) -> bytes:
    """Return the serialized ``/robot_<j>/action`` message (what a learner publishes)."""
    return raw_array(Int64MultiArray, ACTION_LABEL, 6).encode(action_values(reply, instance))


def decode_action_raw(game: GridGame, raw: bytes) -> tuple[ActionReply, int]:
    """Return the action of serialized ``/robot_<j>/action`` bytes and the sending learner's instance."""
    return decode_action_values(game, raw_array(Int64MultiArray, ACTION_LABEL, 6).values(raw))


def decode_action(game: GridGame, msg: Int64MultiArray) -> tuple[ActionReply, int]:
    """Return the action and the sending learner's instance."""
    return decode_action_values(game, msg.data)


def decode_action_values(game: GridGame, data: Sequence[int]) -> tuple[ActionReply, int]:
    """Return the action of ``/robot_<j>/action`` values and the sending learner's instance."""
    if len(data) != 6:
        raise MalformedMessage(f"action has {len(data)} values, expected 6")
    trial, step, robot, action, solved, instance = data
    if not (0 <= robot < game.num_robots):
        raise MalformedMessage(f"robot {robot} is not in [0, {game.num_robots - 1}]")
    if not (0 <= action < NUM_ACTIONS):
        raise MalformedMessage(f"action {action} is not in [0, {NUM_ACTIONS - 1}]")
    if solved not in (0, 1) or trial < 0 or step < 0 or instance < 0:
        raise MalformedMessage(f"action message {list(data)} has an out-of-range field")
    return ActionReply(trial, step, robot, action, bool(solved)), instance


REPORT_LABEL = ("trial,robot,steps,iterations,start_state_solved,proposal,proposal_updates,"
                "solved_states,known_states,instance")


def encode_report(report: TrialReport, instance: int) -> Int64MultiArray:
    """
    ``/robot_<j>/trial_report``: the learner's end-of-trial report (trial 0: ready).

    ``instance`` identifies the learner process (see :func:`new_instance_id`), so the
    coordinator can tell a restarted learner, or a second one for the same robot.
    """
    return _labelled(Int64MultiArray(data=report_values(report, instance)), REPORT_LABEL, 10)


def report_values(report: TrialReport, instance: int) -> tuple[int, ...]:
    """Return the values of ``/robot_<j>/trial_report`` for ``report`` of learner process ``instance``."""
    return (report.trial, report.robot, report.steps, report.iterations, int(report.start_state_solved),
            report.proposal, report.proposal_updates, report.solved_states, report.known_states, instance)


def encode_report_raw(report: TrialReport, instance: int) -> bytes:
    """Return the serialized ``/robot_<j>/trial_report`` message (what a learner publishes)."""
    return raw_array(Int64MultiArray, REPORT_LABEL, 10).encode(report_values(report, instance))


def decode_report_raw(game: GridGame, raw: bytes) -> tuple[TrialReport, int]:
    """Return the report of serialized ``/robot_<j>/trial_report`` bytes and the sending learner's instance."""
    return decode_report_values(game, raw_array(Int64MultiArray, REPORT_LABEL, 10).values(raw))


def decode_report(game: GridGame, msg: Int64MultiArray) -> tuple[TrialReport, int]:
    """Return the report and the sending learner's instance id."""
    return decode_report_values(game, msg.data)


def decode_report_values(game: GridGame, data: Sequence[int]) -> tuple[TrialReport, int]:
    """Return the report of ``/robot_<j>/trial_report`` values and the sending learner's instance id."""
    if len(data) != 10:
        raise MalformedMessage(f"trial report has {len(data)} values, expected 10")
    trial, robot, steps, iterations, solved, proposal, updates, n_solved, known, instance = data
    if not (0 <= robot < game.num_robots):
        raise MalformedMessage(f"robot {robot} is not in [0, {game.num_robots - 1}]")
    if solved not in (0, 1) or min(trial, steps, iterations, updates, n_solved, known) < 0 or instance <= 0:
        raise MalformedMessage(f"trial report {list(data)} has an out-of-range field")
    if proposal != NO_STATE and not (0 <= proposal < game.num_joint_states):
        raise MalformedMessage(f"proposal {proposal} is not a joint state")
    return TrialReport(trial, robot, steps, iterations, bool(solved), proposal, updates, n_solved, known), instance


# --------------------------------------------------------------------------------------
# Heartbeats: who is alive (QoS liveliness) and which process it is (instance id)
# --------------------------------------------------------------------------------------
def new_instance_id() -> int:
    """
    Return a random positive id for one node process (not drawn from the run's seeded streams).

    Below 2^52, so it also travels exactly in a float64 array.
    """
    return secrets.randbits(52) | 1


LEARNER_HEARTBEAT_LABEL = "robot,instance,started_ns,trials,iterations,run"


@dataclass(frozen=True)
class LearnerHeartbeat:
    robot: int
    instance: int
    started_ns: int             # wall clock (ns since the epoch) when the process started
    trials: int
    iterations: int
    run: int = 0                # the run it belongs to (0: no coordinator's game accepted yet)


def encode_learner_heartbeat(beat: LearnerHeartbeat) -> Int64MultiArray:
    data = [beat.robot, beat.instance, beat.started_ns, beat.trials, beat.iterations, beat.run]
    return _labelled(Int64MultiArray(data=data), LEARNER_HEARTBEAT_LABEL, len(data))


def decode_learner_heartbeat(game: GridGame, msg: Int64MultiArray) -> LearnerHeartbeat:
    data = list(msg.data)
    if len(data) != 6:
        raise MalformedMessage(f"learner heartbeat has {len(data)} values, expected 6")
    robot, instance, started, trials, iterations, run = data
    if not (0 <= robot < game.num_robots) or instance <= 0 or min(started, trials, iterations, run) < 0:
        raise MalformedMessage(f"learner heartbeat {data} has an out-of-range field")
    return LearnerHeartbeat(robot, instance, started, trials, iterations, run)


WORLD_HEARTBEAT_LABEL = "instance,started_ns,trial,step,iterations,run"


@dataclass(frozen=True)
class WorldHeartbeat:
    instance: int
    started_ns: int
    trial: int
    step: int
    iterations: int
    run: int = 0                # the run it belongs to (0: no coordinator's game accepted yet)


def encode_world_heartbeat(beat: WorldHeartbeat) -> Int64MultiArray:
    data = [beat.instance, beat.started_ns, beat.trial, beat.step, beat.iterations, beat.run]
    return _labelled(Int64MultiArray(data=data), WORLD_HEARTBEAT_LABEL, len(data))


def decode_world_heartbeat(msg: Int64MultiArray) -> WorldHeartbeat:
    data = list(msg.data)
    if len(data) != 6:
        raise MalformedMessage(f"world heartbeat has {len(data)} values, expected 6")
    if data[0] <= 0 or min(data[1:]) < 0:
        raise MalformedMessage(f"world heartbeat {data} has an out-of-range field")
    return WorldHeartbeat(*data)


COORDINATOR_HEARTBEAT_LABEL = "run,started_ns,trial,trials_done,iterations"


@dataclass(frozen=True)
class CoordinatorHeartbeat:
    run: int
    started_ns: int
    trial: int                  # the trial in progress (0: not started)
    trials_done: int
    iterations: int


def encode_coordinator_heartbeat(beat: CoordinatorHeartbeat) -> Int64MultiArray:
    data = [beat.run, beat.started_ns, beat.trial, beat.trials_done, beat.iterations]
    return _labelled(Int64MultiArray(data=data), COORDINATOR_HEARTBEAT_LABEL, len(data))


def decode_coordinator_heartbeat(msg: Int64MultiArray) -> CoordinatorHeartbeat:
    data = list(msg.data)
    if len(data) != 5:
        raise MalformedMessage(f"coordinator heartbeat has {len(data)} values, expected 5")
    if data[0] <= 0 or min(data[1:]) < 0:
        raise MalformedMessage(f"coordinator heartbeat {data} has an out-of-range field")
    return CoordinatorHeartbeat(*data)


TRIAL_START_LABEL = "trial,start_state,start_state_xy[2n],kind,run,world,learners[n]"


def encode_trial_start(game: GridGame, command: TrialCommand) -> Int64MultiArray:
    """``/coordinator/trial_start``: the next trial, its start state (index and cells), kind, run and processes."""
    xy = [v for cell in game.decode_state(command.start_state) for v in cell]
    data = [command.trial, command.start_state, *xy, int(command.kind), command.run, command.world,
            *command.learners]
    return _labelled(Int64MultiArray(data=data), TRIAL_START_LABEL, len(data))


def decode_trial_start(game: GridGame, msg: Int64MultiArray) -> TrialCommand:
    """Return the trial command."""
    data = list(msg.data)
    n = game.num_robots
    size = 5 + 3 * n
    if len(data) != size:
        raise MalformedMessage(f"trial start has {len(data)} values, expected {size}")
    trial, state = data[0], data[1]
    if trial < 1 or not (0 <= state < game.num_joint_states):
        raise MalformedMessage(f"trial start {data} is out of range")
    if _cells(game, [float(v) for v in data[2:2 + 2 * n]], "start_state") != state:
        raise MalformedMessage(f"trial start {data}: cells do not match the state index")
    kind = _kind(data[2 + 2 * n])
    run, world, learners = data[3 + 2 * n], data[4 + 2 * n], tuple(data[5 + 2 * n:])
    if run <= 0 or min(world, *learners) < 0:
        raise MalformedMessage(f"trial start {data}: run or process ids out of range")
    return TrialCommand(trial, state, kind, run, world, learners)


TRIAL_OUTCOME_LABEL = "trial,kind,steps,reached_terminal,collisions,discounted_return,world"


def encode_trial_outcome(outcome: TrialOutcome, world: int = 0) -> Float64MultiArray:
    """``/world/trial_outcome``: how a trial went, as world process ``world`` saw it (deployment statistics)."""
    data = [float(outcome.trial), float(outcome.kind), float(outcome.steps), float(outcome.reached_terminal),
            float(outcome.collisions), float(outcome.discounted_return), float(world)]
    return _labelled(Float64MultiArray(data=data), TRIAL_OUTCOME_LABEL, len(data))


def decode_trial_outcome(msg: Float64MultiArray) -> tuple[TrialOutcome, int]:
    """Return the outcome and the sending world's instance."""
    data = list(msg.data)
    if len(data) != 7:
        raise MalformedMessage(f"trial outcome has {len(data)} values, expected 7")
    trial = _as_int(data[0], "trial", 1, 2**53)
    kind = _kind(data[1])
    steps = _as_int(data[2], "steps", 0, 2**53)
    reached = _as_int(data[3], "reached_terminal", 0, 1) == 1
    collisions = _as_int(data[4], "collisions", 0, 2**53)
    world = _as_int(data[6], "world", 0, 2**53)
    if not math.isfinite(data[5]) or data[5] > 0.0 or collisions > steps:
        raise MalformedMessage(f"trial outcome {data} has an out-of-range field")
    return TrialOutcome(trial, int(kind), steps, reached, collisions, float(data[5])), world


POLICY_LABEL = "trial,robot,instance,then pairs state,action"


def encode_policy(trial: int, robot: int, table: dict[int, int], instance: int = 0) -> Int64MultiArray:
    """``/robot_<j>/policy``: learner process ``instance``'s greedy action in every state it learned in."""
    data = [trial, robot, instance]
    for state, action in table.items():
        data.append(state)
        data.append(action)
    return _labelled(Int64MultiArray(data=data), POLICY_LABEL, len(data))


def decode_policy(game: GridGame, msg: Int64MultiArray) -> tuple[int, int, dict[int, int], int]:
    """Return (trial, robot, table, the sending learner's instance)."""
    data = list(msg.data)
    if len(data) < 3 or len(data) % 2 == 0:
        raise MalformedMessage(f"policy has {len(data)} values, expected 3 + 2k")
    trial, robot, instance = data[0], data[1], data[2]
    if not (0 <= robot < game.num_robots) or trial < 0 or instance < 0:
        raise MalformedMessage(f"policy header {data[:3]} is out of range")
    table = {}
    for k in range(3, len(data), 2):
        state, action = data[k], data[k + 1]
        if not (0 <= state < game.num_joint_states) or not (0 <= action < NUM_ACTIONS):
            raise MalformedMessage(f"policy entry ({state}, {action}) is out of range")
        table[state] = action
    return trial, robot, table, instance

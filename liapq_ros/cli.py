"""
The ``liapq`` command: the in-process engine and the ROS graph from one set of parameter files.

    liapq optimum   [--params-file F ...] [--set NAME=VALUE ...] [--json]
    liapq train     [--params-file F ...] [--set NAME=VALUE ...] [--max-trials N] [--out DIR] [--json]
    liapq launch    [--params-file F ...] [--set NAME=VALUE ...] [--out DIR] [--domain-id N] [--json]
    liapq reproduce [--figure 2|3|all] [--seeds N] [--jobs N] [--out DIR] [--quick] [--sweep]
    liapq play      [--params-file F ...] [--set NAME=VALUE ...] --tables DIR [--episodes N] [--seed S]
                    [--out DIR] [--json]
    liapq trace     [--params-file F ...] [--set NAME=VALUE ...] --tables DIR [--state X0,Y0,X1,Y1,...] [--json]

A user mistake (bad parameter or file) prints one line naming it and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Sequence

from .console import (finite_values, format_deployment, format_summary, parameter_overrides as _overrides,
                      team_picture_title, write_team_picture)
from .core.errors import OutputWriteError, ParameterError

EXIT_USAGE = 2
EXIT_OUTPUT = 1      # a result file could not be written (the run itself was fine)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2, as argparse does, with the program name
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _add_parameter_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--params-file", action="append", default=[], metavar="FILE",
                        help="ROS 2 parameter YAML file (repeatable; later files win). "
                             "Default: the package's default scenario")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a parameter for every node, like a /** entry (repeatable)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _parameters_epilog() -> str:
    from .core.parameters import SCHEMA
    from .usage import parameter_lines

    return ("parameters (name, built-in default, meaning), set in a --params-file or with --set NAME=VALUE;\n"
            "without --params-file the package's default scenario (config/default_game.yaml, robot_<j>.yaml,\n"
            "coordinator.yaml) sets the game, seed and budget:\n"
            + "\n".join(parameter_lines(SCHEMA, show_roles=True))
            + "\n\nmore: README.md ('The liapq command', 'Parameters'); docs/running_on_ros.md")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="liapq", description="Labeled Initialized Adaptive Play Q-learning (Burkov & "
                                               "Chaib-draa, AAMAS 2007) on a grid stochastic game.",
                     epilog="'liapq COMMAND --help' lists the options and parameters of a command. "
                            "More: README.md ('The liapq command'), docs/running_on_ros.md.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    with_parameters = {"epilog": _parameters_epilog(), "formatter_class": argparse.RawDescriptionHelpFormatter}
    optimum = sub.add_parser("optimum", help="V*(s0) and expected steps of the team optimum", **with_parameters)
    _add_parameter_options(optimum)
    train = sub.add_parser("train", help="train in-process until the halt", **with_parameters)
    _add_parameter_options(train)
    train.add_argument("--max-trials", type=int, metavar="N", help="trial budget (overrides max_trials)")
    train.add_argument("--out", metavar="DIR", help="write trials.csv, summary.json and the learned tables")
    launch = sub.add_parser("launch", help="run the ROS graph (world, learners, coordinator) until the halt",
                            **with_parameters)
    _add_parameter_options(launch)
    launch.add_argument("--out", metavar="DIR", help="result directory (default: a new temporary one)")
    launch.add_argument("--domain-id", type=int, metavar="N",
                        help="run on ROS domain N, shared with whatever else runs there (default: "
                             "ROS_DOMAIN_ID if set, else a free domain of this run's own, printed)")
    reproduce = sub.add_parser("reproduce", help="reproduce the paper's Figures 2 and 3 with a report")
    reproduce.add_argument("--figure", choices=("2", "3", "all"), default="all")
    reproduce.add_argument("--seeds", type=int, default=10, metavar="N")
    reproduce.add_argument("--jobs", type=int, default=0, metavar="N", help="processes (0: one per core)")
    reproduce.add_argument("--out", metavar="DIR", default="docs")
    reproduce.add_argument("--quick", action="store_true", help="fewer seeds and smaller budgets")
    reproduce.add_argument("--sweep", action="store_true",
                           help="add the sensitivity sweep of the ambiguous readings (about 45 CPU-minutes more)")
    play = sub.add_parser("play", help="deploy a trained team (saved tables) for episodes from s0")
    _add_parameter_options(play)
    play.add_argument("--tables", required=True, metavar="DIR", help="directory with robot_<j>_tables.npz")
    play.add_argument("--episodes", type=int, metavar="N", help="episodes (default: deployment_episodes)")
    play.add_argument("--seed", type=int, metavar="S", help="deployment seed (default: the run's seed)")
    play.add_argument("--out", metavar="DIR", help="write play_summary.json and team.png")
    trace = sub.add_parser("trace", help="why a trained team does what it does: its most likely path from s0, "
                                         "and every learner's view of the states on it")
    _add_parameter_options(trace)
    trace.add_argument("--tables", required=True, metavar="DIR", help="directory with robot_<j>_tables.npz")
    trace.add_argument("--state", metavar="X0,Y0,X1,Y1,...", help="show this joint state instead of the path's")
    return parser


def _load_scenario(args, extra: Sequence[tuple[str, object]] = ()):
    from .core.scenario import scenario_from_files

    return scenario_from_files(args.params_file or None, [*_overrides(args), *extra])


def cmd_optimum(args) -> int:
    from .core.evaluation import solve_team_optimum

    scenario = _load_scenario(args)
    game = scenario.run.game
    try:
        optimum = solve_team_optimum(game)
    except ValueError as exc:
        raise ParameterError("width/height/starts", str(exc)) from None
    result = {"v_star_start": optimum.start_value, "expected_steps_star": optimum.expected_steps,
              "discount": game.discount, "success_probability": game.success_probability,
              "num_robots": game.num_robots, "joint_states": game.num_joint_states,
              "value_iterations": optimum.iterations}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"V*(s0) = {optimum.start_value:.5f}   expected steps = {optimum.expected_steps:.3f}   "
              f"({game.num_robots} robots, {game.width} x {game.height}, p = {game.success_probability}, "
              f"gamma = {game.discount})")
    return 0


class _Progress:
    """A one-line progress display on a terminal (stderr), refreshed a few times a second."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.last = 0.0
        self.start = time.monotonic()

    def __call__(self, referee, reports) -> None:
        now = time.monotonic()
        if not self.enabled or now - self.last < 0.25:
            return
        self.last = now
        from .console import progress_text, terminal_columns

        elapsed = now - self.start
        text = progress_text(referee.trials_recorded, referee.iterations, [r.solved_states for r in reports],
                             [r.start_state_solved for r in reports], referee.iterations / max(elapsed, 1e-9),
                             elapsed, terminal_columns(sys.stderr))
        sys.stderr.write("\r\x1b[K" + text)
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def cmd_train(args) -> int:
    from .core.engine import Engine
    from .core.results import check_out_option, learner_table_path, write_run_outputs
    from .core.tables import save_learner

    extra = [("max_trials", args.max_trials)] if args.max_trials is not None else []
    scenario = _load_scenario(args, extra)
    if args.out:
        check_out_option(args.out)      # before the run: a bad --out costs no training
    engine = Engine(scenario.run)
    progress = _Progress(enabled=sys.stderr.isatty() and not args.json)
    result = engine.run(progress=progress)
    progress.close()
    summary = result.summary
    if args.out:
        # The tables first, summary.json last: a run whose summary.json is there is complete.
        for learner in result.learners:
            save_learner(learner, learner_table_path(args.out, learner.robot))
        write_team_picture(args.out, scenario.run.game, result.learners,
                           team_picture_title(summary.to_json_dict(), play=False))
        write_run_outputs(args.out, summary, result.referee.records)
    if args.json:
        print(json.dumps(summary.to_json_dict()))
    else:
        print(format_summary(summary.to_json_dict()))
    return 130 if summary.halt_reason == "interrupted" else 0


def cmd_launch(args) -> int:
    from .bringup import launch_graph

    return launch_graph(args)


def cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    return reproduce(args)


def _load_team(args, scenario):
    """Load the learners saved in ``args.tables`` for the scenario's game (ParameterError if not)."""
    from pathlib import Path

    from .core.results import learner_table_path
    from .core.tables import load_learner

    game = scenario.run.game
    learners = []
    for robot in range(game.num_robots):
        path = learner_table_path(args.tables, robot)
        if not Path(path).is_file():
            raise ParameterError("--tables", f"{path} does not exist (train with --out {args.tables} first)")
        try:
            learners.append(load_learner(game, path))
        except ValueError as exc:
            raise ParameterError("--tables", str(exc)) from None
    return learners


def cmd_play(args) -> int:
    from .core.deployment import deploy_team, play_summary
    from .core.engine import optimum_if_feasible
    from .core.referee import TrialReferee
    from .core.results import PLAY_SUMMARY_JSON, write_json

    scenario = _load_scenario(args)
    run = scenario.run
    if args.episodes is not None and args.episodes < 1:
        raise ParameterError("--episodes", f"must be an integer >= 1, got {args.episodes}")
    episodes = args.episodes if args.episodes is not None else (run.deployment_episodes or 200)
    learners = _load_team(args, scenario)
    # Every node's own seed (as over ROS), or --seed for all of them.
    seed = run.world_seed if args.seed is None else args.seed
    learner_seeds = [c.seed for c in run.learners] if args.seed is None else [args.seed] * len(learners)
    deployment = deploy_team(run.game, learners, episodes, seed, run.max_trial_steps, learner_seeds)
    referee = TrialReferee(run.game, run.run_algorithm, run.budget)
    frozen = referee.evaluate([learner.policy_table() for learner in learners])
    optimum = optimum_if_feasible(run.game)
    result = play_summary(seed, deployment, frozen, optimum)
    if args.out:
        write_json(args.out, PLAY_SUMMARY_JSON, result)
        write_team_picture(args.out, run.game, learners, team_picture_title(result, play=True))
    if args.json:
        print(json.dumps(finite_values(result)))
    else:
        print(format_deployment(result))
    return 0


def cmd_trace(args) -> int:
    from .core.diagnostics import format_view, learner_view, most_likely_path

    scenario = _load_scenario(args)
    game = scenario.run.game
    learners = _load_team(args, scenario)
    path = most_likely_path(game, learners)
    if args.state:
        try:
            flat = [int(v) for v in args.state.split(",")]
            cells = [(flat[i], flat[i + 1]) for i in range(0, len(flat), 2)]
            if len(flat) != 2 * game.num_robots:
                raise ValueError
            states = [game.encode_state(cells)]
        except (ValueError, IndexError):
            raise ParameterError("--state", f"must be {game.num_robots} cells as X0,Y0,X1,Y1,..., "
                                            f"got {args.state!r}") from None
    else:
        states = list(path.loop_states) or [s for s in path.states if s != game.terminal_state]
    views = [[learner_view(learner, s) for learner in learners] for s in states]
    if args.json:
        print(json.dumps({"path": [[list(c) for c in game.decode_state(s)] for s in path.states],
                          "reached_terminal": path.reached_terminal, "loop_start": path.loop_start,
                          "states": views}))
        return 0
    from .core.game import ACTION_NAMES

    print("most likely path of the frozen greedy policy from s0:")
    for t, state in enumerate(path.states):
        cells = " ".join(f"({x},{y})" for x, y in game.decode_state(state))
        action = "".join(ACTION_NAMES[a] for a in path.actions[t]) if t < len(path.actions) else ""
        print(f"  {t:3d}  {cells}  {action}")
    print("  -> " + ("reaches the goals" if path.reached_terminal else
                     f"loops from step {path.loop_start}" if path.loops else "has not arrived"))
    for state, state_views in zip(states, views):
        cells = " ".join(f"({x},{y})" for x, y in game.decode_state(state))
        print(f"\njoint state {state} {cells}")
        for view in state_views:
            print(format_view(view))
    return 0


COMMANDS = {"optimum": cmd_optimum, "train": cmd_train, "launch": cmd_launch, "reproduce": cmd_reproduce,
            "play": cmd_play, "trace": cmd_trace}


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except ParameterError as exc:
        print(f"liapq {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OutputWriteError as exc:      # disk full, read-only: one line, the temporaries removed
        print(f"liapq {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_OUTPUT
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # the reader of our output went away (| head)
        sys.stderr.close()
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""
``liapq launch``: the whole ROS graph as separate processes, until the coordinator halts.

The stand-in for ``ros2 launch liapq_ros two_robots.launch.py`` where the launch system is
not installed: it starts the world, one learner per robot (namespace ``robot_<j>``) and
the coordinator, each with the same ``--params-file`` arguments and the ``--set``
overrides (in a last parameter file, so they win as they do in-process), shows their logs
prefixed by node, and returns the coordinator's exit code. Ctrl-C stops every process.

Isolation: unless the user asks to share a domain (``--domain-id N``, or ``ROS_DOMAIN_ID``
set in the environment), the graph runs on a ROS domain of its own: a free one, held
under a lock for the whole run (:mod:`liapq_ros.domains`) and printed, so that two runs
on one machine never meet and ``ROS_DOMAIN_ID=N ros2 topic echo ...`` watches this one.
Discovery stays on this machine (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) unless the
environment says otherwise.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

from .core.errors import ParameterError
from .core.scenario import default_parameter_files, scenario_from_files
from .domains import LAUNCH_DOMAINS, MAX_DOMAIN_ID, DomainReservation, NoFreeDomain, domain_in_use, reserve_domain
from .launcher import EXIT_SIGINT, EXIT_SIGTERM, run_graph


def choose_domain(domain_id: int | None, environment: dict) -> tuple[int, DomainReservation | None, str]:
    """
    Return the run's ROS domain, its reservation (None when shared) and a line that says which.

    ``--domain-id`` first, then a ``ROS_DOMAIN_ID`` of the environment: both share the
    domain with whatever else runs there (the user asked for it). Otherwise a free domain
    of :data:`LAUNCH_DOMAINS`, held by this process until it exits.
    """
    if domain_id is None and environment.get("ROS_DOMAIN_ID", "").strip():
        text = environment["ROS_DOMAIN_ID"].strip()
        if not text.isdigit() or int(text) > MAX_DOMAIN_ID:
            raise ParameterError("ROS_DOMAIN_ID", f"must be an integer in [0, {MAX_DOMAIN_ID}], got {text!r}")
        domain, source = int(text), "ROS_DOMAIN_ID from the environment"
    elif domain_id is not None:
        if not 0 <= domain_id <= MAX_DOMAIN_ID:
            raise ParameterError("--domain-id", f"must be an integer in [0, {MAX_DOMAIN_ID}], got {domain_id}")
        domain, source = domain_id, "--domain-id"
    else:
        try:
            reservation = reserve_domain(LAUNCH_DOMAINS)
        except NoFreeDomain as exc:
            raise ParameterError("ROS_DOMAIN_ID", f"not set, and {exc}; give one with --domain-id N") from None
        return (reservation.domain, reservation,
                f"ROS domain {reservation.domain}, this run's own (free, held until the run ends; "
                f"share one with --domain-id N); watch it with: ROS_DOMAIN_ID={reservation.domain} "
                "ros2 topic echo /coordinator/status")
    line = (f"ROS domain {domain} ({source}): shared, any other graph on domain {domain} can join this run "
            "and change its result")
    if domain_in_use(domain):
        line += f"; note: domain {domain} is in use on this machine right now"
    return domain, None, line


def node_command(executable: str, ros_args: list[str]) -> list[str]:
    """Return a node process: this interpreter running node ``executable`` (no PATH lookup needed)."""
    return [sys.executable, "-m", "liapq_ros.nodes", executable, "--ros-args", *ros_args]


def overrides_file(path: Path, overrides: list[tuple[str, object]], num_robots: int,
                   output_dir: str | None) -> Path:
    """
    Return a parameter file that gives ``--set`` values and ``output_dir`` (unless None) the last word.

    A ``-p`` argument is a ``/**`` entry, which rcl applies before a node's own section
    (say ``/coordinator`` in coordinator.yaml); a section per node name, passed after every
    other file, is merged into those sections and so wins, as ``--set`` does in-process.
    """
    import yaml

    values = dict(overrides)
    results = dict(values) if output_dir is None else dict(values, output_dir=output_dir)
    sections = {"/world": {"ros__parameters": dict(values)}}
    for j in range(num_robots):
        sections[f"/robot_{j}/learner"] = {"ros__parameters": dict(results)}
    sections["/coordinator"] = {"ros__parameters": dict(results)}

    class _NoAliases(yaml.SafeDumper):   # rcl refuses YAML anchors and aliases
        def ignore_aliases(self, data):
            return True

    path.write_text(yaml.dump(sections, Dumper=_NoAliases, sort_keys=False))
    return path


def graph_commands(files: list[str], num_robots: int) -> list[tuple[str, list[str]]]:
    """Return the node processes of the graph with their ROS arguments."""
    common = []
    for path in files:
        common += ["--params-file", str(path)]
    commands = [("world", node_command("world", common))]
    for j in range(num_robots):
        commands.append((f"robot_{j}/learner", node_command("learner", ["-r", f"__ns:=/robot_{j}", *common])))
    commands.append(("coordinator", node_command("coordinator", common)))
    return commands


def check_play_tables(scenario, out: str | None) -> None:
    """Mode play: every robot's tables must be there and fit the game (ParameterError, nothing started)."""
    from .core.errors import ParameterError
    from .core.results import learner_table_path
    from .core.tables import load_learner

    modes = {values["mode"] for values in (scenario.coordinator, *scenario.learners)}
    if len(modes) > 1:
        raise ParameterError("mode", f"the coordinator and every learner must run the same mode, got {sorted(modes)}")
    if modes != {"play"}:
        return
    for robot, values in enumerate(scenario.learners):
        directory = values["tables_dir"] or out
        if not directory:
            raise ParameterError("tables_dir", "mode play needs the trained tables: --set tables_dir=DIR (or --out "
                                               "DIR) with robot_<index>_tables.npz")
        path = learner_table_path(directory, robot)
        if not path.is_file():
            raise ParameterError("tables_dir", f"{path} does not exist (mode play loads the tables a training run "
                                               "saved there)")
        try:
            load_learner(scenario.run.game, path)
        except ValueError as exc:
            raise ParameterError("tables_dir", str(exc)) from None


def write_team_picture(scenario, tables_dir, output_dir, summary: dict, play: bool) -> None:
    """Draw ``team.png`` in ``output_dir`` from the tables the run used or learned (if all are there)."""
    from .console import team_picture_title, write_team_picture as draw  # noqa: PLC0415
    from .core.results import learner_table_path
    from .core.tables import load_learner

    game = scenario.run.game
    paths = [learner_table_path(tables_dir, j) for j in range(game.num_robots)]
    if all(path.is_file() for path in paths):
        learners = [load_learner(game, path) for path in paths]
        draw(output_dir, game, learners, team_picture_title(summary, play))


def launch_graph(args) -> int:
    """Run the graph for the CLI; validates every parameter before starting a process."""
    from .console import format_deployment, format_summary, parameter_overrides
    from .core.results import PLAY_SUMMARY_JSON, SUMMARY_JSON

    overrides = parameter_overrides(args)
    files = [str(Path(f).resolve()) for f in args.params_file] or [str(p) for p in default_parameter_files()]
    scenario = scenario_from_files(files, overrides)   # ParameterError -> exit 2, nothing started
    check_play_tables(scenario, args.out)
    if args.out:
        from .core.results import check_out_option

        check_out_option(args.out)      # a file, or not writable: exit 2 before any node starts
    env = dict(os.environ)
    domain, reservation, domain_line = choose_domain(getattr(args, "domain_id", None), env)
    output_dir = args.out or tempfile.mkdtemp(prefix="liapq-launch-")
    env["ROS_DOMAIN_ID"] = str(domain)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    num_robots = scenario.run.game.num_robots
    print(f"liapq launch: {domain_line}", file=sys.stderr, flush=True)
    exits: dict[str, int] = {}
    progress = None
    try:
        if sys.stderr.isatty() and not args.json:       # a progress line on a terminal only
            from .launch_progress import LaunchProgress

            progress = LaunchProgress(domain, sys.stderr)
        with tempfile.TemporaryDirectory(prefix="liapq-launch-params-") as scratch:
            last = overrides_file(Path(scratch) / "overrides.yaml", overrides, num_robots,
                                  str(Path(output_dir).resolve()))
            commands = graph_commands([*files, str(last)], num_robots)
            log = sys.stderr if args.json else sys.stdout
            code = run_graph(commands, env, wait_for="coordinator", stdout=log, stderr=sys.stderr, exits=exits)
    finally:
        if progress is not None:
            progress.close()
        if reservation is not None:
            reservation.release()
    play = scenario.coordinator["mode"] == "play"
    summary_path = Path(output_dir) / (PLAY_SUMMARY_JSON if play else SUMMARY_JSON)
    if code == 0 and summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        tables_dir = (scenario.learners[0]["tables_dir"] or output_dir) if play else output_dir
        write_team_picture(scenario, tables_dir, output_dir, summary, play)
        if args.json:
            print(json.dumps(summary))
        else:
            print(format_deployment(summary) if play else format_summary(summary))
            print(f"results in {output_dir}")
    elif code == 0:
        print(f"liapq launch: error: the coordinator exited without writing {summary_path}", file=sys.stderr)
        code = 1
    elif code not in (EXIT_SIGINT, EXIT_SIGTERM):
        print(f"liapq launch: error: {run_end(exits, output_dir)}", file=sys.stderr)
    return code


#: What a node's exit status says (liapq_ros.nodes.runtime, and 128 + N: killed by signal N).
EXIT_MEANINGS = {1: "a result could not be written, or ROS could not start", 2: "a configuration it refused",
                 3: "a peer was missing too long (coordinator_timeout; the coordinator's peer_timeout)"}


def run_end(exits: dict[str, int], output_dir) -> str:
    """Return one line that says which node ended the run before its halt, and why."""
    import signal

    failed = [(name, code) for name, code in exits.items() if code]
    if not failed:
        return "the graph stopped before the halt; no results"
    parts = []
    for name, code in failed:
        if code > 128:
            try:
                why = f"killed by {signal.Signals(code - 128).name}"
            except ValueError:
                why = f"killed by signal {code - 128}"
        else:
            why = EXIT_MEANINGS.get(code, "an error")
        parts.append(f"{name} exited with status {code} ({why})")
    text = "; ".join(parts) + " before the halt: no summary.json"
    if "coordinator" in dict(failed):
        text += f"; the learners' last tables are in {output_dir} (go on from them with --set resume=true)"
    return text

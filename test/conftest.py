"""
Fixtures and markers of the test suite.

Two kinds of tests:

* the core's (game, learners, labeling, evaluation, parameters, protocol, fingerprints):
  plain Python, seconds for all of them: ``python -m pytest -m "not ros" test``;
* tests marked ``ros``: they start processes (ROS node graphs, ``liapq``, colcon,
  process supervisors) or an rclpy context, minutes for all of them.

A test that is not marked ``ros`` and starts a process fails (``subprocess.Popen`` is
refused there), and so does one that asks for a fixture below that starts ROS: the
marker can be trusted to split the suite.

The stateful helpers come as fixtures, which also clean up (a graph is stopped, a monitor
closed, a probe node shut down); constants and readers are in ``rosgraph_util``.
"""

from __future__ import annotations

import subprocess

import pytest

import rosgraph_util


def pytest_configure(config):
    config.addinivalue_line("markers", "ros: starts processes (ROS nodes, liapq, colcon, workers) or an rclpy "
                                       "context; deselect with -m 'not ros'")
    config.addinivalue_line("markers", "multihost: runs nodes in network namespaces of their own (root, iproute2, "
                                       "iptables); deselect with -m 'not multihost'")
    for name in ("linter", "flake8", "pep257"):     # ament_lint's own markers
        config.addinivalue_line("markers", f"{name}: an ament linter")
    _build_the_matplotlib_font_cache()


#: Test files in the order the README's command starts them (``-n 2 --dist loadfile
#: --no-loadscope-reorder``: two worker processes, each taking a whole file at a time): the
#: longest first, by wall time (``--durations``, 2026-12-23: test_multihost.py 8 min, mostly
#: waiting on cut-off hosts; the others 0.5-2.5 min), so no long file starts last and keeps
#: one worker busy alone at the end. The other files follow in their collection order.
LONGEST_FIRST = ("test_multihost.py", "test_reliability_crash.py", "test_ros_graph.py", "test_three_robots.py",
                 "test_reproduce.py", "test_launch_progress.py", "test_foreign_nodes.py", "test_colcon_layout.py",
                 "test_coordinator_loss.py", "test_parameters_ros.py", "test_deployment_ros.py")


def pytest_collection_modifyitems(config, items):
    """Put the longest test files first (:data:`LONGEST_FIRST`); a file's own tests keep their order."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def _build_the_matplotlib_font_cache() -> None:
    """
    Let matplotlib find its fonts now, before any test runs.

    On a machine where matplotlib has no font cache yet (a fresh CI machine), its first
    import runs ``fc-list`` in a subprocess; inside a test not marked ``ros`` that is
    refused (below), the picture of ``liapq train`` fails and the cache is never written.
    """
    try:
        import matplotlib.font_manager  # noqa: F401 - imported for its side effect
    except ImportError:         # a core-only environment without matplotlib
        pass


def pytest_terminal_summary(terminalreporter):
    """Say why the multi-host tests did not run (not root, iproute2 or iptables missing)."""
    reasons = set()
    for report in terminalreporter.stats.get("skipped", []):
        if "multihost" in getattr(report, "keywords", {}) and isinstance(report.longrepr, tuple):
            reasons.add(report.longrepr[2].removeprefix("Skipped: "))
    for reason in sorted(reasons):
        terminalreporter.write_line(f"NOTE: {reason}")


def _require_ros_marker(request) -> None:
    if request.node.get_closest_marker("ros") is None:
        pytest.fail(f"{request.node.nodeid} starts ROS or processes but is not marked 'ros' "
                    "(add pytestmark = pytest.mark.ros)", pytrace=False)


@pytest.fixture(autouse=True)
def _no_process_without_the_ros_marker(request, monkeypatch):
    """Refuse ``subprocess.Popen`` in tests that are not marked ``ros``."""
    if request.node.get_closest_marker("ros") is not None:
        return
    real_init = subprocess.Popen.__init__

    def refuse(self, *args, **kwargs):
        pytest.fail(f"{request.node.nodeid} starts a process but is not marked 'ros'", pytrace=False)
        real_init(self, *args, **kwargs)     # not reached

    monkeypatch.setattr(subprocess.Popen, "__init__", refuse)


@pytest.fixture
def cli(capsys):
    """Run ``liapq`` in-process: the function returned gives (exit status, stdout, stderr) of an argv."""
    from liapq_ros.cli import main

    def run(argv):
        try:
            status = main(argv)
        except SystemExit as exc:           # argparse's own errors
            status = exc.code
        out, err = capsys.readouterr()
        return status, out, err

    return run


@pytest.fixture
def ros_env(request) -> dict:
    """Return the environment of this test run's own ROS domain (localhost discovery)."""
    _require_ros_marker(request)
    rosgraph_util.require_rclpy()
    return rosgraph_util.ros_env()


@pytest.fixture
def graph_env(ros_env, monkeypatch) -> dict:
    """:func:`ros_env`, also set in the test process (for a monitor or probe node)."""
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    return ros_env


@pytest.fixture
def isolated_env(request):
    """Make environments on ROS domains of their own (a call with ``**extra`` returns one)."""
    _require_ros_marker(request)
    rosgraph_util.require_rclpy()
    return rosgraph_util.isolated_env


@pytest.fixture
def isolated(isolated_env, monkeypatch) -> dict:
    """Return a ROS domain of its own for one test, also set in the test process."""
    env = isolated_env()
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    return env


@pytest.fixture
def liapq(request):
    """Run the ``liapq`` command (arguments ``*args, timeout=300, env=None``)."""
    _require_ros_marker(request)
    return rosgraph_util.liapq


@pytest.fixture
def run_node(request):
    """Run one node process to its exit (arguments ``module, *ros_args, env=None, timeout=30``)."""
    _require_ros_marker(request)
    rosgraph_util.require_rclpy()
    return rosgraph_util.node


@pytest.fixture
def run_timed(request):
    """Run a command to its exit; give its result and the seconds it took."""
    _require_ros_marker(request)
    return rosgraph_util.run_timed


@pytest.fixture
def make_graph(request, tmp_path):
    """Make a :class:`rosgraph_util.Graph` of node processes (stopped after the test)."""
    _require_ros_marker(request)
    rosgraph_util.require_rclpy()
    graphs = []

    def make(sets=(), env=None, num_robots=2, path=None):
        graph = rosgraph_util.Graph(path or tmp_path, sets, env=env, num_robots=num_robots)
        graphs.append(graph)
        return graph

    yield make
    for graph in graphs:
        graph.stop()


@pytest.fixture
def make_monitor(request):
    """Make a :class:`rosgraph_util.Monitor` node in this process (closed after the test)."""
    _require_ros_marker(request)
    monitors = []

    def make(num_robots=2):
        monitor = rosgraph_util.Monitor(num_robots)
        monitors.append(monitor)
        return monitor

    yield make
    for monitor in monitors:
        monitor.close()


@pytest.fixture
def probe(request):
    """Open a probe node (and its executor) on ``env``'s domain, as a context manager."""
    _require_ros_marker(request)
    rosgraph_util.require_rclpy()
    return rosgraph_util.probe_node


@pytest.fixture
def network_factory(request):
    """
    Make :class:`liapq_ros.multihost.VirtualNetwork` s (``make(hosts, multicast=True)``), removed after the test.

    Skips (saying why) where the process is not root or iproute2/iptables are missing;
    first removes what killed earlier runs left.
    """
    import multihost

    _require_ros_marker(request)
    multihost.skip_unless_multihost_possible()
    from liapq_ros.multihost import VirtualNetwork, cleanup_leftovers

    removed = cleanup_leftovers()
    if removed:
        print(f"removed leftovers of earlier runs: {', '.join(removed)}")
    made = []

    def make(hosts=multihost.GRAPH_HOSTS, multicast: bool = True) -> VirtualNetwork:
        network = VirtualNetwork(hosts, multicast=multicast)
        made.append(network)
        return network.create()

    try:
        yield make
    finally:
        for network in made:
            network.destroy()

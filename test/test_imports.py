"""
The package's import graph: no circles, a core without ROS, nodes without side effects.

Every import counts, also those inside functions: a circle of lazy imports is still a
circle a reader has to untangle.
"""

from __future__ import annotations

import ast
import signal
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "liapq_ros"
#: What the core must not import (ament_index_python, a plain-Python index lookup, it may
#: try for the installed config directory).
ROS_MODULES = ("rclpy", "rcl_interfaces", "std_msgs", "diagnostic_msgs", "visualization_msgs", "geometry_msgs",
               "builtin_interfaces", "launch", "launch_ros")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Return every module ``path`` imports (absolute names), wherever the import stands."""
    module = _module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            found.add(target)
            found.update(f"{target}.{alias.name}" for alias in node.names)   # from pkg import module
    return found


def import_graph() -> dict[str, set[str]]:
    """Return module -> the package's modules it imports."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        graph[name] = {m for m in _imports(path) if m in modules and m != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Return the strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles_in_the_package():
    graph = import_graph()
    assert "liapq_ros.cli" in graph and "liapq_ros.nodes.runtime" in graph
    assert cycles(graph) == []


def test_the_core_imports_nothing_of_ros_and_nothing_above_it():
    for path in (PACKAGE / "core").rglob("*.py"):
        for name in _imports(path):
            assert name.split(".")[0] not in ROS_MODULES, (path.name, name)
            if name.startswith("liapq_ros."):
                assert name.startswith("liapq_ros.core"), (path.name, name)


def test_the_protocol_imports_nothing_of_ros_and_only_the_core():
    for path in (PACKAGE / "lockstep").rglob("*.py"):
        for name in _imports(path):
            assert name.split(".")[0] not in ROS_MODULES, (path.name, name)
            if name.startswith("liapq_ros."):
                assert name.startswith(("liapq_ros.core", "liapq_ros.lockstep")), (path.name, name)


def test_importing_the_nodes_installs_no_signal_handler(monkeypatch):
    import importlib

    monkeypatch.setattr(sys, "argv", ["world", "--ros-args"])
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for name in ("liapq_ros.nodes", "liapq_ros.nodes.signals", "liapq_ros.nodes.world_node",
                 "liapq_ros.nodes.learner_node", "liapq_ros.nodes.coordinator_node"):
        importlib.import_module(name)
    assert {sig: signal.getsignal(sig) for sig in before} == before

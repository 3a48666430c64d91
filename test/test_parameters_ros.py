"""
The nodes' parameters over a running graph, as ``ros2 param`` sees them.

Every node answers ``ros2 param dump``'s requests (list, then get all) with every
parameter of the schema and its value, empty arrays included; a set of any parameter is
refused with a reason (read-only) or takes effect (the live-tunable ones).
"""

from __future__ import annotations

import json
import time

import pytest

from rosgraph_util import TINY_GAME, read_summary, trials_done

from liapq_ros.core.parameters import COORDINATOR, LEARNER, WORLD, specs_for

pytestmark = pytest.mark.ros

NODES = {"/world": WORLD, "/robot_0/learner": LEARNER, "/robot_1/learner": LEARNER, "/coordinator": COORDINATOR}


class ParameterClient:
    """What ``ros2 param`` does, with rclpy service clients of one probe node."""

    def __init__(self, node, executor):
        self.node, self.executor = node, executor

    def call(self, fqn: str, kind: str, request):
        from rcl_interfaces import srv

        service = {"list": srv.ListParameters, "get": srv.GetParameters, "set": srv.SetParameters,
                   "describe": srv.DescribeParameters}[kind]
        client = self.node.create_client(service, f"{fqn}/{kind}_parameters")
        try:
            assert client.wait_for_service(timeout_sec=20), f"{fqn}/{kind}_parameters did not appear"
            future = client.call_async(request)
            self.executor.spin_until_future_complete(future, timeout_sec=20)
            assert future.done(), f"{fqn}/{kind}_parameters did not answer"
            return future.result()
        finally:
            self.node.destroy_client(client)

    def dump(self, fqn: str) -> dict:
        """List, then get all (``ros2 param dump``): name -> Python value."""
        from rcl_interfaces import srv
        from rclpy.parameter import parameter_value_to_python

        names = list(self.call(fqn, "list", srv.ListParameters.Request()).result.names)
        values = self.call(fqn, "get", srv.GetParameters.Request(names=names)).values
        assert len(values) == len(names), f"{fqn} answered {len(values)} values for {len(names)} names"
        return {name: parameter_value_to_python(value) for name, value in zip(names, values)}

    def set(self, fqn: str, name: str, value):
        """Return the SetParametersResult of setting ``name`` to ``value``."""
        from rcl_interfaces import srv
        from rclpy.parameter import Parameter

        request = srv.SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self.call(fqn, "set", request).results[0]


def _other_value(spec):
    """Return a value of the right type that differs from the default."""
    if spec.type == "int_array":
        return [1, 1, 2, 2]
    if spec.choices:
        return next(c for c in spec.choices if c != spec.default)
    return {"int": lambda d: d + 1, "double": lambda d: d / 2 + 0.01, "string": lambda d: d + "x",
            "bool": lambda d: not d}[spec.type](spec.default)


def test_every_parameter_dumps_and_a_set_is_refused_or_takes_effect(isolated, make_graph, make_monitor, probe):
    graph = make_graph([*TINY_GAME, "algorithm=iapq", "checkpoint_interval=0", "deployment_episodes=10"], env=isolated)
    monitor = make_monitor()
    time.sleep(1.0)
    graph.start_all()
    monitor.wait_for(lambda: trials_done(monitor) >= 20, 60, "20 trials")
    with probe(isolated, "param_client") as (node, executor):
        client = ParameterClient(node, executor)
        for fqn, role in NODES.items():
            dumped = client.dump(fqn)
            for spec in specs_for(role):
                assert spec.name in dumped, (fqn, spec.name, sorted(dumped))
            assert dumped["obstacles"] == [] and dumped["starts"] == [0, 0, 2, 0], dumped
            assert dumped["width"] == 3 and isinstance(dumped["success_probability"], float), dumped
            # Every parameter that cannot change while running is refused, with a reason.
            for spec in specs_for(role):
                if spec.read_only:
                    result = client.set(fqn, spec.name, _other_value(spec))
                    assert not result.successful and "read-only" in result.reason, (fqn, spec.name, result)
            assert client.dump(fqn) == dumped, fqn
        print("live:", {fqn: [s.name for s in specs_for(role) if not s.read_only] for fqn, role in NODES.items()})
        # Live-tunable: checked against the schema, then applied at once.
        result = client.set("/robot_0/learner", "checkpoint_interval", -1)
        assert not result.successful and "checkpoint_interval" in result.reason, result
        before = int(monitor.latest("/robot_0/progress").get("checkpoints", 0))
        assert client.set("/robot_0/learner", "checkpoint_interval", 3).successful
        monitor.wait_for(lambda: int(monitor.latest("/robot_0/progress").get("checkpoints", 0)) >= before + 3, 30,
                         "robot 0's learner to save a checkpoint every 3 trials")
        assert int(monitor.latest("/robot_1/progress").get("checkpoints", 0)) == 0
        result = client.set("/coordinator", "max_trials", -1)
        assert not result.successful and "max_trials" in result.reason, result
        budget = trials_done(monitor) + 2000     # the 1 Hz status lags the run by a few hundred trials
        assert client.set("/coordinator", "max_trials", budget).successful
    assert graph.wait("coordinator", timeout=60) == 0, graph.all_logs()
    summary = read_summary(graph.out)
    assert summary["halt_reason"] == "max_trials" and summary["trials"] == budget, json.dumps(summary)

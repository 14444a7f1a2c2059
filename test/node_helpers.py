"""
The tests' node helpers: one set, over :mod:`wta_pruner.tooling.processes`.

:class:`RosHarness` (the ``ros`` fixture): a test-side node spun in a thread, with
waits; :class:`CapturedNode` (the ``captured`` fixture): a real pruner node whose
output is kept, spun by nobody; :func:`replay` a log into the graph with the installed
command; :func:`assert_planner_ready` what every output must be. Node processes start
and stop with ``start_node`` / ``stop_node`` of :mod:`wta_pruner.tooling.processes`.
"""

import subprocess

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.ros.conversions import float32_values
from wta_pruner.ros.node import WtaPrunerNode
from wta_pruner_msgs.msg import ForecastArray


class RosHarness:
    """A test-side node spun in a background thread, with helpers to wait on it."""

    def __init__(self, context, name='wta_pruner_test'):
        import threading

        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        self.node = Node(name, context=context)
        self.subscriptions = []
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def add_node(self, node):
        """Spin another node of the test in the same executor."""
        self.executor.add_node(node)
        return node

    def collect(self, msg_type, topic, depth=100):
        """Subscribe reliably to ``topic``; returns the list that fills up."""
        from wta_pruner.ros.interfaces import forecast_qos
        received = []
        self.subscriptions.append(self.node.create_subscription(
            msg_type, topic, received.append, forecast_qos(depth)))
        return received

    def pruner_input_publisher(self, depth=1, what='the pruner'):
        """Publish on the pruner's input topic, once the pruner subscribes to it."""
        from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC, forecast_qos
        from wta_pruner_msgs.msg import ForecastArray
        publisher = self.node.create_publisher(ForecastArray, DEFAULT_INPUT_TOPIC,
                                               forecast_qos(depth))
        self.wait_for(lambda: publisher.get_subscription_count() > 0, what=what)
        return publisher

    def set_parameters(self, values, node_name='wta_pruner'):
        """Set parameters of a node over its parameter service; return the results."""
        from rclpy.parameter import Parameter
        from rclpy.parameter_client import AsyncParameterClient
        client = AsyncParameterClient(self.node, node_name)
        assert client.wait_for_services(timeout_sec=20.0)
        future = client.set_parameters([Parameter(n, value=v) for n, v in values.items()])
        self.wait_for(future.done, what='set_parameters answer')
        return future.result().results

    @staticmethod
    def diagnostic_values(arrays):
        """Merge the key-value pairs of received DiagnosticArrays, later ones winning."""
        return {kv.key: kv.value for array in arrays for status in array.status
                for kv in status.values}

    def wait_for_publishers(self, timeout_s=20.0):
        """Wait until every collecting subscription has matched a publisher."""
        self.wait_for(lambda: all(s.get_publisher_count() > 0 for s in self.subscriptions),
                      timeout_s, 'publishers for ' + ', '.join(
                          s.topic_name for s in self.subscriptions))

    @staticmethod
    def wait_for(predicate, timeout_s=20.0, what='condition'):
        """Poll ``predicate`` until true; fail the test on timeout."""
        import time
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.02)
        pytest.fail(f'timed out after {timeout_s:g} s waiting for {what}')

    def close(self):
        """Stop spinning and destroy the nodes."""
        self.executor.shutdown()
        for node in list(self.executor.get_nodes()):
            node.destroy_node()


class CapturedNode:
    """A real WtaPrunerNode whose forecast output is kept as bytes, spun by nobody."""

    def __init__(self, context, **parameters):
        self.node = WtaPrunerNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in parameters.items()])
        self.published = []
        publish = self.node._output.publish

        def keep(message):
            self.published.append(message)
            publish(message)
        self.node._output.publish = keep

    def prune(self, msg) -> ForecastArray:
        before = len(self.published)
        self.node.process_serialized(serialize_message(msg))
        assert len(self.published) == before + 1, 'no output for the message'
        output = self.published[-1]
        return output if isinstance(output, ForecastArray) else deserialize_message(
            output, ForecastArray)

    def diagnostics(self) -> dict:
        return {kv.key: kv.value for kv in self.node._stats.report_values()}


def assert_planner_ready(output):
    """Every agent: finite, sorted, summing to 1."""
    for agent in output.agents:
        for name in ('offsets', 'covariances', 'probabilities'):
            assert np.isfinite(float32_values(getattr(agent, name))).all(), name
        p = float32_values(agent.probabilities)
        assert np.all(np.diff(p) <= 0) and p.sum() == pytest.approx(1.0, abs=1e-5)


def replay(installed_executable, log, *options):
    """Replay ``log`` into the running graph with ``wta_pruner replay``; return its output."""
    run = subprocess.run([installed_executable('wta_pruner'), 'replay', log, '--rate', '2',
                          '--wait-for-subscribers', '20', *options],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    return run.stdout


def publish_and_receive(ros, publisher, outputs, msg):
    before = len(outputs)
    publisher.publish(msg)
    ros.wait_for(lambda: len(outputs) > before, what='an output')
    return outputs[-1]

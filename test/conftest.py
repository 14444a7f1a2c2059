"""Shared fixtures: every ROS test gets its own DDS domain, with discovery on localhost."""

import itertools
import os
import pathlib
import sys

import pytest

# All DDS traffic stays on this machine, in this process and in every child process.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSTALL = ROOT / 'install'
SHARED_DATA = ROOT.parent / 'shared' / 'data'
_domains = itertools.count()


def _next_domain() -> int:
    # Spread over 1..100 by process id so that concurrent suites rarely meet either.
    return 1 + (os.getpid() * 7 + next(_domains)) % 100


@pytest.fixture
def ros_domain(monkeypatch):
    """Give the test a ROS_DOMAIN_ID of its own, exported to child processes too."""
    domain = _next_domain()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    return domain


@pytest.fixture
def ros_context(ros_domain):
    """Give the test an initialised private rclpy context on its domain."""
    import rclpy
    from rclpy.context import Context
    context = Context()
    rclpy.init(context=context, domain_id=ros_domain)
    yield context
    context.try_shutdown()


@pytest.fixture
def installed_executable():
    """Find an executable installed into lib/wta_pruner by colcon."""
    def find(name: str) -> str:
        path = INSTALL / 'wta_pruner' / 'lib' / 'wta_pruner' / name
        if not path.exists():
            pytest.fail(f'{path} missing: build with tools/dev.sh setup')
        return str(path)
    return find


@pytest.fixture
def python_executable():
    """Return the interpreter running the tests (the project venv)."""
    return sys.executable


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


@pytest.fixture
def ros(ros_context):
    """Give the test a :class:`RosHarness` on its private context and domain."""
    harness = RosHarness(ros_context)
    yield harness
    harness.close()

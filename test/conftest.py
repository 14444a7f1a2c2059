"""Shared fixtures: every ROS test gets its own DDS domain, with discovery on localhost."""

import itertools
import os
import pathlib
import sys

from node_helpers import CapturedNode, RosHarness
import pytest

# All DDS traffic stays on this machine, in this process and in every child process.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

ROOT = pathlib.Path(__file__).resolve().parents[1]
INSTALL = ROOT / 'install'
SHARED_DATA = ROOT.parent / 'shared' / 'data'
_domains = itertools.count()
# A test that takes one of these runs a node over DDS or an installed command.
ROS_FIXTURES = frozenset({'ros_domain', 'ros_context', 'ros', 'installed_executable'})
# The modules that take longest (seconds of --durations, summed), run first: tools/dev.sh
# deals whole modules to the workers in collection order (--dist loadfile
# --no-loadscope-reorder), and one begun last would keep its worker busy while the
# others are idle. Only the order: a stale figure costs time, never a result.
LONGEST_MODULES = ('test_fleet.py', 'test_lean_runtime.py', 'test_portable.py',
                   'test_reproducible.py', 'test_forecast_pipeline.py',
                   'test_install_and_cli.py', 'test_budget.py', 'test_em_guard.py',
                   'test_toy.py', 'test_robustness.py', 'test_em.py', 'test_node.py')


def pytest_collection_modifyitems(items):
    """Mark every test ros, slow or fast (slow ones are marked in their modules); order."""
    def rank(item):
        name = item.path.name
        return LONGEST_MODULES.index(name) if name in LONGEST_MODULES else len(
            LONGEST_MODULES)
    items.sort(key=rank)  # stable: the rest, and each module's tests, in their order
    for item in items:
        if item.get_closest_marker('slow') or item.get_closest_marker('linter'):
            continue
        if ROS_FIXTURES & set(item.fixturenames):
            item.add_marker(pytest.mark.ros)
        else:
            item.add_marker(pytest.mark.fast)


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


@pytest.fixture
def captured(ros_context):
    """Make real pruner nodes whose output is kept (:class:`CapturedNode`); destroyed after."""
    nodes = []

    def make(**parameters):
        nodes.append(CapturedNode(ros_context, **parameters))
        return nodes[-1]
    yield make
    for node in nodes:
        node.node.destroy_node()


@pytest.fixture
def ros(ros_context):
    """Give the test a :class:`RosHarness` on its private context and domain."""
    harness = RosHarness(ros_context)
    yield harness
    harness.close()

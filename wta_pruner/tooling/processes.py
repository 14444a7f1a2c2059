"""
The installed node as its own process, as ``ros2 run`` starts it: demo, bench and tests.

Each run gets DDS on loopback and a ROS domain of its own.
"""

import os
import random
import subprocess
import threading
import time
from typing import Optional

from ament_index_python.packages import get_package_prefix
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient


def local_cores() -> int:
    """Return the cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def resident_mb(pid: int) -> dict:
    """Return a process's resident and peak resident memory, MB (None where unknown)."""
    values = {}
    try:
        with open(f'/proc/{pid}/status', encoding='ascii') as stream:
            for line in stream:
                key, _, rest = line.partition(':')
                if key in ('VmRSS', 'VmHWM'):
                    values[key] = int(rest.split()[0]) / 1024.0
    except OSError:
        pass
    return {'rss_mb': values.get('VmRSS'), 'peak_rss_mb': values.get('VmHWM')}


def node_executable() -> str:
    """Where ``ros2 run wta_pruner wta_pruner_node`` finds the node."""
    return os.path.join(get_package_prefix('wta_pruner'), 'lib', 'wta_pruner',
                        'wta_pruner_node')


def isolated_ros_environment() -> dict:
    """Put DDS on loopback and on a domain of its own unless given; return the env."""
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randint(1, 100)))
    return dict(os.environ)


def start_node(parameters: dict, env: Optional[dict] = None,
               executable: Optional[str] = None) -> subprocess.Popen:
    """
    Start a node process with ``--ros-args -p name:=value`` for each parameter.

    ``executable``: the installed wta_pruner_node by default; ``env``: this process's.
    Its output (stdout and stderr) is read by :func:`stop_node`.
    """
    command = [executable or node_executable(), '--ros-args']
    for name, value in parameters.items():
        command += ['-p', f'{name}:={value}']
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def spin_in_background(node: Node) -> SingleThreadedExecutor:
    """Spin ``node`` in a daemon thread; shut the returned executor down to stop."""
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    return executor


def stop_node(process: subprocess.Popen, timeout_s: float = 10.0) -> str:
    """Stop a node process with SIGTERM (killed if not ended in time); return its output."""
    process.terminate()
    try:
        output, _ = process.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
    return output or ''


def set_parameters(client: AsyncParameterClient, values: dict, timeout_s: float = 10.0):
    """Set parameters on the remote node; raise RuntimeError when refused."""
    future = client.set_parameters([Parameter(name, value=value)
                                    for name, value in values.items()])
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        time.sleep(0.01)
    if not future.done():
        raise RuntimeError(f'no answer from the node setting {values}')
    for result in future.result().results:
        if not result.successful:
            raise RuntimeError(f'node refused {values}: {result.reason}')

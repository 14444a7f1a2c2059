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


def _stat_ticks(path: str) -> int:
    """Return utime + stime (clock ticks) from a /proc stat file."""
    with open(path, encoding='ascii') as stream:
        fields = stream.read().rpartition(')')[2].split()
    return int(fields[11]) + int(fields[12])  # utime, stime: fields 14 and 15


def cpu_sample(pid: int) -> Optional[dict]:
    """
    Sample a process's CPU ticks and, per thread, its ticks and context switches.

    From /proc/<pid>/stat and /proc/<pid>/task/*/{stat,status}: {'ticks': int,
    'threads': {tid: (name, ticks, voluntary, involuntary)}, 'at': monotonic seconds};
    None when the process is gone (or there is no /proc).
    """
    try:
        threads = {}
        for tid in os.listdir(f'/proc/{pid}/task'):
            folder = f'/proc/{pid}/task/{tid}'
            try:
                status = {}
                with open(f'{folder}/status', encoding='ascii') as stream:
                    for line in stream:
                        key, _, rest = line.partition(':')
                        status[key] = rest.strip()
                threads[int(tid)] = (status.get('Name', '?'), _stat_ticks(f'{folder}/stat'),
                                     int(status.get('voluntary_ctxt_switches', 0)),
                                     int(status.get('nonvoluntary_ctxt_switches', 0)))
            except OSError:  # a thread that ended meanwhile
                continue
        return {'ticks': _stat_ticks(f'/proc/{pid}/stat'), 'threads': threads,
                'at': time.monotonic()}
    except OSError:
        return None


def cpu_use(before: Optional[dict], after: Optional[dict],
            messages: Optional[int] = None) -> dict:
    """
    Return what a process spent between two :func:`cpu_sample`: cores, ms per message.

    ``busiest_thread``: the thread of most CPU, with its voluntary context switches
    (how often it went to sleep by itself); a thread that spins shows many ticks and
    few. ``threads_busy_without_sleeping``: threads that ran over 10 % of a core and
    slept (voluntarily) fewer times than the ``messages``, or than once a second.
    """
    if before is None or after is None:
        return {}
    tick = os.sysconf('SC_CLK_TCK')
    seconds = max(after['at'] - before['at'], 1e-9)
    cpu_s = (after['ticks'] - before['ticks']) / tick
    threads = []
    for tid, (name, ticks, voluntary, involuntary) in after['threads'].items():
        old = before['threads'].get(tid, (name, 0, 0, 0))
        threads.append({'tid': tid, 'name': name, 'cpu_s': (ticks - old[1]) / tick,
                        'voluntary_switches': voluntary - old[2],
                        'involuntary_switches': involuntary - old[3]})
    busiest = max(threads, key=lambda t: t['cpu_s'], default=None)
    wakeups = max(messages or 0, int(seconds))
    spinning = [t for t in threads if t['cpu_s'] > 0.1 * seconds
                and t['voluntary_switches'] < wakeups]
    return {'seconds': seconds, 'cpu_s': cpu_s, 'cores': cpu_s / seconds,
            'cpu_ms_per_message': 1e3 * cpu_s / messages if messages else None,
            'threads': len(threads), 'busiest_thread': busiest,
            'top_threads': sorted(threads, key=lambda t: -t['cpu_s'])[:4],
            'threads_busy_without_sleeping': len(spinning)}


def limit_blas_threads(threads: int = 1) -> Optional[int]:
    """
    Set numpy's bundled OpenBLAS to ``threads`` in this process, numpy already loaded.

    What the node programs do through the environment before numpy loads
    (:mod:`wta_pruner.ros.entry`), for a process that measures the node in itself (the
    bench): a user's OPENBLAS_NUM_THREADS, GOTO_NUM_THREADS or OMP_NUM_THREADS stays.
    Return the thread count before, or None where there is no such library or a limit
    was given.
    """
    import ctypes
    import glob
    import numpy
    from wta_pruner.ros.entry import THREAD_LIMITS
    _, _, deciding = THREAD_LIMITS[0]
    if any(os.environ.get(name) for name in deciding):
        return None
    folder = os.path.join(os.path.dirname(numpy.__file__), os.pardir, 'numpy.libs')
    for path in glob.glob(os.path.join(folder, '*openblas*.so*')):
        try:
            library = ctypes.CDLL(path)
            get = getattr(library, 'scipy_openblas_get_num_threads64_')
            set_threads = getattr(library, 'scipy_openblas_set_num_threads64_')
        except (OSError, AttributeError):
            continue
        before = get()
        set_threads(int(threads))
        return before
    return None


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

"""The node's start-up and idle memory: what a vehicle pays per node, with and without a head."""

import os
import statistics
import time

from wta_pruner.tooling.processes import (isolated_ros_environment, resident_mb, start_node,
                                          stop_node)

IDLE_S = 2.0  # idle after start before resident memory is read


def time_to_ready(parameters: dict) -> tuple:
    """Start the installed node; return (s until it logs that it prunes, idle RSS in MB)."""
    env = isolated_ros_environment()
    started = time.monotonic()
    process = start_node(parameters, env)
    ready = float('nan')
    try:
        for line in process.stdout:
            if 'pruning' in line:  # the node's one start-up line: subscribed, publishing
                ready = time.monotonic() - started
                break
        time.sleep(IDLE_S)
        resident = resident_mb(process.pid)['rss_mb']
    finally:
        stop_node(process)
    return ready, resident


def bench_startup(runs: int, head: str, log) -> list:
    """Start the node ``runs`` times without and with the EM head ``head``; one row each."""
    rows = []
    for name, parameters in (('no head', {}), ('EM head', {'em_head_path': head})):
        measured = [time_to_ready(parameters) for _ in range(runs)]
        ready = [m[0] for m in measured]
        resident = [m[1] for m in measured]
        rows.append({'variant': name, 'runs': runs,
                     'ready_s': {'median': statistics.median(ready), 'min': min(ready),
                                 'max': max(ready)},
                     'resident_mb': {'median': statistics.median(resident),
                                     'min': min(resident), 'max': max(resident)},
                     'numba_cache_dir': os.environ.get('NUMBA_CACHE_DIR', '')})
        log(f'  start-up, {name}: ready {statistics.median(ready):.2f} s '
            f'[{min(ready):.2f}, {max(ready):.2f}], idle RSS {statistics.median(resident):.0f} MB '
            f'[{min(resident):.0f}, {max(resident):.0f}] over {runs} runs')
    return rows

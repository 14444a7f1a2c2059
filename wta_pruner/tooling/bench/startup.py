"""The node's start-up, idle memory and head swaps: what a vehicle pays per node."""

import os
import statistics
import time

import numpy as np

from wta_pruner.tooling.bench.report import span_text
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
    """
    Start the node ``runs`` times in each configuration; one row each.

    Without a head (the default, merge in numpy; greedy; merge compiled), with the EM
    head ``head`` (merge_kernels auto: compiled), and the PredictedObjects node without a
    head where autoware_perception_msgs is importable.
    """
    from wta_pruner.ros import autoware
    from wta_pruner.ros.parameters import PREDICTED_OBJECTS
    variants = [('no head', {}), ('no head, greedy', {'selection': 'greedy'}),
                ('no head, merge, compiled', {'selection': 'merge',
                                              'merge_kernels': 'compiled'}),
                ('EM head', {'em_head_path': head})]
    if autoware.available():  # the PredictedObjects node: its codec is compiled
        variants.append(('PredictedObjects, no head', {'input_type': PREDICTED_OBJECTS,
                                                       'output_type': PREDICTED_OBJECTS}))
    rows = []
    for name, parameters in variants:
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


SWAP_RATE_HZ = 20.0  # inputs per second while the head is swapped
SWAP_AGENTS, SWAP_STEPS = 16, 12
SWAP_TIMES_S = (2.0, 4.0)  # the first head, then another, after the stream starts
SWAP_END_S = 6.0
SWAP_WINDOW_S = 1.5  # how long after a swap the longest output gap is looked for


def _head_swap_run(heads: tuple) -> dict:
    """Stream inputs to a node started without a head; swap to ``heads`` in turn."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.serialization import serialize_message
    from wta_pruner.ros.interfaces import (DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC,
                                           forecast_qos)
    from wta_pruner.ros.parameters import NODE_NAME
    from wta_pruner.tooling.simulated_log import forecast_message
    from wta_pruner_msgs.msg import ForecastArray
    env = isolated_ros_environment()
    process = start_node({'selection': 'nms', 'num_modes': 6}, env)
    context = Context()
    rclpy.init(context=context)
    try:
        for line in process.stdout:
            if 'pruning' in line:
                break
        node = Node('head_swap_bench', context=context)
        arrivals = []
        subscription = node.create_subscription(
            ForecastArray, DEFAULT_OUTPUT_TOPIC,
            lambda m: arrivals.append((time.monotonic(), m.selection)), forecast_qos(100))
        publisher = node.create_publisher(ForecastArray, DEFAULT_INPUT_TOPIC, forecast_qos(100))
        client = AsyncParameterClient(node, NODE_NAME)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        data = serialize_message(forecast_message(SWAP_AGENTS, SWAP_STEPS, seed=0))
        deadline = time.monotonic() + 20.0
        while (publisher.get_subscription_count() == 0 or not client.services_are_ready()
               or subscription.get_publisher_count() == 0) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        started = time.monotonic()
        published, swaps, pending = 0, [], list(zip(SWAP_TIMES_S, heads))
        while time.monotonic() - started < SWAP_END_S:
            now = time.monotonic()
            if pending and now - started >= pending[0][0]:
                _, path = pending.pop(0)
                swaps.append({'path': path, 'called': now, 'answered': None,
                              'future': client.set_parameters(
                                  [Parameter('em_head_path', value=path)])})
            if now >= started + published / SWAP_RATE_HZ:
                publisher.publish(data)
                published += 1
            for swap in swaps:
                if swap['answered'] is None and swap['future'].done():
                    swap['answered'] = time.monotonic()
            executor.spin_once(timeout_sec=0.002)
        end = time.monotonic() + 1.0  # the last outputs
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.01)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
        stop_node(process)
    times = [t for t, _ in arrivals]
    rows = []
    for index, swap in enumerate(swaps):
        called = swap['called']
        window = [t for t in times if called - 1.0 / SWAP_RATE_HZ <= t <= called + SWAP_WINDOW_S]
        # Only the first swap shows when rescoring starts (from no head); a later head
        # serves from its answer on, and the outputs do not say which head rescored them.
        rescored = [t for t, selection in arrivals if t >= called and selection.startswith('em+')]
        rows.append({
            'answer_ms': None if swap['answered'] is None else 1e3 * (swap['answered'] - called),
            'longest_gap_ms': 1e3 * float(np.diff(window).max()) if len(window) > 1 else None,
            'first_rescored_ms': 1e3 * (rescored[0] - called) if rescored and index == 0
            else None})
    return {'published': published, 'received': len(arrivals),
            'lost': published - len(arrivals), 'swaps': rows}


def bench_head_swap(runs: int, folder: str, log, hidden: int = 64) -> list:
    """
    Swap the EM head of a node streaming 16 agents at 20 Hz: its first head, then another.

    Per run: the parameter call's answer, the longest gap between outputs after each
    swap (the period is 50 ms), the time until the first rescored output (first head
    only), and the inputs of the whole run that never came out. The two heads differ
    (random weights of two seeds), K = 64 and T = 12 as the stream's.
    """
    from wta_pruner.tooling.bench.kernels import make_head
    head, other = os.path.join(folder, 'swap_head'), os.path.join(folder, 'swap_head_other')
    make_head(head, SWAP_STEPS, hidden, seed=0)
    make_head(other, SWAP_STEPS, hidden, seed=1)
    measured = [_head_swap_run((head, other)) for _ in range(runs)]
    rows = []
    for index, name in enumerate(('first head', 'another head')):
        values = {key: [m['swaps'][index][key] for m in measured
                        if index < len(m['swaps']) and m['swaps'][index][key] is not None]
                  for key in ('answer_ms', 'longest_gap_ms', 'first_rescored_ms')}
        rows.append({'swap': name, 'runs': runs, **{
            key: {'min': min(v), 'max': max(v)} if v else None for key, v in values.items()},
            # per run, the whole stream (both swaps)
            'lost': [m['lost'] for m in measured],
            'published': [m['published'] for m in measured]})
        row = rows[-1]
        log(f'  head swap, {name}: answer {span_text(row["answer_ms"])} ms, longest output '
            f'gap {span_text(row["longest_gap_ms"])} ms, rescoring from '
            f'{span_text(row["first_rescored_ms"])} ms')
    log(f'  inputs lost per run: {[m["lost"] for m in measured]} of '
        f'{[m["published"] for m in measured]}')
    return rows

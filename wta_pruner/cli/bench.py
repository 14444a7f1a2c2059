"""
The ``bench`` command: how fast the selection kernels and the node are, measured.

``wta_pruner bench [--quick] [--out FILE]`` runs three parts in one process, one after
the other, so that ratios within a run are comparable on a noisy machine:

1. Kernels: greedy, NMS, merge and EM-head rescoring on N agents (1, 16, 64, 256),
   K = 64, T (12, 80), with covariances, against a plain per-agent implementation of
   the same algorithm (here, checked to give the same answer) and against a memory
   copy of the same input bytes. Each repeat times the three in turn; a second
   pass times each in a burst of calls, warm, as timeit would.
2. Node: the node's own processing time per message (serialized message in to
   published, :meth:`WtaPrunerNode.process_serialized`, in this process) beside the
   bare ROS cost of the same message: deserialize, convert every array with
   ``np.frombuffer``, build an M-mode output of the first modes and serialize it.
   Messages alternate between the two, each after an idle pause as in a stream, N = 64,
   K = 64, T = 80 with covariances; one variant runs ``auto`` under a budget.
3. Pipeline: the installed node started as ``ros2 run`` would, a publisher here at
   10 Hz and then at rising rates until one drops a message, 64 agents, with the EM
   head; end-to-end latency from the input header stamp to the receipt of the output
   by a planner-side subscriber here, and the node's resident memory; then a long run
   at 20 Hz (``--sustain-seconds``), and 20 Hz with ``auto`` under a budget, set on the
   running node. Where a message was lost shows in the node's own counts: taken by
   the node or not, published or not.

Everything stays on this machine, on a ROS domain of its own: DDS discovery on
localhost, or with ``--transport large-shm`` shared memory only. The synthetic
forecasts are clustered like a forecaster's (four behaviours over-segmented into 64).
"""

import gc
import json
import os
import platform
import sys
import tempfile
import threading
import time
from typing import Optional

import numpy as np

from wta_pruner.pruner.selection import GREEDY, MERGE, NMS, select

KERNELS = (GREEDY, NMS, MERGE, 'em')
NUM_INPUT = 64
NUM_KEPT = 6
NMS_DISTANCE_M = 2.5
MERGE_ITERATIONS = 10
STEP_S = 0.1


def synthetic_forecasts(rng: np.random.Generator, num_agents: int, num_modes: int = NUM_INPUT,
                        num_steps: int = 80, step_s: float = STEP_S) -> tuple:
    """
    Make forecasts like a WTA forecaster's: four behaviours split over the modes.

    Per agent: a speed and heading; per mode one of straight, left, right, stop with
    noise on yaw rate and speed; weights the behaviour's prior times noise; sigma
    growing with time. Returns float32 positions (N, K, T, 2), probabilities (N, K),
    covariances (N, K, T, 3), current positions (N, 2) and headings (N,).
    """
    horizon = np.arange(1, num_steps + 1) * step_s
    speed = rng.uniform(3.0, 12.0, (num_agents, 1))
    heading = rng.uniform(-np.pi, np.pi, num_agents)
    origin = rng.uniform(-300.0, 300.0, (num_agents, 2))
    behaviour = rng.integers(0, 4, (num_agents, num_modes))
    yaw_rate = np.array([0.0, 0.3, -0.3, 0.0])[behaviour] + rng.normal(0, 0.03, behaviour.shape)
    mode_speed = speed * (1.0 + rng.normal(0, 0.08, behaviour.shape))
    deceleration = np.where(behaviour == 3, mode_speed / (0.5 * horizon[-1]), 0.0)
    velocity = np.maximum(mode_speed[..., None] - deceleration[..., None] * horizon, 0.0)
    yaw = heading[:, None, None] + yaw_rate[..., None] * horizon
    x = origin[:, None, None, 0] + np.cumsum(velocity * step_s * np.cos(yaw), axis=2)
    y = origin[:, None, None, 1] + np.cumsum(velocity * step_s * np.sin(yaw), axis=2)
    positions = np.stack([x, y], axis=-1).astype(np.float32)
    prior = rng.dirichlet(np.ones(4), num_agents)
    weights = np.take_along_axis(prior, behaviour, 1) * rng.uniform(0.2, 1.0, behaviour.shape)
    probabilities = (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)
    sigma = 0.2 + 0.15 * horizon * (1.0 + rng.uniform(0, 0.5, (num_agents, num_modes, 1)))
    covariances = np.stack([sigma, sigma * rng.uniform(0.6, 1.0, sigma.shape),
                            rng.uniform(-0.3, 0.3, sigma.shape)], axis=-1).astype(np.float32)
    return positions, probabilities, covariances, origin, heading


# Per-agent references: the same algorithms written one agent at a time, as one would
# without batching. Plain loops over agents (and output slots) on one agent's arrays.

def _normalized(weights: np.ndarray) -> np.ndarray:
    total = weights.sum()
    return weights / total if total > 0 else np.full_like(weights, 1.0 / weights.size)


def _sorted_output(positions, weights, covariances) -> tuple:
    order = np.argsort(-weights, kind='stable')
    return positions[order], _normalized(weights[order]), covariances[order]


def reference_nms_picks(goals: np.ndarray, weights: np.ndarray, num_modes: int,
                        threshold: float) -> np.ndarray:
    """NMS of one agent: the input modes picked, in pick order."""
    order = np.argsort(-weights, kind='stable')
    goals = goals[order].astype(np.float64)
    picked = np.zeros(len(order), dtype=bool)
    suppressed = np.zeros(len(order), dtype=bool)
    picks = []
    for _ in range(num_modes):
        free = ~picked & ~suppressed
        choice = int(np.argmax(free if free.any() else ~picked))
        picks.append(choice)
        picked[choice] = True
        offset = goals - goals[choice]
        suppressed |= offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1] < threshold ** 2
    return order[picks]


def reference_merge_one(positions, weights, covariances, seeds, max_iterations) -> tuple:
    """Weighted K-means of one agent's modes, seeded with ``seeds``: centres, masses, covs."""
    num_clusters = len(seeds)
    finals = positions[:, -1].astype(np.float64)
    centres = finals[seeds]
    assignment = None
    for _ in range(max_iterations):
        distances = ((finals[:, None, :] - centres[None]) ** 2).sum(axis=2)
        new = distances.argmin(axis=1)
        for cluster in range(num_clusters):
            counts = np.bincount(new, minlength=num_clusters)
            if counts[cluster] == 0:
                own = distances[np.arange(len(new)), new]
                mover = int(np.argmax(np.where(counts[new] > 1, own, -np.inf)))
                new[mover] = cluster
        if assignment is not None and np.array_equal(new, assignment):
            break
        assignment = new
        for cluster in range(num_clusters):
            members = assignment == cluster
            member_weights = _normalized(weights[members])
            centres[cluster] = member_weights @ finals[members]
    merged = np.empty((num_clusters,) + positions.shape[1:])
    mass = np.empty(num_clusters)
    merged_covariances = np.empty((num_clusters,) + covariances.shape[1:])
    for cluster in range(num_clusters):
        members = assignment == cluster
        mass[cluster] = weights[members].sum()
        member_weights = _normalized(weights[members])
        member_positions = positions[members].astype(np.float64)
        centre = np.tensordot(member_weights, member_positions, axes=1)
        spread = member_positions - centre
        sigma = covariances[members].astype(np.float64)
        xx = np.tensordot(member_weights, sigma[..., 0] ** 2 + spread[..., 0] ** 2, axes=1)
        yy = np.tensordot(member_weights, sigma[..., 1] ** 2 + spread[..., 1] ** 2, axes=1)
        xy = np.tensordot(member_weights, sigma[..., 2] * sigma[..., 0] * sigma[..., 1]
                          + spread[..., 0] * spread[..., 1], axes=1)
        sigma_x, sigma_y = np.sqrt(xx), np.sqrt(yy)
        merged[cluster] = centre
        merged_covariances[cluster] = np.stack(
            [sigma_x, sigma_y, np.clip(xy / (sigma_x * sigma_y), -1.0, 1.0)], axis=-1)
    return merged, mass, merged_covariances


def reference_select(positions, probabilities, covariances, method: str) -> tuple:
    """Select M modes agent by agent; returns stacked (positions, probabilities, covs)."""
    rows = []
    for agent in range(positions.shape[0]):
        weights = _normalized(probabilities[agent].astype(np.float64))
        if method == GREEDY:
            kept = np.argsort(-weights, kind='stable')[:NUM_KEPT]
            rows.append(_sorted_output(positions[agent][kept], weights[kept],
                                       covariances[agent][kept]))
            continue
        seeds = reference_nms_picks(positions[agent, :, -1], weights, NUM_KEPT,
                                    NMS_DISTANCE_M)
        if method == NMS:
            rows.append(_sorted_output(positions[agent][seeds], weights[seeds],
                                       covariances[agent][seeds]))
        else:
            rows.append(_sorted_output(*reference_merge_one(
                positions[agent], weights, covariances[agent], seeds, MERGE_ITERATIONS)))
    return tuple(np.stack(column) for column in zip(*rows))


def _time_once(function) -> float:
    started = time.perf_counter()
    function()
    return time.perf_counter() - started


def _interleaved(functions: dict, repeats: int, min_seconds: float, burst: int = 0) -> dict:
    """
    Time each function in turn, ``repeats`` rounds at least; median seconds of each.

    ``burst`` 0: one call per function per round, so each runs after the others have
    used the caches and the allocator (as a kernel in the node runs after decoding).
    ``burst`` n: per round and function, one untimed call, then n timed ones in a row,
    each on what the previous left warm (as timeit measures).
    """
    times = {name: [] for name in functions}
    started = time.perf_counter()
    rounds = 0
    while rounds < repeats or (time.perf_counter() - started < min_seconds and rounds < 200):
        for name, function in functions.items():
            if burst:
                function()
            times[name] += [_time_once(function) for _ in range(max(burst, 1))]
        rounds += 1
    return {name: float(np.median(values)) for name, values in times.items()} | {
        'repeats': rounds}


def _copy_floor(arrays: list):
    targets = [np.empty_like(a) for a in arrays]

    def copy():
        for target, source in zip(targets, arrays):
            np.copyto(target, source)
    return copy


def _agree(batched, reference) -> bool:
    """Return true when a batched selection equals the per-agent one (float32 tolerance)."""
    positions, probabilities, covariances = reference
    return bool(np.allclose(batched.probabilities, probabilities, atol=1e-6)
                and np.allclose(batched.positions, positions, atol=1e-3)
                and np.allclose(batched.covariances, covariances, atol=1e-3))


def make_head(folder: str, num_steps: int):
    """Build an untrained EM head for K = 64 and ``num_steps`` and save it in ``folder``."""
    from wta_pruner.pruner.em_head import HeadConfig, ProbabilityHead, save_head
    head = ProbabilityHead(HeadConfig(num_modes=NUM_INPUT, num_steps=num_steps,
                                      step_s=STEP_S))
    head.eval()
    save_head(head, folder)
    return head


def bench_kernels(agent_counts, step_counts, repeats: int, min_seconds: float, seed: int,
                  log) -> list:
    """Time the kernels against their per-agent references and a copy of the same bytes."""
    from wta_pruner.pruner.em_head import rescore
    rows = []
    for num_steps in step_counts:
        with tempfile.TemporaryDirectory() as folder:
            head = make_head(folder, num_steps)
        for num_agents in agent_counts:
            rng = np.random.default_rng(seed + 1000 * num_steps + num_agents)
            positions, probabilities, covariances, current, headings = synthetic_forecasts(
                rng, num_agents, num_steps=num_steps)
            floor = _copy_floor([positions, probabilities, covariances])
            for kernel in KERNELS:
                if kernel == 'em':
                    def batched():
                        return rescore(head, positions, probabilities, current, headings)

                    def per_agent():
                        return [rescore(head, positions[i:i + 1], probabilities[i:i + 1],
                                        current[i:i + 1], headings[i:i + 1])
                                for i in range(num_agents)]
                    agree = bool(np.allclose(batched(), np.concatenate(per_agent()),
                                             atol=1e-6))
                else:
                    def batched(kernel=kernel):
                        return select(positions, probabilities, covariances, method=kernel,
                                      num_modes=NUM_KEPT, nms_distance=NMS_DISTANCE_M,
                                      merge_max_iterations=MERGE_ITERATIONS)

                    def per_agent(kernel=kernel):
                        return reference_select(positions, probabilities, covariances, kernel)
                    agree = _agree(batched(), per_agent())
                iterations = batched().iterations if kernel == MERGE else None
                timed = _interleaved({'batched': batched, 'per_agent': per_agent,
                                      'floor': floor}, repeats, min_seconds)
                warm = _interleaved({'batched': batched, 'per_agent': per_agent},
                                    repeats, min_seconds, burst=3)
                row = {'kernel': kernel, 'num_agents': num_agents, 'num_steps': num_steps,
                       'batched_ms': 1e3 * timed['batched'],
                       'per_agent_ms': 1e3 * timed['per_agent'],
                       'copy_floor_ms': 1e3 * timed['floor'],
                       'speedup': timed['per_agent'] / timed['batched'],
                       'over_floor': timed['batched'] / timed['floor'],
                       'repeats': timed['repeats'], 'same_result': agree,
                       'batched_warm_ms': 1e3 * warm['batched'],
                       'per_agent_warm_ms': 1e3 * warm['per_agent'],
                       'speedup_warm': warm['per_agent'] / warm['batched'],
                       'merge_iterations': iterations}
                rows.append(row)
                log(f'  {kernel:>6} T={num_steps:<3d} N={num_agents:<4d} '
                    f'{row["batched_ms"]:9.3f} ms  per-agent {row["per_agent_ms"]:9.3f} ms  '
                    f'x{row["speedup"]:.1f} (warm x{row["speedup_warm"]:.1f})')
    return rows


def forecast_message(num_agents: int, num_steps: int, seed: int, stamp_ns: int = 0):
    """Build a ForecastArray of synthetic forecasts with covariances."""
    from wta_pruner.ros.conversions import (agent_forecast, duration_from_ns,
                                            pose_from_xy_heading, time_from_ns)
    from wta_pruner_msgs.msg import ForecastArray
    positions, probabilities, covariances, current, headings = synthetic_forecasts(
        np.random.default_rng(seed), num_agents, num_steps=num_steps)
    step = duration_from_ns(int(STEP_S * 1e9))
    agents = [agent_forecast(f'agent_{i}', 1, pose_from_xy_heading(*current[i], headings[i]),
                             step, positions[i], probabilities[i], covariances[i])
              for i in range(num_agents)]
    msg = ForecastArray(agents=agents, selection='')
    msg.header.frame_id = 'map'
    msg.header.stamp = time_from_ns(stamp_ns)
    return msg


def bare_ros_cost(data: bytes, num_modes: int = NUM_KEPT) -> None:
    """Do what any node must with a message: deserialize, arrays, output built, serialized."""
    from rclpy.serialization import deserialize_message, serialize_message
    from wta_pruner.ros.conversions import agent_forecast, float32_values
    from wta_pruner_msgs.msg import ForecastArray
    msg = deserialize_message(data, ForecastArray)
    agents = []
    for agent in msg.agents:
        shape = (agent.num_modes, agent.num_steps)
        positions = float32_values(agent.positions).reshape(shape + (2,))
        covariances = float32_values(agent.covariances).reshape(shape + (3,))
        probabilities = float32_values(agent.probabilities)
        agents.append(agent_forecast(agent.agent_id, agent.agent_type, agent.current_pose,
                                     agent.time_step, positions[:num_modes],
                                     probabilities[:num_modes], covariances[:num_modes]))
    serialize_message(ForecastArray(header=msg.header, agents=agents, selection='bare'))


def _percentiles(values_ms) -> dict:
    values = np.asarray(values_ms, dtype=np.float64)
    if not values.size:
        return {'p50': None, 'p99': None, 'max': None}
    return {'p50': float(np.percentile(values, 50)), 'p99': float(np.percentile(values, 99)),
            'max': float(values.max())}


def bench_node(variants: dict, messages: int, seed: int, log, pause_s: float = 0.0) -> list:
    """
    Time the node's processing of serialized messages against the bare ROS cost.

    ``pause_s`` idles before each timed call, as between messages of a real stream:
    measured here, both costs are about 60 % higher after 50 ms idle than back to back.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message
    from wta_pruner.ros.node import WtaPrunerNode
    payloads = [serialize_message(forecast_message(64, 80, seed + i)) for i in range(8)]
    rows = []
    context = Context()
    rclpy.init(context=context)
    try:
        for name, parameters in variants.items():
            node = WtaPrunerNode(context=context, parameter_overrides=[
                Parameter(k, value=v) for k, v in parameters.items()])
            try:
                node_ms, bare_ms = [], []
                for warm_up in payloads[:2]:
                    node.process_serialized(warm_up)
                    bare_ros_cost(warm_up)
                for i in range(messages):
                    data = payloads[i % len(payloads)]
                    time.sleep(pause_s)
                    bare_ms.append(1e3 * _time_once(lambda: bare_ros_cost(data)))
                    time.sleep(pause_s)
                    node_ms.append(node.process_serialized(data))
                summary = node.budget_summary()
            finally:
                node.destroy_node()
            node_summary, bare_summary = _percentiles(node_ms), _percentiles(bare_ms)
            row = {'variant': name, 'parameters': parameters, 'messages': messages,
                   'applied': summary,
                   'node_ms': node_summary, 'bare_ros_ms': bare_summary,
                   'p99_ratio': node_summary['p99'] / bare_summary['p99'],
                   'p50_ratio': node_summary['p50'] / bare_summary['p50']}
            rows.append(row)
            log(f'  {name:>14}: node p50 {node_summary["p50"]:.2f} p99 {node_summary["p99"]:.2f}'
                f' ms, bare ROS p50 {bare_summary["p50"]:.2f} p99 {bare_summary["p99"]:.2f} ms')
    finally:
        context.try_shutdown()
    return rows


def worst_case_message(num_agents: int, num_modes: int, num_steps: int, seed: int) -> bytes:
    """CDR bytes of the largest message the per-message limits let through, covariances on."""
    from wta_pruner.ros.forecast_cdr import (Duration, encode_forecast_array, Header, OutputAgent,
                                             Point, Pose, Quaternion, Time)
    positions, probabilities, covariances, current, headings = synthetic_forecasts(
        np.random.default_rng(seed), num_agents, num_modes=num_modes, num_steps=num_steps)

    class Source:
        agent_type = 1
        time_step = Duration(0, int(STEP_S * 1e9))

    agents = []
    for index in range(num_agents):
        source = Source()
        source.agent_id = f'agent_{index}'
        source.current_pose = Pose(Point(*current[index], 0.0),
                                   Quaternion(0.0, 0.0, np.sin(headings[index] / 2),
                                              np.cos(headings[index] / 2)))
        agents.append(OutputAgent(source, positions[index], probabilities[index],
                                  covariances[index]))
    return encode_forecast_array(Header(Time(0, 0), 'map'), agents, '')


def bench_worst_case(messages: int, seed: int, log) -> dict:
    """
    Time the node on the worst message its default limits accept, per method and M.

    max_agents agents of K = max_input_modes modes and T = max_mode_steps / K steps;
    M = 6 and M = K - 1 (NMS and merge cost grows with M * K). Peak RSS of this process.
    """
    import resource

    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from wta_pruner.ros.node import PARAMETERS, WtaPrunerNode
    num_agents, num_modes = PARAMETERS['max_agents'][0], PARAMETERS['max_input_modes'][0]
    num_steps = PARAMETERS['max_mode_steps'][0] // num_modes
    data = worst_case_message(num_agents, num_modes, num_steps, seed)
    rows = []
    context = Context()
    rclpy.init(context=context)
    try:
        for selection in (GREEDY, NMS, MERGE):
            for kept in (NUM_KEPT, num_modes - 1):
                node = WtaPrunerNode(context=context, parameter_overrides=[
                    Parameter('selection', value=selection), Parameter('num_modes', value=kept)])
                try:
                    times = [node.process_serialized(data) for _ in range(messages)]
                    assert node.message_counts()['published'] == messages
                finally:
                    node.destroy_node()
                rows.append({'selection': selection, 'num_modes': kept,
                             'max_ms': max(times), 'median_ms': float(np.median(times)),
                             'peak_rss_mb': resource.getrusage(
                                 resource.RUSAGE_SELF).ru_maxrss / 1024})
                log(f'  {selection:>6} M={kept:<4} max {max(times):.0f} ms')
    finally:
        context.try_shutdown()
    return {'agents': num_agents, 'modes': num_modes, 'steps': num_steps,
            'message_mb': len(data) / 1e6, 'messages': messages, 'rows': rows}


def _resident_mb(pid: int) -> dict:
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


class _Pipeline:
    """The publisher and the planner-side subscriber of the loopback pipeline."""

    def __init__(self, node, num_agents: int, seed: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64
        from wta_pruner.ros.node import (DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC,
                                         DEFAULT_PROCESSING_TIME_TOPIC, forecast_qos)
        from wta_pruner_msgs.msg import ForecastArray
        self.node = node
        self.message = forecast_message(num_agents, 80, seed)
        # Both ends here keep more than a planner's keep-last 1, so that a sample still
        # in flight is not replaced in our own writer's history, nor an output in our
        # reader's: only the node, with its own keep-last qos_depth, can drop a message.
        self.publisher = node.create_publisher(ForecastArray, DEFAULT_INPUT_TOPIC,
                                               forecast_qos(10))
        self.lock = threading.Lock()
        self.received = {}  # input stamp (ns) -> receipt (ns)
        self.outputs_total = 0
        self.selections = {}
        self.processing_ms = []
        self.diagnostics = {}
        self.output = node.create_subscription(ForecastArray, DEFAULT_OUTPUT_TOPIC,
                                               self._on_output, forecast_qos(100))
        self.timing = node.create_subscription(Float64, DEFAULT_PROCESSING_TIME_TOPIC,
                                               self._on_time, 100)
        self.status = node.create_subscription(DiagnosticArray, '/diagnostics',
                                               self._on_diagnostics, 10)

    def _on_output(self, msg) -> None:
        arrived = time.time_ns()
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self.lock:
            self.outputs_total += 1
            self.received[stamp] = arrived
            self.selections[msg.selection] = self.selections.get(msg.selection, 0) + 1

    def _on_time(self, msg) -> None:
        with self.lock:
            self.processing_ms.append(msg.data)

    def _on_diagnostics(self, msg) -> None:
        with self.lock:
            for status in msg.status:
                self.diagnostics.update({kv.key: kv.value for kv in status.values})

    def connected(self) -> bool:
        return (self.publisher.get_subscription_count() > 0
                and self.output.get_publisher_count() > 0)

    def send(self) -> int:
        from wta_pruner.ros.conversions import time_from_ns
        stamp = time.time_ns()
        self.message.header.stamp = time_from_ns(stamp)
        self.publisher.publish(self.message)
        return stamp

    def drain(self, quiet_s: float = 1.0, timeout_s: float = 30.0) -> float:
        """Wait until no output has come for ``quiet_s``: a backlog from an overload is gone."""
        started = quiet_since = time.monotonic()
        last = None
        while time.monotonic() - started < timeout_s:
            with self.lock:
                count = self.outputs_total
            if count != last:
                last, quiet_since = count, time.monotonic()
            elif time.monotonic() - quiet_since >= quiet_s:
                break
            time.sleep(0.05)
        return time.monotonic() - started

    def _node_counts(self) -> tuple:
        """Return the node's (messages_received, messages_published) after a fresh report."""
        from wta_pruner.ros.transport import poll_until
        with self.lock:
            self.diagnostics.clear()

        def reported():
            with self.lock:
                return 'messages_received' in self.diagnostics
        if not poll_until(reported, 3.0, 0.05):
            return None, None
        with self.lock:
            return (int(self.diagnostics['messages_received']),
                    int(self.diagnostics['messages_published']))

    def run(self, rate_hz: float, seconds: float, settle_s: float = 1.5) -> dict:
        """Publish at ``rate_hz`` for ``seconds``; count what came back, and where not."""
        received_before, published_before = self._node_counts()
        with self.lock:
            self.received.clear()
            self.selections.clear()
            self.processing_ms.clear()
        period = 1.0 / rate_hz
        sent = []
        started = time.perf_counter()
        count = int(round(rate_hz * seconds))
        for index in range(count):
            delay = started + index * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent.append(self.send())
        elapsed = time.perf_counter() - started
        deadline = time.monotonic() + settle_s
        while time.monotonic() < deadline:
            with self.lock:
                if all(s in self.received for s in sent):
                    break
            time.sleep(0.02)
        time.sleep(0.2)  # a late duplicate or processing-time sample
        with self.lock:
            latencies = [(self.received[s] - s) / 1e6 for s in sent if s in self.received]
            processing = list(self.processing_ms)
            selections = dict(self.selections)
        received_after, published_after = self._node_counts()
        node_in = node_out = None
        if received_before is not None and received_after is not None:
            node_in = received_after - received_before
            node_out = published_after - published_before
        return {'rate_hz': rate_hz, 'achieved_hz': (count - 1) / elapsed if count > 1 else None,
                'sent': len(sent), 'received': len(latencies),
                'drops': len(sent) - len(latencies), 'node_received': node_in,
                'node_published': node_out, 'e2e_ms': _percentiles(latencies),
                'node_ms': _percentiles(processing), 'selections': selections}


def bench_pipeline(rates, first_seconds: float, sweep_seconds: float, seed: int, head: str,
                   budget_run: dict, log, sustain: Optional[tuple] = None,
                   node_parameters: Optional[dict] = None) -> dict:
    """Run the installed node as a process; publish into it; receive its outputs here."""
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter_client import AsyncParameterClient
    from wta_pruner.cli.demo import (isolated_ros_environment, node_executable, set_parameters,
                                     spin_in_background, start_node, stop_node)
    from wta_pruner.ros.node import NODE_NAME
    env = isolated_ros_environment()
    parameters = {'selection': MERGE, 'num_modes': NUM_KEPT, 'diagnostics_period_s': 0.5}
    parameters.update(node_parameters or {})
    if head:
        parameters['em_head_path'] = head
    process = start_node(parameters, env)
    rclpy.init()
    node = Node('wta_pruner_bench')
    executor = spin_in_background(node)
    result = {'executable': node_executable(), 'domain_id': env['ROS_DOMAIN_ID'],
              'parameters': parameters, 'runs': []}
    try:
        pipeline = _Pipeline(node, 64, seed)
        deadline = time.monotonic() + 30.0
        while not pipeline.connected() and time.monotonic() < deadline:
            if process.poll() is not None:
                raise RuntimeError(f'the node exited: {process.stdout.read()[-2000:]}')
            time.sleep(0.05)
        if not pipeline.connected():
            raise RuntimeError('the node did not connect to the bench topics in 30 s')
        time.sleep(0.5)  # reliable endpoints finish matching both ways
        pipeline.run(5.0, 1.0)  # warm-up: first messages load code and the head
        plan = [(rates[0], first_seconds)] + [(rate, sweep_seconds) for rate in rates[1:]]
        highest = None
        for rate, seconds in plan:
            run = pipeline.run(rate, seconds)
            run.update(_resident_mb(process.pid))
            result['runs'].append(run)
            log(f'  {rate:5.0f} Hz: sent {run["sent"]}, received {run["received"]}, e2e p50 '
                f'{run["e2e_ms"]["p50"] or float("nan"):.1f} p99 '
                f'{run["e2e_ms"]["p99"] or float("nan"):.1f} ms, RSS {run["rss_mb"]} MB')
            if run['drops']:
                break
            highest = rate
        result['highest_rate_without_drops_hz'] = highest
        # The sweep ends on an overload: let its backlog drain before the next run.
        result['drained_s'] = pipeline.drain()
        if sustain:
            rate, seconds = sustain
            run = pipeline.run(rate, seconds)
            run.update(_resident_mb(process.pid))
            run['sustained'] = True
            result['sustained_run'] = run
            log(f'  sustained {rate:g} Hz for {seconds:g} s: sent {run["sent"]}, received '
                f'{run["received"]}, node took {run["node_received"]}')
            pipeline.drain()
        if budget_run:
            client = AsyncParameterClient(node, NODE_NAME)
            if not client.wait_for_services(timeout_sec=10.0):
                raise RuntimeError('no parameter services on the node')
            set_parameters(client, budget_run['parameters'])
            run = pipeline.run(budget_run['rate_hz'], budget_run['seconds'])
            time.sleep(0.6)  # one more diagnostics report
            with pipeline.lock:
                diagnostics = dict(pipeline.diagnostics)
            run.update(_resident_mb(process.pid))
            run['parameters'] = budget_run['parameters']
            run['diagnostics'] = {k: v for k, v in diagnostics.items()
                                  if k.startswith(('budget_', 'applied_', 'processing_time'))}
            result['budget_run'] = run
            log(f'  budget run {budget_run["parameters"]} at {budget_run["rate_hz"]:g} Hz: '
                f'{run["selections"]}, drops {run["drops"]}')
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        stop_node(process)
    return result


def use_large_shm_transport() -> str:
    """
    Point every later DDS participant, here and in child processes, at the shipped profile.

    ``config/fastdds_shm_large.xml``: shared memory only, so nothing leaves the machine,
    with a 64 MB segment instead of 512 KB. Return the profile's path.
    """
    from ament_index_python.packages import get_package_share_directory
    path = os.path.join(get_package_share_directory('wta_pruner'), 'config',
                        'fastdds_shm_large.xml')
    if not os.path.isfile(path):
        raise RuntimeError(f'{path} missing: build with tools/dev.sh setup')
    # Read once per process, when its first participant is made; child processes too.
    os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
    os.environ['RMW_FASTRTPS_USE_QOS_FROM_XML'] = '0'
    return path


def machine_info() -> dict:
    """Describe where the bench ran: cores, CPU, versions, load."""
    import torch
    model = platform.processor() or 'unknown'
    try:
        with open('/proc/cpuinfo', encoding='ascii', errors='replace') as stream:
            for line in stream:
                if line.startswith('model name'):
                    model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    return {'nproc': os.cpu_count(), 'cpu': model, 'python': platform.python_version(),
            'numpy': np.__version__, 'torch': torch.__version__,
            'torch_threads': torch.get_num_threads(), 'platform': platform.platform(),
            'load_average_start': list(os.getloadavg())}


def format_tables(report: dict) -> str:
    """Render the bench report as the plain-text tables the command prints."""
    lines = []
    machine = report['machine']
    lines.append(f'machine: {machine["nproc"]} cores, {machine["cpu"]}, Python '
                 f'{machine["python"]}, numpy {machine["numpy"]}, torch {machine["torch"]}; '
                 f'load average {", ".join(f"{v:.2f}" for v in machine["load_average_start"])}'
                 f' at start, {", ".join(f"{v:.2f}" for v in report["load_average_end"])}'
                 ' at end')
    lines.append(f'command: {report["command"]}')
    lines.append(f'DDS transport: {report["transport"]}')
    if report['kernels']:
        lines.append('')
        lines.append(f'kernels: K={NUM_INPUT}, M={NUM_KEPT}, with covariances; median ms. '
                     'Interleaved: batched, per-agent and copy one call each in turn, each '
                     'after the others; warm: 3 calls in a row after an untimed one')
        header = (f'{"kernel":<7} {"T":>3} {"N":>4} {"batched ms":>11} {"per-agent ms":>13} '
                  f'{"speedup":>8} {"copy ms":>9} {"x copy":>8} {"warm ms":>9} '
                  f'{"warm per-agent":>15} {"warm speedup":>13} {"same":>5}')
        lines += [header, '-' * len(header)]
    for row in report['kernels']:
        lines.append(f'{row["kernel"]:<7} {row["num_steps"]:>3} {row["num_agents"]:>4} '
                     f'{row["batched_ms"]:>11.3f} {row["per_agent_ms"]:>13.3f} '
                     f'{row["speedup"]:>7.1f}x {row["copy_floor_ms"]:>9.3f} '
                     f'{row["over_floor"]:>8.1f} {row["batched_warm_ms"]:>9.3f} '
                     f'{row["per_agent_warm_ms"]:>15.3f} {row["speedup_warm"]:>12.1f}x '
                     f'{"yes" if row["same_result"] else "NO":>5}')
    if report.get('node'):
        lines.append('')
        lines.append('node: N=64, K=64, T=80 with covariances (6.6 MB); ms per message, '
                     'serialized in to published, beside the bare ROS cost of the same '
                     f'message; {report.get("node_pause_ms", 0):g} ms idle before each')
        header = (f'{"selection":<15} {"node p50":>9} {"node p99":>9} {"node max":>9} '
                  f'{"bare p50":>9} {"bare p99":>9} {"bare max":>9} {"p99 ratio":>10}')
        lines += [header, '-' * len(header)]
        for row in report['node']:
            node, bare = row['node_ms'], row['bare_ros_ms']
            applied = row['applied']
            budget = (f'  applied {applied["applied"]}, {applied["overruns"]} over budget'
                      if 'latency_budget_ms' in row['parameters'] else '')
            lines.append(f'{row["variant"]:<15} {node["p50"]:>9.2f} {node["p99"]:>9.2f} '
                         f'{node["max"]:>9.2f} {bare["p50"]:>9.2f} {bare["p99"]:>9.2f} '
                         f'{bare["max"]:>9.2f} {row["p99_ratio"]:>10.2f}{budget}')
    worst = report.get('worst_case')
    if worst:
        lines.append('')
        lines.append(f'worst case within the default limits: {worst["agents"]} agents, '
                     f'K={worst["modes"]}, T={worst["steps"]} with covariances '
                     f'({worst["message_mb"]:.1f} MB); node ms per message, serialized in to '
                     f'published, over {worst["messages"]} messages; peak RSS of the process')
        header = f'{"selection":<9} {"M":>4} {"median ms":>10} {"max ms":>8} {"peak MB":>8}'
        lines += [header, '-' * len(header)]
        for row in worst['rows']:
            lines.append(f'{row["selection"]:<9} {row["num_modes"]:>4} {row["median_ms"]:>10.0f} '
                         f'{row["max_ms"]:>8.0f} {row["peak_rss_mb"]:>8.0f}')
    pipeline = report.get('pipeline')
    if pipeline:
        lines.append('')
        parameters = ', '.join(f'{k}={v}' for k, v in pipeline['parameters'].items()
                               if k != 'em_head_path')
        lines.append(f'pipeline: 64 agents, K=64, T=80 with covariances; node process with the '
                     f'EM head, {parameters}; e2e = input header stamp to planner-side receipt; '
                     'node in / out = messages the node took / published (its diagnostics)')
        header = (f'{"rate Hz":>7} {"achieved":>8} {"sent":>5} {"node in":>7} {"out":>5} '
                  f'{"recv":>5} {"drops":>5} '
                  f'{"e2e p50":>8} {"e2e p99":>8} {"node p50":>8} {"node p99":>8} '
                  f'{"RSS MB":>7} {"peak MB":>7}')
        lines += [header, '-' * len(header)]
        runs = list(pipeline['runs'])
        if pipeline.get('sustained_run'):
            runs.append(pipeline['sustained_run'])
        if pipeline.get('budget_run'):
            runs.append(pipeline['budget_run'])
        for run in runs:
            def number(value, width, digits=1):
                return f'{value:>{width}.{digits}f}' if value is not None else f'{"-":>{width}}'
            lines.append(f'{run["rate_hz"]:>7.0f} {number(run["achieved_hz"], 8)} '
                         f'{run["sent"]:>5} {number(run.get("node_received"), 7, 0)} '
                         f'{number(run.get("node_published"), 5, 0)} '
                         f'{run["received"]:>5} {run["drops"]:>5} '
                         f'{number(run["e2e_ms"]["p50"], 8)} {number(run["e2e_ms"]["p99"], 8)} '
                         f'{number(run["node_ms"]["p50"], 8)} '
                         f'{number(run["node_ms"]["p99"], 8)} {number(run["rss_mb"], 7, 0)} '
                         f'{number(run["peak_rss_mb"], 7, 0)}'
                         + (f'  {run["parameters"]}: {run["selections"]}'
                            if 'parameters' in run else '')
                         + (f'  sustained, {run["sent"] / run["rate_hz"]:g} s'
                            if run.get('sustained') else ''))
        tried = ', '.join(f'{run["rate_hz"]:g}' for run in pipeline['runs'])
        lines.append(f'highest rate with no drops: '
                     f'{pipeline["highest_rate_without_drops_hz"]} Hz (rates tried: {tried})')
    return '\n'.join(lines)


def run_bench(args) -> int:
    """Run the bench; print the tables, write the JSON; return the exit status."""
    def log(text):
        print(text, file=sys.stderr, flush=True)
    from wta_pruner.cli.demo import isolated_ros_environment
    from wta_pruner.ros.node import keep_freed_memory
    isolated_ros_environment()  # before any ROS context: loopback, a domain of its own
    # As the node's own process does (wta_pruner.ros.node.main), so that the node part
    # here measures the node: allocator thresholds, one torch thread, a frozen heap. The
    # bare ROS cost is measured in the same process, with the same settings.
    allocator_tuned = keep_freed_memory()
    import torch
    torch.set_num_threads(1)
    quick = args.quick
    report = {'command': ' '.join(['wta_pruner'] + sys.argv[1:]),
              'machine': machine_info(), 'quick': quick, 'allocator_tuned': allocator_tuned,
              'transport': args.transport, 'kernels': []}
    started = time.perf_counter()
    if not args.skip_kernels:
        log('kernels')
        report['kernels'] = bench_kernels(
            (1, 16) if quick else tuple(args.agents), (12,) if quick else tuple(args.steps),
            repeats=2 if quick else 5, min_seconds=0.0 if quick else 0.3, seed=args.seed,
            log=log)
    with tempfile.TemporaryDirectory() as folder:
        if args.transport == 'large-shm':
            report['transport_profile'] = use_large_shm_transport()
        head = os.path.join(folder, 'head')
        make_head(head, 80)
        gc.freeze()
        if not args.skip_node:
            log('node')
            variants = {GREEDY: {'selection': GREEDY}, NMS: {'selection': NMS},
                        MERGE: {'selection': MERGE},
                        'em+merge': {'selection': MERGE, 'em_head_path': head},
                        f'auto, {args.node_budget_ms:g} ms': {
                            'selection': 'auto', 'latency_budget_ms': args.node_budget_ms}}
            report['node'] = bench_node(variants, 8 if quick else args.node_messages,
                                        args.seed, log,
                                        0.0 if quick else args.node_pause_ms / 1000.0)
            report['node_pause_ms'] = 0.0 if quick else args.node_pause_ms
        if args.worst_case:
            log('worst case within the limits')
            report['worst_case'] = bench_worst_case(1 if quick else 3, args.seed, log)
        if not args.skip_pipeline:
            log('pipeline')
            rates = (10.0,) if quick else tuple(args.rates)
            budget_run = None if quick else {
                'rate_hz': 20.0, 'seconds': args.sweep_seconds,
                'parameters': {'selection': 'auto', 'latency_budget_ms': args.budget_ms}}
            report['pipeline'] = bench_pipeline(
                rates, 1.0 if quick else args.first_seconds,
                1.0 if quick else args.sweep_seconds, args.seed, head, budget_run, log,
                None if quick or not args.sustain_seconds else (args.sustain_hz,
                                                                args.sustain_seconds),
                {name: value for name, value in (('input_queue_depth', args.input_queue_depth),
                                                 ('qos_depth', args.output_depth))
                 if value is not None})
    report['load_average_end'] = list(os.getloadavg())
    report['seconds'] = time.perf_counter() - started
    text = format_tables(report)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, 'w', encoding='utf-8') as stream:
            json.dump(report | {'table': text}, stream, indent=2)
        print(f'\nwrote {args.out} ({report["seconds"]:.0f} s)')
    return 0


def add_bench_command(sub) -> None:
    """Register ``bench`` on the ``wta_pruner`` subcommand parser ``sub``."""
    parser = sub.add_parser(
        'bench', help='time the kernels, the node and a loopback pipeline; write JSON',
        description='Kernels against per-agent implementations and a memory copy, the '
        'node against the bare ROS cost of the same message, and the installed node in a '
        'loopback pipeline at rising rates. One run, so ratios are comparable.')
    parser.add_argument('--quick', action='store_true',
                        help='a few small cases and a short pipeline: checks that it runs')
    parser.add_argument('--out', default='out/bench/bench.json', help='JSON file to write')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--agents', type=int, nargs='+', default=[1, 16, 64, 256],
                        help='agent counts N of the kernel part')
    parser.add_argument('--steps', type=int, nargs='+', default=[12, 80],
                        help='forecast steps T of the kernel part')
    parser.add_argument('--node-messages', type=int, default=100,
                        help='messages per node variant')
    parser.add_argument('--node-pause-ms', type=float, default=50.0,
                        help='idle before each timed message of the node part, as at 20 Hz')
    parser.add_argument('--rates', type=float, nargs='+',
                        default=[10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 100.0],
                        help='pipeline rates, Hz: the first, then up to the first drop')
    parser.add_argument('--first-seconds', type=float, default=10.0,
                        help='seconds at the first rate')
    parser.add_argument('--sweep-seconds', type=float, default=5.0,
                        help='seconds at each further rate')
    parser.add_argument('--sustain-hz', type=float, default=20.0,
                        help='rate of the long pipeline run, after the sweep')
    parser.add_argument('--sustain-seconds', type=float, default=60.0,
                        help='seconds of the long pipeline run; 0: none')
    parser.add_argument('--input-queue-depth', type=int, default=None,
                        help="the pipeline node's input_queue_depth (default: the node's)")
    parser.add_argument('--output-depth', type=int, default=None,
                        help="the pipeline node's qos_depth, its outputs' (default: the node's)")
    parser.add_argument('--budget-ms', type=float, default=30.0,
                        help='latency_budget_ms of the pipeline auto run at 20 Hz')
    parser.add_argument('--node-budget-ms', type=float, default=15.0,
                        help='latency_budget_ms of the node part auto variant')
    parser.add_argument('--transport', choices=('default', 'large-shm'), default='default',
                        help='DDS transport: Fast DDS defaults, or config/fastdds_shm_large.xml '
                        '(shared memory only, 64 MB segment) for this process and the node')
    parser.add_argument('--worst-case', action='store_true',
                        help='also time the worst message the default limits accept')
    parser.add_argument('--skip-kernels', action='store_true', help='no kernel part')
    parser.add_argument('--skip-node', action='store_true', help='no node part')
    parser.add_argument('--skip-pipeline', action='store_true', help='no pipeline part')
    parser.set_defaults(func=run_bench)

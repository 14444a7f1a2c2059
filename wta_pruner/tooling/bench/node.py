"""The node part: the node's processing per message beside the bare ROS cost of it."""

import time

import numpy as np

from wta_pruner.pruner.methods import GREEDY, MERGE, NMS
from wta_pruner.tooling.bench.kernels import _time_once
from wta_pruner.tooling.bench.settings import NUM_KEPT, STEP_S
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner.tooling.synthetic import synthetic_forecasts


def bare_ros_cost(data: bytes, num_modes: int = NUM_KEPT) -> None:
    """Do what any node must with a message: deserialize, arrays, output built, serialized."""
    from rclpy.serialization import deserialize_message, serialize_message
    from wta_pruner.ros.conversions import agent_forecast_from_offsets, float32_values
    from wta_pruner_msgs.msg import ForecastArray
    msg = deserialize_message(data, ForecastArray)
    agents = []
    for agent in msg.agents:
        shape = (agent.num_modes, agent.num_steps)
        offsets = float32_values(agent.offsets).reshape(shape + (2,))
        covariances = float32_values(agent.covariances).reshape(shape + (3,))
        probabilities = float32_values(agent.probabilities)
        agents.append(agent_forecast_from_offsets(
            agent.agent_id, agent.agent_type, agent.current_pose, agent.time_step,
            offsets[:num_modes], probabilities[:num_modes], covariances[:num_modes]))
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
    from wta_pruner.ros.node import WtaPrunerNode
    from wta_pruner.ros.parameters import defaults
    limits = defaults()
    num_agents, num_modes = limits['max_agents'], limits['max_input_modes']
    num_steps = limits['max_mode_steps'] // num_modes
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

"""The node over real DDS on loopback: replay round trip, parameters, bad input, markers."""

import contextlib
import time

from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray
from node_helpers import publish_and_receive, replay
import numpy as np
import pytest
from rclpy.duration import Duration as RclpyDuration
from rclpy.parameter import Parameter
from visualization_msgs.msg import Marker, MarkerArray

from wta_pruner.ros.conversions import (agent_forecast, float32_field, float32_values,
                                        forecast_frame_to_msg, pose_from_xy_heading)
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC
from wta_pruner.ros.node import WtaPrunerNode
from wta_pruner.tooling.log_data import read_forecasts
from wta_pruner.tooling.mcap_log import LogReader
from wta_pruner.tooling.processes import start_node, stop_node
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import simulate, SimulationConfig
from wta_pruner_msgs.msg import ForecastArray

SMALL = SimulationConfig(seed=2, duration_s=10.0)


def test_replayed_log_gives_one_output_per_input_in_order(tmp_path, ros, installed_executable):
    log = str(tmp_path / 'in.mcap')
    write_simulated_log(log, SMALL)
    inputs = [msg for _, msg in read_forecasts(LogReader(log))]
    # Depth 10: a stall of the loaded CI machine must not turn into a keep-last drop;
    # the exact one-output-per-input count below is what this test is about.
    node = start_node({'selection': 'nms', 'num_modes': '5', 'qos_depth': '10',
                       'input_queue_depth': '10'},
                      executable=installed_executable('wta_pruner_node'))
    try:
        outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
        ros.wait_for_publishers()
        replayed = replay(installed_executable, log, '--topics', DEFAULT_INPUT_TOPIC)
        assert f'{len(inputs):8d}  {DEFAULT_INPUT_TOPIC}' in replayed
        ros.wait_for(lambda: len(outputs) >= len(inputs), what='all outputs')
        time.sleep(0.3)
    finally:
        log_text = stop_node(node)
    assert len(outputs) == len(inputs), log_text
    for source, result in zip(inputs, outputs):
        assert result.header == source.header
        assert result.selection == 'nms(2.5 m)'
        assert [a.agent_id for a in result.agents] == [a.agent_id for a in source.agents]
        for agent in result.agents:
            assert agent.num_modes == 5 and len(agent.probabilities) == 5
            assert len(agent.offsets) == 5 * agent.num_steps * 2
            assert len(agent.covariances) == 5 * agent.num_steps * 3
            probabilities = float32_values(agent.probabilities)
            assert probabilities.sum() == pytest.approx(1.0, abs=1e-5)
            assert np.all(np.diff(probabilities) <= 0)


def test_runtime_parameter_changes_apply_to_the_next_message(ros, ros_context):
    pruner = ros.add_node(WtaPrunerNode(context=ros_context))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    publisher = ros.pruner_input_publisher()
    msg = forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map')

    first = publish_and_receive(ros, publisher, outputs, msg)
    assert first.agents[0].num_modes == 6 and first.selection.startswith('merge(')

    results = ros.set_parameters({'num_modes': 3, 'selection': 'greedy'})
    assert all(r.successful for r in results)
    second = publish_and_receive(ros, publisher, outputs, msg)
    assert second.agents[0].num_modes == 3 and second.selection == 'greedy'
    np.testing.assert_allclose(
        float32_values(second.agents[0].probabilities),
        np.sort(float32_values(msg.agents[0].probabilities))[::-1][:3]
        / np.sort(float32_values(msg.agents[0].probabilities))[::-1][:3].sum(), rtol=1e-5)

    refused = {
        'selection': 'top5', 'num_modes': 0, 'nms_distance_m': -1.0, 'qos_depth': 5,
    }
    for name, value in refused.items():
        (result,) = ros.set_parameters({name: value})
        assert not result.successful, name
        assert result.reason, name
    (result,) = ros.set_parameters({'selection': 'top5'})
    assert 'greedy, nms, merge' in result.reason
    assert pruner.config.num_modes == 3 and pruner.config.selection == 'greedy'


def bad_input_message():
    rng = np.random.default_rng(0)
    good = rng.normal(size=(8, 4, 2)).astype(np.float32)
    weights = np.linspace(1, 2, 8).astype(np.float32)
    time_step = Duration(sec=0, nanosec=100_000_000)
    pose = pose_from_xy_heading(0, 0, 0)

    def agent(agent_id, positions=good, probabilities=weights, **fields):
        msg = agent_forecast(agent_id, 1, pose, time_step, positions, probabilities)
        for name, value in fields.items():
            setattr(msg, name, value)
        return msg

    nan_positions = good.copy()
    nan_positions[3, 2, 0] = np.nan
    agents = [
        agent('good'),
        agent('nan', positions=nan_positions),
        agent('short', positions=good[:, :3], num_steps=4),
        agent('negative', probabilities=weights * np.r_[-1, np.ones(7)].astype(np.float32)),
        agent('nanprob', probabilities=np.r_[np.nan, weights[1:]].astype(np.float32)),
        agent('zero_k', num_modes=0),
        agent('zero_t', num_steps=0),
        agent('good'),  # duplicate id
        agent('badcov', covariances=float32_field(np.zeros(8 * 4 * 3))),
        agent('uniform', probabilities=np.zeros(8, np.float32)),
        agent('inf', positions=np.where(good > 1.5, np.inf, good)),
    ]
    msg = ForecastArray(agents=agents)
    msg.header.frame_id = 'map'
    msg.header.stamp.sec = 42
    return msg


def test_bad_agents_are_dropped_counted_and_logged(ros, installed_executable):
    node = start_node({'selection': 'greedy', 'num_modes': '3', 'diagnostics_period_s': '0.2'},
                      executable=installed_executable('wta_pruner_node'))
    try:
        outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
        diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
        publisher = ros.pruner_input_publisher(what='the node')
        ros.wait_for_publishers()
        output = publish_and_receive(ros, publisher, outputs, bad_input_message())

        def counted():
            values = ros.diagnostic_values(diagnostics)
            return values.get('agents_rejected') == '9' and values
        ros.wait_for(counted, what='diagnostics with the rejections')
        values = counted()
    finally:
        log_text = stop_node(node)
    assert [a.agent_id for a in output.agents] == ['good', 'uniform']
    np.testing.assert_allclose(float32_values(output.agents[1].probabilities), 1 / 3)
    assert output.header.stamp.sec == 42
    expected = {'non_finite_positions': 2, 'positions_length_mismatch': 1,
                'invalid_probabilities': 2, 'zero_modes': 1, 'zero_steps': 1,
                'duplicate_agent_id': 1, 'invalid_covariances': 1}
    for reason, count in expected.items():
        assert values[f'rejected_{reason}'] == str(count), reason
    assert values['messages_published'] == '1'
    assert any(s.level == s.WARN for d in diagnostics for s in d.status)
    assert 'dropped 9 of 11 agents' in log_text
    assert 'offsets (positions) contain NaN or infinity' in log_text


def test_markers_are_line_strips_shaded_by_probability(ros, ros_context):
    ros.add_node(WtaPrunerNode(context=ros_context))
    markers = ros.collect(MarkerArray, '/wta_pruner/output/markers')
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    publisher = ros.pruner_input_publisher()
    ros.wait_for_publishers()
    msg = forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map')
    publish_and_receive(ros, publisher, outputs, msg)
    ros.wait_for(lambda: markers, what='markers')
    array = markers[-1].markers
    assert array[0].action == Marker.DELETEALL
    strips = array[1:]
    assert len(strips) == 6 * len(msg.agents)
    assert all(m.type == Marker.LINE_STRIP and m.header.frame_id == 'map' for m in strips)
    first_agent = [m for m in strips if m.ns == msg.agents[0].agent_id]
    assert [m.id for m in first_agent] == list(range(6))
    alphas = [m.color.a for m in first_agent]
    assert alphas == sorted(alphas, reverse=True) and alphas[0] == pytest.approx(1.0)
    assert len(first_agent[0].points) == msg.agents[0].num_steps + 1


@contextlib.contextmanager
def hand_spun_node(context, input_queue_depth):
    """Yield a greedy pruner and its executor, spun only by the test: inputs queue up."""
    from rclpy.executors import SingleThreadedExecutor
    node = WtaPrunerNode(context=context, parameter_overrides=[
        Parameter('input_queue_depth', value=input_queue_depth),
        Parameter('selection', value='greedy')])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()


def test_inputs_overwritten_in_the_input_queue_are_counted(ros, ros_context):
    with hand_spun_node(ros_context, input_queue_depth=2) as (node, executor):
        publisher = ros.pruner_input_publisher(depth=10)
        msg = forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map')

        def deliver(count):
            for _ in range(count):
                publisher.publish(msg)
            # Acknowledged: in the node's input queue (keep-last 2), not yet taken.
            assert publisher.wait_for_all_acked(RclpyDuration(seconds=10))
            for _ in range(count + 1):
                executor.spin_once(timeout_sec=0.2)
        deliver(1)
        assert node.message_counts() == {'received': 1, 'skipped': 0, 'malformed': 0,
                                         'published': 1}
        deliver(5)  # the queue keeps the last 2 of 5: 3 never reach the node
        assert node.message_counts() == {'received': 3, 'skipped': 3, 'malformed': 0,
                                         'published': 3}
        deliver(2)
        assert node.message_counts()['skipped'] == 3


def test_a_second_publisher_does_not_count_as_skipped_inputs(ros, ros_context):
    from wta_pruner.ros.interfaces import forecast_qos
    msg = forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map')
    with hand_spun_node(ros_context, input_queue_depth=50) as (node, executor):
        def spin_until(predicate):
            ros.wait_for(lambda: executor.spin_once(timeout_sec=0.05) or predicate(),
                         what='the node')
        first = ros.pruner_input_publisher(depth=50)
        for _ in range(5):  # sequence numbers 1..5
            first.publish(msg)
        spin_until(lambda: node.message_counts()['received'] == 5)
        second = ros.node.create_publisher(ForecastArray, DEFAULT_INPUT_TOPIC,
                                           forecast_qos(50))
        spin_until(lambda: node.count_publishers(DEFAULT_INPUT_TOPIC) == 2)
        first.publish(msg)  # 6
        second.publish(msg)  # its own 1
        spin_until(lambda: node.message_counts()['received'] == 7)
        ros.node.destroy_publisher(second)
        spin_until(lambda: node.count_publishers(DEFAULT_INPUT_TOPIC) == 1)
        for _ in range(3):  # the first's 7, 8, 9 after the second's 1: no gap is a loss
            first.publish(msg)
        spin_until(lambda: node.message_counts()['received'] == 10)
        assert node.message_counts()['skipped'] == 0


def test_a_message_that_does_not_deserialize_is_counted_not_fatal(ros, ros_context):
    from rclpy.serialization import serialize_message
    ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('diagnostics_period_s', value=0.2)]))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    publisher = ros.pruner_input_publisher()
    ros.wait_for_publishers()
    valid = serialize_message(forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map'))
    publisher.publish(valid[:40])  # cut inside the first agent: not a ForecastArray
    time.sleep(0.3)
    publish_and_receive(ros, publisher, outputs, forecast_frame_to_msg(
        simulate(SMALL).forecasts[3], 'map'))
    assert len(outputs) == 1

    def counted():
        values = ros.diagnostic_values(diagnostics)
        return values.get('messages_malformed') == '1' and values.get('messages_published') == '1'
    ros.wait_for(counted, what='the malformed message on diagnostics')


def test_a_publisher_with_incompatible_qos_is_warned_about_while_it_stays(ros, ros_context):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    node = ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('diagnostics_period_s', value=0.1)]))
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    ros.wait_for_publishers()
    best_effort = ros.node.create_publisher(ForecastArray, DEFAULT_INPUT_TOPIC, QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    ros.wait_for(lambda: node.count_publishers(DEFAULT_INPUT_TOPIC) == 1,
                 what='the best-effort publisher in the graph')

    def last_status():
        return diagnostics[-1].status[0] if diagnostics else None

    def warned():
        status = last_status()
        values = {kv.key: kv.value for kv in status.values} if status else {}
        return (values.get('input_qos_incompatible') == '1' and status.level == status.WARN
                and '1 input publishers with incompatible QoS' in status.message)
    ros.wait_for(warned, what='WARN for the incompatible publisher')
    # Still there several reports later: still WARN, still counted once.
    time.sleep(0.5)
    ros.wait_for(warned, what='WARN while the publisher stays')
    best_effort.publish(forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map'))
    time.sleep(0.3)
    assert node.message_counts()['received'] == 0  # it delivers nothing: why it is a WARN
    ros.node.destroy_publisher(best_effort)
    ros.wait_for(lambda: last_status() is not None and last_status().level == last_status().OK,
                 what='OK once the publisher is gone')


def test_diagnostics_warn_then_error_while_input_gives_no_output(ros, ros_context):
    # Every input dropped: WARN from the first report naming the reason counted most,
    # ERROR after diagnostics_error_periods reports in a row, OK with the first output.
    from rclpy.serialization import serialize_message
    ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('diagnostics_period_s', value=0.1),
        Parameter('diagnostics_error_periods', value=3)]))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    publisher = ros.pruner_input_publisher(depth=10)
    ros.wait_for_publishers()

    def statuses():
        return [s for d in list(diagnostics) for s in d.status]

    def values(status):
        return {kv.key: kv.value for kv in status.values}
    ros.wait_for(lambda: statuses(), what='a report before any input')
    idle = statuses()[-1]
    assert idle.level == idle.OK and idle.message.startswith('waiting for input')
    assert values(idle)['lifecycle_state'] == 'unmanaged'

    valid = forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'map')
    long_frame = forecast_frame_to_msg(simulate(SMALL).forecasts[3], 'x' * 5000)
    bytes_in = serialize_message(valid)
    rng = np.random.default_rng(3)
    bad = [bytes_in[:40], bytes_in[:len(bytes_in) // 2], rng.bytes(300)]

    def feed_until(predicate, what, messages):
        deadline = time.monotonic() + 20.0
        while not predicate():
            assert time.monotonic() < deadline, f'timed out waiting for {what}'
            for message in messages:
                publisher.publish(message)
            time.sleep(0.03)
    seen = len(statuses())
    feed_until(lambda: any(s.level == s.ERROR for s in statuses()[seen:]), 'ERROR', bad)
    reports = statuses()[seen:]
    first = next(s for s in reports if s.level != s.OK)
    assert first.level == first.WARN, [(s.level, s.message) for s in reports]
    assert first.message.startswith('no output from ') and (
        'the most counted reason: malformed (not the input type)') in first.message
    error = next(s for s in reports if s.level == s.ERROR)
    assert '(3 report(s) in a row)' in error.message and values(error)[
        'reports_without_output'] == '3'
    assert outputs == []
    # Named by what is counted most often: long frame ids now outnumber the rest.
    seen = len(statuses())
    feed_until(lambda: any('header.frame_id too long' in s.message
                           for s in statuses()[seen:]), 'the frame_id reason',
               [serialize_message(long_frame)] * 4 + bad[:1])
    assert all(s.level == s.ERROR for s in statuses()[seen + 1:])
    # The first output: OK at the next report.
    publisher.publish(valid)
    ros.wait_for(lambda: outputs, what='an output')
    seen = len(statuses())
    ros.wait_for(lambda: len(statuses()) > seen + 1, what='two reports after the output')
    after = statuses()[seen + 1]
    assert after.level == after.OK and values(after)['reports_without_output'] == '0'
    assert after.message.startswith('waiting for input'), after.message
    # Output beside malformed input in one report: WARN, the drops counted.
    seen = len(statuses())
    feed_until(lambda: any('input messages dropped (malformed' in s.message
                           for s in statuses()[seen:]), 'a WARN beside output',
               [bytes_in, bad[0]])
    mixed = next(s for s in statuses()[seen:] if 'input messages dropped' in s.message)
    assert mixed.level == mixed.WARN and not mixed.message.startswith('no output')

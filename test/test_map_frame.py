"""Exact at any map coordinate; time steps, ids and frame ids checked by the node."""

from builtin_interfaces.msg import Duration
from node_helpers import assert_planner_ready
import numpy as np
import pytest

from test_robustness import random_head
from wta_pruner.pruner.pipeline import PruningConfig
from wta_pruner.pruner.validation import (MAX_AGENT_ID_BYTES, MAX_FRAME_ID_BYTES, MAX_TIME_STEP_S,
                                          time_step_seconds, valid_time_steps)
from wta_pruner.ros.conversions import float32_values, forecast_positions, pose_values
from wta_pruner.ros.forecast_cdr import decode_forecast_array
from wta_pruner.ros.pruning import CdrOutput, prune_forecast_array
from wta_pruner.tooling.simulated_log import forecast_message

STEPS = 12
ORIGINS = (0.0, 1e5, 1e7)


def shifted(msg, origin: float):
    """Move every agent of ``msg`` by ``origin`` metres in x and -y; return it."""
    for agent in msg.agents:
        agent.current_pose.position.x += origin
        agent.current_pose.position.y -= origin  # a southern hemisphere, too
    return msg


def offsets_of(agent) -> np.ndarray:
    return float32_values(agent.offsets).reshape(agent.num_modes, agent.num_steps, 2)


@pytest.mark.parametrize('selection', ['greedy', 'nms', 'merge'])
def test_picks_confidences_and_kept_offsets_do_not_depend_on_the_map_origin(selection):
    from rclpy.serialization import serialize_message
    outputs = []
    for origin in ORIGINS:
        msg = shifted(forecast_message(6, STEPS, seed=4), origin)
        decoded = decode_forecast_array(serialize_message(msg))
        result = prune_forecast_array(decoded, PruningConfig(selection=selection,
                                                             num_modes=5), output=CdrOutput)
        assert result.rejections == []
        outputs.append((msg, result.output))
    reference = outputs[0][1]
    for msg, output in outputs:
        for source, agent, first in zip(msg.agents, output.agents, reference.agents):
            # The same bytes of offsets and probabilities wherever the agents are.
            assert agent.offsets.tobytes() == first.offsets.tobytes()
            assert agent.probabilities.tobytes() == first.probabilities.tobytes()
            assert pose_values(agent.current_pose) == pose_values(source.current_pose)
            if selection != 'merge':  # kept input modes come out as they went in
                modes = offsets_of(source).reshape(source.num_modes, -1)
                for mode in agent.offsets.reshape(agent.num_modes, -1):
                    assert (modes.view(np.uint32) == mode.view(np.uint32)).all(axis=1).any()


def test_the_node_with_a_head_gives_the_same_answer_at_every_origin(captured, tmp_path):
    random_head(tmp_path / 'head')
    node = captured(em_head_path=str(tmp_path / 'head'), selection='nms', num_modes=5)
    answers = [node.prune(shifted(forecast_message(5, STEPS, seed=7), origin))
               for origin in ORIGINS]
    assert all(answer.selection.startswith('em+nms') for answer in answers)
    for answer in answers:
        assert_planner_ready(answer)
        for agent, first in zip(answer.agents, answers[0].agents):
            assert bytes(agent.offsets) == bytes(first.offsets)
            assert bytes(agent.probabilities) == bytes(first.probabilities)
    # Positions read back at 1e7 m: the float64 pose plus the float32 offsets.
    far = answers[-1].agents[0]
    assert np.abs(forecast_positions(far)[..., 0] - 1e7).max() < 1000.0


def test_time_steps_must_be_positive_normalised_and_sane():
    assert time_step_seconds(0, 100_000_000) == pytest.approx(0.1)
    assert np.isnan(time_step_seconds(0, 4_000_000_000))
    assert np.isnan(time_step_seconds(1, 1_000_000_000))
    steps = np.array([0.1, 0.0, -1.0, MAX_TIME_STEP_S, MAX_TIME_STEP_S + 1, 2.0 ** 31 - 1,
                      np.nan, np.inf])
    np.testing.assert_array_equal(valid_time_steps(steps),
                                  [True, False, False, True, False, False, False, False])


def test_the_node_rejects_bad_time_steps_long_ids_and_long_frame_ids(captured):
    node = captured(selection='nms', num_modes=3)
    msg = forecast_message(7, STEPS, seed=2)
    bad_steps = [(-1, 0), (0, 0), (0, 4_000_000_000), (2 ** 31 - 1, 0)]
    for agent, (sec, nanosec) in zip(msg.agents, bad_steps):
        agent.time_step = Duration(sec=sec, nanosec=nanosec)  # the agents shared one
    msg.agents[4].agent_id = 'x' * (MAX_AGENT_ID_BYTES + 1)
    msg.agents[5].agent_id = 'é' * (MAX_AGENT_ID_BYTES // 2 + 1)  # 2 bytes each in UTF-8
    output = node.prune(msg)
    values = node.diagnostics()
    assert [a.agent_id for a in output.agents] == ['agent_6'], values
    assert values['rejected_invalid_time_step'] == '4'
    assert values['rejected_agent_id_too_long'] == '2'
    # No modes and no time step (a PredictedObject without paths): zero_modes, first.
    empty = forecast_message(2, STEPS, seed=2)
    empty.agents[0].num_modes, empty.agents[0].time_step = 0, Duration(sec=0, nanosec=0)
    empty.agents[0].offsets = empty.agents[0].offsets[:0]
    empty.agents[0].probabilities = empty.agents[0].probabilities[:0]
    empty.agents[0].covariances = empty.agents[0].covariances[:0]
    assert [a.agent_id for a in node.prune(empty).agents] == ['agent_1']
    assert node.diagnostics()['rejected_zero_modes'] == '1'
    # An id at the limit is fine.
    msg = forecast_message(1, STEPS, seed=2)
    msg.agents[0].agent_id = 'y' * MAX_AGENT_ID_BYTES
    assert len(node.prune(msg).agents) == 1
    # A frame_id beyond the limit: the message is malformed, counted, not published.
    from rclpy.serialization import serialize_message
    msg.header.frame_id = 'm' * (MAX_FRAME_ID_BYTES + 1)
    published = len(node.published)
    node.node.process_serialized(serialize_message(msg))
    assert len(node.published) == published
    assert node.diagnostics()['messages_malformed'] == '1'


def test_markers_stay_the_size_of_the_output_whatever_the_strings():
    """The probe's 1 MB frame_id gave 404 MB of markers; ids and frame ids are bounded now."""
    from rclpy.serialization import serialize_message
    from wta_pruner.ros.interfaces import INTERFACES
    msg = forecast_message(64, STEPS, seed=5)
    msg.header.frame_id = 'f' * MAX_FRAME_ID_BYTES
    for index, agent in enumerate(msg.agents):
        agent.agent_id = f'{index:03d}' + 'a' * (MAX_AGENT_ID_BYTES - 3)
    interface = INTERFACES['forecast_array']
    result = prune_forecast_array(interface.decode(serialize_message(msg), None),
                                  PruningConfig(selection='nms', num_modes=6),
                                  output=interface.output_builder())
    assert len(result.output.agents) == 64
    drawn = interface.draw(result.output)
    # Per marker: the header and namespace (<= 512 bytes of strings), T + 1 points of 24
    # bytes and some 200 bytes of fixed fields; 64 x 6 of them and one DELETEALL.
    bound = (64 * 6 + 1) * (2 * 256 + (STEPS + 1) * 24 + 300)
    assert len(drawn) < bound
    from visualization_msgs.msg import MarkerArray
    from rclpy.serialization import deserialize_message
    markers = deserialize_message(drawn, MarkerArray).markers
    assert len(markers) == 1 + 64 * 6
    assert {m.header.frame_id for m in markers} == {msg.header.frame_id}

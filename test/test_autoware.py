"""PredictedObjects in and out: the conversions both ways, bounds, and a live planner."""

import time

from node_helpers import CapturedNode, replay
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.pruner.pipeline import PruningConfig
from wta_pruner.ros import autoware
from wta_pruner.ros.conversions import float32_values, heading_of
from wta_pruner.ros.predicted_objects_cdr import agent_id_to_uuid_bytes, LABEL_TO_AGENT_TYPE
from wta_pruner.ros.pruning import CdrOutput, MessageOutput, prune_forecast_array
from wta_pruner.tooling.mcap_log import LogWriter
from wta_pruner.tooling.processes import start_node, stop_node
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner_msgs.msg import ForecastArray

if not autoware.available():  # tools/dev.sh test builds the fixture package
    pytest.skip('autoware_perception_msgs is not built (run tools/dev.sh test)',
                allow_module_level=True)

from autoware_perception_msgs.msg import (ObjectClassification,  # noqa: E402, I100
                                          PredictedObjects)

MODES, STEPS = 8, 5


def predicted_objects(count=3, modes=MODES, steps=STEPS, seed=0) -> PredictedObjects:
    """Build PredictedObjects with every field set to something recognisable."""
    rng = np.random.default_rng(seed)
    source = forecast_message(count, steps, seed=seed, stamp_ns=1_234_000_000_567)
    for agent in source.agents:
        agent.num_modes = modes
        agent.offsets = agent.offsets[:modes * steps * 2]
        agent.probabilities = agent.probabilities[:modes]
        agent.covariances = agent.covariances[:0]
        agent.current_pose.position.z = float(rng.normal())
    built = autoware.to_message(prune_forecast_array(
        source, PruningConfig(selection='greedy', num_modes=modes),
        output=autoware.AutowareOutput()).output)
    for index, obj in enumerate(built.objects):
        obj.object_id.uuid = list(rng.integers(0, 256, 16, dtype=np.uint8).tobytes())
        obj.existence_probability = 0.5 + 0.1 * index
        obj.classification = [ObjectClassification(label=7, probability=0.3),
                              ObjectClassification(label=index + 1, probability=0.6)]
        obj.shape.type = 1
        obj.shape.dimensions.x, obj.shape.dimensions.z = 0.6 + index, 1.7
        kinematics = obj.kinematics
        kinematics.initial_pose_with_covariance.covariance = rng.normal(size=36).tolist()
        kinematics.initial_twist_with_covariance.twist.linear.x = 3.0 + index
        kinematics.initial_twist_with_covariance.covariance = rng.normal(size=36).tolist()
        kinematics.initial_acceleration_with_covariance.accel.angular.z = -0.1 * index
        for path in kinematics.predicted_paths:
            path.confidence = float(rng.uniform(0.01, 0.9))  # need not sum to 1
            for pose in path.path:
                pose.position.z = float(rng.normal())
                pose.orientation.x = float(rng.normal())  # anything, carried as it is
    built.header.frame_id = 'map'
    return deserialize_message(serialize_message(built), PredictedObjects)  # float32 fields


def test_predicted_objects_round_trip_every_field_when_nothing_is_pruned():
    msg = predicted_objects()
    out = autoware.to_message(prune_forecast_array(
        autoware.read_message(msg), PruningConfig(selection='nms', num_modes=MODES),
        output=autoware.AutowareOutput()).output)
    assert out.header == msg.header and len(out.objects) == len(msg.objects)
    for sent, got in zip(msg.objects, out.objects):
        assert got.object_id == sent.object_id
        assert got.existence_probability == sent.existence_probability
        assert got.classification == sent.classification
        assert got.shape == sent.shape
        for name in ('initial_pose_with_covariance', 'initial_twist_with_covariance',
                     'initial_acceleration_with_covariance'):
            assert getattr(got.kinematics, name) == getattr(sent.kinematics, name), name
        confidences = np.array([p.confidence for p in sent.kinematics.predicted_paths])
        order = np.argsort(-confidences, kind='stable')
        assert len(got.kinematics.predicted_paths) == MODES
        for rank, mode in enumerate(order):
            path = got.kinematics.predicted_paths[rank]
            source = sent.kinematics.predicted_paths[mode]
            assert path.path == source.path  # positions, z and orientations exactly
            assert path.time_step == source.time_step
            assert path.confidence == pytest.approx(confidences[mode] / confidences.sum(),
                                                    rel=1e-6)


def test_the_agents_read_from_predicted_objects_carry_their_fields():
    msg = predicted_objects()
    decoded = autoware.read_message(msg)
    batch = decoded.agent_batch()
    for index, obj in enumerate(msg.objects):
        assert batch.agent_ids[index] == bytes(obj.object_id.uuid).hex()
        assert agent_id_to_uuid_bytes(batch.agent_ids[index]) == bytes(obj.object_id.uuid)
        label = obj.classification[1].label  # the more probable one
        assert batch.agent_types[index] == LABEL_TO_AGENT_TYPE.get(label, 0)
        pose = obj.kinematics.initial_pose_with_covariance.pose
        assert decoded.agents[index].current_pose == (
            (pose.position.x, pose.position.y, pose.position.z),
            (pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w))
        assert (batch.num_modes[index], batch.num_steps[index]) == (MODES, STEPS)
        paths = obj.kinematics.predicted_paths
        np.testing.assert_array_equal(  # offsets from the initial pose, in float64
            batch.positions[index].reshape(MODES, STEPS, 2),
            np.array([[(p.position.x, p.position.y) for p in path.path] for path in paths])
            - (pose.position.x, pose.position.y))
        np.testing.assert_array_equal(batch.probabilities[index],
                                      np.array([p.confidence for p in paths], np.float32))
        assert decoded.agents[index].time_step == (paths[0].time_step.sec,
                                                   paths[0].time_step.nanosec)
        assert batch.covariances[index].size == 0
    # Paths of different lengths, even when the poses add up to K * T: rejected.
    paths = msg.objects[1].kinematics.predicted_paths
    paths[2].path.pop()
    paths[3].path.append(paths[3].path[-1])
    # A NaN among what is carried through as it came (a pose's z, the twist): rejected.
    msg.objects[0].kinematics.predicted_paths[0].path[1].position.z = float('nan')
    msg.objects[2].kinematics.initial_twist_with_covariance.twist.angular.z = float('inf')
    result = prune_forecast_array(autoware.read_message(msg), PruningConfig(num_modes=3),
                                  output=MessageOutput)
    assert [reason for _, reason in result.rejections] == [
        'non_finite_object', 'ragged_paths', 'non_finite_object']
    assert len(result.output.agents) == len(msg.objects) - 3


def test_a_forecast_array_becomes_predicted_objects_and_back():
    msg = forecast_message(4, STEPS, seed=4, stamp_ns=5_000_000_123)
    msg.agents[0].agent_id = '00112233445566778899aabbccddeeff'
    for agent, agent_type in zip(msg.agents, (0, 1, 2, 3)):
        agent.agent_type = agent_type
    config = PruningConfig(selection='nms', num_modes=3)
    native = prune_forecast_array(msg, config, output=MessageOutput).output
    objects = autoware.to_message(
        prune_forecast_array(msg, config, output=autoware.AutowareOutput()).output)
    assert objects.header == msg.header
    back = deserialize_message(prune_forecast_array(
        autoware.read_message(objects), PruningConfig(selection='greedy', num_modes=3),
        output=CdrOutput).output.data, ForecastArray)
    assert bytes(objects.objects[0].object_id.uuid).hex() == msg.agents[0].agent_id
    assert back.agents[0].agent_id == msg.agents[0].agent_id  # 32 hex digits: both ways
    assert len(back.agents[1].agent_id) == 32  # 'agent_1' is hashed: one way
    # Ids that differ only in case stay different objects.
    assert agent_id_to_uuid_bytes('AB' * 16) != agent_id_to_uuid_bytes('ab' * 16)
    for agent, obj, again, labels in zip(native.agents, objects.objects, back.agents,
                                         (0, 1, 7, 6)):
        assert [(c.label, c.probability) for c in obj.classification] == [(labels, 1.0)]
        assert again.agent_type == agent.agent_type
        assert again.current_pose == agent.current_pose
        assert again.time_step == agent.time_step
        # Offsets from the pose, placed in float64 and taken back: float32 ulps at most.
        np.testing.assert_allclose(float32_values(again.offsets),
                                   float32_values(agent.offsets), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(float32_values(again.probabilities),
                                   float32_values(agent.probabilities), rtol=1e-6)
        assert len(again.covariances) == 0  # PredictedPath has none: lost
        # Kept (NMS) modes: headings from their direction of travel, z of the agent.
        first = obj.kinematics.predicted_paths[0].path
        offsets = float32_values(agent.offsets).reshape(3, STEPS, 2)[0].astype(float)
        start = agent.current_pose.position
        expected = np.arctan2(offsets[0, 1], offsets[0, 0])
        np.testing.assert_array_equal(
            [(p.position.x, p.position.y) for p in first],
            np.array([start.x, start.y]) + offsets)  # placed in float64
        assert heading_of(first[0]) == pytest.approx(expected, abs=1e-6)
        assert all(pose.position.z == start.z for pose in first)


def test_merged_paths_get_their_heading_from_their_direction_of_travel():
    msg = predicted_objects(count=2)
    out = autoware.to_message(prune_forecast_array(
        autoware.read_message(msg), PruningConfig(selection='merge', num_modes=2),
        output=autoware.AutowareOutput()).output)
    for sent, obj in zip(msg.objects, out.objects):
        start = sent.kinematics.initial_pose_with_covariance.pose.position
        for path in obj.kinematics.predicted_paths:
            xy = np.array([[start.x, start.y]] + [[p.position.x, p.position.y]
                                                  for p in path.path])
            delta = np.diff(xy, axis=0)
            np.testing.assert_allclose([heading_of(p) for p in path.path],
                                       np.arctan2(delta[:, 1], delta[:, 0]), atol=1e-5)
            assert all(p.position.z == start.z for p in path.path)
        assert sum(p.confidence for p in obj.kinematics.predicted_paths) == pytest.approx(1.0)


def test_outputs_longer_than_a_bounded_type_are_cut_to_the_bound():
    # The released type is unbounded; the older one had 10 paths of 100 poses.
    from autoware_perception_msgs.msg import PredictedObjectKinematics, PredictedPath
    assert autoware.sequence_bound(PredictedObjectKinematics, 'predicted_paths') is None
    assert autoware.sequence_bound(PredictedPath, 'path') is None
    assert autoware.output_builder().path_bound is None
    output = autoware.AutowareOutput(path_bound=2, pose_bound=3)
    result = prune_forecast_array(autoware.read_message(predicted_objects()),
                                  PruningConfig(selection='greedy', num_modes=4),
                                  output=output)
    objects = autoware.to_message(result.output).objects
    for obj in objects:
        paths = obj.kinematics.predicted_paths
        assert len(paths) == 2 and all(len(p.path) == 3 for p in paths)
        assert sum(p.confidence for p in paths) == pytest.approx(1.0)
        assert paths[0].confidence >= paths[1].confidence
    assert output.truncated == 2 * len(objects)


def test_the_node_refuses_predicted_objects_when_the_package_is_missing(ros_context,
                                                                        monkeypatch):
    from wta_pruner.ros.node import WtaPrunerNode
    from wta_pruner.ros.parameters import ConfigurationError
    monkeypatch.setattr(autoware, 'PredictedObjects', None)
    with pytest.raises(ConfigurationError, match='autoware_perception_msgs is not installed'):
        WtaPrunerNode(context=ros_context, parameter_overrides=[
            Parameter('output_type', value='predicted_objects')])


def test_predicted_objects_through_the_node_with_limits_and_a_head(ros_context):
    node = CapturedNode(ros_context, input_type='predicted_objects',
                        output_type='predicted_objects', num_modes=3, max_agents=2)
    try:
        node.node.process_serialized(serialize_message(predicted_objects(count=3)))
        out = deserialize_message(node.published[-1], PredictedObjects)  # published raw
        assert len(out.objects) == 2
        assert all(len(o.kinematics.predicted_paths) == 3 for o in out.objects)
        assert node.diagnostics()['rejected_too_many_agents'] == '1'
        before = node.node.message_counts()['malformed']
        node.node.process_serialized(b'\x00\x01\x00\x00garbage')
        assert node.node.message_counts()['malformed'] == before + 1
    finally:
        node.node.destroy_node()


def test_a_planner_receives_pruned_predicted_objects_from_a_replayed_log(
        ros, tmp_path, installed_executable):
    log = str(tmp_path / 'objects.mcap')
    messages = [predicted_objects(count=4, modes=64, steps=12, seed=seed) for seed in range(6)]
    with LogWriter(log) as writer:
        for index, msg in enumerate(messages):
            stamp = 1_000_000_000 + index * 100_000_000
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 10 ** 9)
            writer.write('/prediction/objects_64', msg, stamp)
    process = start_node({'input_type': 'predicted_objects', 'output_type': 'predicted_objects',
                          'num_modes': '5', 'selection': 'merge', 'qos_depth': '10',
                          'input_queue_depth': '10'},
                         executable=installed_executable('wta_pruner_node'))
    try:
        received = ros.collect(PredictedObjects, '/wta_pruner/output/objects')
        ros.wait_for_publishers()
        replay(installed_executable, log,
               '--remap', '/prediction/objects_64:=/wta_pruner/input/objects')
        ros.wait_for(lambda: len(received) >= len(messages), what='every pruned message')
        time.sleep(0.3)
    finally:
        log_text = stop_node(process)
    assert len(received) == len(messages), log_text
    for sent, got in zip(messages, received):
        assert got.header == sent.header
        assert [o.object_id for o in got.objects] == [o.object_id for o in sent.objects]
        for obj in got.objects:
            paths = obj.kinematics.predicted_paths
            assert len(paths) == 5 and all(len(p.path) == 12 for p in paths)
            confidences = [p.confidence for p in paths]
            assert confidences == sorted(confidences, reverse=True)
            assert sum(confidences) == pytest.approx(1.0, abs=1e-5)

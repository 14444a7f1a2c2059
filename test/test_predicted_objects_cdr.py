"""The PredictedObjects CDR reader and writer, against rclpy's own (de)serialisation."""

import hashlib

from builtin_interfaces.msg import Duration as DurationMsg
from geometry_msgs.msg import Point, Point32, Pose
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from wta_pruner.pruner.pipeline import prune, PruningConfig
from wta_pruner.ros import autoware, forecast_cdr
from wta_pruner.ros import predicted_objects_cdr as objects_cdr
from wta_pruner.ros.forecast_cdr import CdrError, Header as CdrHeader, Time
from wta_pruner.ros.markers import (line_strip_markers, predicted_objects_markers,
                                    probability_colors)
from wta_pruner.ros.predicted_objects_cdr import (AutowareOutput, decode_predicted_objects,
                                                  encode_predicted_objects, KINEMATICS,
                                                  LABEL_TO_AGENT_TYPE, MIN_OBJECT_BYTES, SHAPE,
                                                  START)
from wta_pruner.ros.pruning import prune_forecast_array
from test_forecast_cdr import OTHER_KINDS, write_cdr  # noqa: I100 (a test module)

if not autoware.available():  # tools/dev.sh test builds the fixture package
    pytest.skip('autoware_perception_msgs is not built (run tools/dev.sh test)',
                allow_module_level=True)

from autoware_perception_msgs.msg import (ObjectClassification,  # noqa: E402, I100
                                          PredictedObject, PredictedObjectKinematics,
                                          PredictedObjects, PredictedPath, Shape)


def random_pose(rng, origin=(0.0, 0.0)) -> Pose:
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (
        float(origin[0] + rng.normal(0, 50)), float(origin[1] + rng.normal(0, 50)),
        float(rng.normal()))
    q = pose.orientation
    q.x, q.y, q.z, q.w = (float(v) for v in rng.normal(size=4))
    return pose


def random_object(rng, num_paths=None, num_steps=None, origin=(0.0, 0.0)) -> PredictedObject:
    """Build an object with every field set, of varied sizes: varied alignment."""
    obj = PredictedObject(existence_probability=float(rng.random()))
    obj.object_id.uuid = rng.integers(0, 256, 16, dtype=np.uint8)
    obj.classification = [
        ObjectClassification(label=int(rng.integers(0, 12)), probability=float(rng.random()))
        for _ in range(rng.integers(0, 4))]
    kinematics = obj.kinematics
    kinematics.initial_pose_with_covariance.pose = random_pose(rng, origin)
    for name in ('initial_pose_with_covariance', 'initial_twist_with_covariance',
                 'initial_acceleration_with_covariance'):
        getattr(kinematics, name).covariance = rng.normal(size=36)
    twist = kinematics.initial_twist_with_covariance.twist
    accel = kinematics.initial_acceleration_with_covariance.accel
    for vector in (twist.linear, twist.angular, accel.linear, accel.angular):
        vector.x, vector.y, vector.z = (float(v) for v in rng.normal(size=3))
    num_paths = int(rng.integers(0, 5)) if num_paths is None else num_paths
    num_steps = int(rng.integers(0, 5)) if num_steps is None else num_steps
    step = DurationMsg(sec=int(rng.integers(0, 3)), nanosec=int(rng.integers(0, 10 ** 9)))
    start = kinematics.initial_pose_with_covariance.pose.position
    for _ in range(num_paths):
        path = PredictedPath(confidence=float(rng.random()))
        path.time_step = DurationMsg(sec=step.sec, nanosec=step.nanosec)
        path.path = [random_pose(rng, (start.x, start.y)) for _ in range(num_steps)]
        kinematics.predicted_paths.append(path)
    obj.shape.type = int(rng.integers(0, 3))
    obj.shape.footprint.points = [Point32(x=float(v[0]), y=float(v[1]), z=float(v[2]))
                                  for v in rng.normal(size=(rng.integers(0, 4), 3))]
    obj.shape.dimensions.x, obj.shape.dimensions.y, obj.shape.dimensions.z = (
        float(v) for v in rng.random(3))
    return obj


def random_objects(rng, max_objects=4, **sizes) -> PredictedObjects:
    msg = PredictedObjects()
    msg.header.frame_id = ''.join(rng.choice(list('map_1é'), rng.integers(0, 7)))
    msg.header.stamp.sec = int(rng.integers(-2 ** 31, 2 ** 31))
    msg.header.stamp.nanosec = int(rng.integers(0, 10 ** 9))
    msg.objects = [random_object(rng, **sizes) for _ in range(rng.integers(0, max_objects + 1))]
    return float32_exact(msg)


def float32_exact(msg: PredictedObjects) -> PredictedObjects:
    """Return the message as a subscriber gets it: float32 fields rounded."""
    return deserialize_message(serialize_message(msg), PredictedObjects)


def xy(path) -> np.ndarray:
    return np.array([(p.position.x, p.position.y) for p in path.path], np.float64).reshape(-1, 2)


def expected_agent_type(obj) -> int:
    if not obj.classification:
        return 0
    best = int(np.argmax([c.probability for c in obj.classification]))  # ties: the first
    return LABEL_TO_AGENT_TYPE.get(int(obj.classification[best].label), 0)


def test_the_message_fields_are_the_ones_the_codec_reads_in_order():
    from geometry_msgs.msg import PoseWithCovariance, TwistWithCovariance
    assert PredictedObjects.get_fields_and_field_types() == {
        'header': 'std_msgs/Header',
        'objects': 'sequence<autoware_perception_msgs/PredictedObject>'}
    assert PredictedObject.get_fields_and_field_types() == {
        'object_id': 'unique_identifier_msgs/UUID', 'existence_probability': 'float',
        'classification': 'sequence<autoware_perception_msgs/ObjectClassification>',
        'kinematics': 'autoware_perception_msgs/PredictedObjectKinematics',
        'shape': 'autoware_perception_msgs/Shape'}
    assert ObjectClassification.get_fields_and_field_types() == {'label': 'uint8',
                                                                 'probability': 'float'}
    assert PredictedObjectKinematics.get_fields_and_field_types() == {
        'initial_pose_with_covariance': 'geometry_msgs/PoseWithCovariance',
        'initial_twist_with_covariance': 'geometry_msgs/TwistWithCovariance',
        'initial_acceleration_with_covariance': 'geometry_msgs/AccelWithCovariance',
        'predicted_paths': 'sequence<autoware_perception_msgs/PredictedPath>'}
    assert PredictedPath.get_fields_and_field_types() == {
        'path': 'sequence<geometry_msgs/Pose>', 'time_step': 'builtin_interfaces/Duration',
        'confidence': 'float'}
    assert Shape.get_fields_and_field_types() == {
        'type': 'uint8', 'footprint': 'geometry_msgs/Polygon',
        'dimensions': 'geometry_msgs/Vector3'}
    assert PoseWithCovariance.get_fields_and_field_types() == {
        'pose': 'geometry_msgs/Pose', 'covariance': 'double[36]'}
    assert TwistWithCovariance.get_fields_and_field_types() == {
        'twist': 'geometry_msgs/Twist', 'covariance': 'double[36]'}


def test_decoding_rclpy_bytes_gives_every_object_over_random_messages():
    rng = np.random.default_rng(0)
    for _ in range(80):
        msg = random_objects(rng)
        decoded = decode_predicted_objects(serialize_message(msg))
        assert decoded.header.stamp == (msg.header.stamp.sec, msg.header.stamp.nanosec)
        assert decoded.header.frame_id == msg.header.frame_id
        batch = decoded.agent_batch()
        assert len(batch) == len(msg.objects)
        for index, obj in enumerate(msg.objects):
            paths = obj.kinematics.predicted_paths
            pose = obj.kinematics.initial_pose_with_covariance.pose
            p, q = pose.position, pose.orientation
            assert batch.agent_ids[index] == bytes(obj.object_id.uuid).hex()
            np.testing.assert_array_equal(batch.poses[index], (p.x, p.y, p.z, q.x, q.y, q.z,
                                                               q.w))
            assert batch.num_modes[index] == len(paths)
            assert batch.num_steps[index] == (len(paths[0].path) if paths else 0)
            step = paths[0].time_step if paths else DurationMsg()
            assert batch.step_s[index] == step.sec + 1e-9 * step.nanosec
            assert batch.rejections[index] is None
            assert batch.agent_types[index] == expected_agent_type(obj)
            offsets = np.array([xy(path) - (p.x, p.y) for path in paths]).reshape(-1)
            np.testing.assert_array_equal(batch.positions[index], offsets)  # float64, exact
            assert batch.positions[index].dtype == np.float64
            np.testing.assert_array_equal(batch.probabilities[index],
                                          np.array([path.confidence for path in paths],
                                                   np.float32))
            source = decoded.agents[index]
            assert (source.agent_id, source.num_modes, source.time_step) == (
                batch.agent_ids[index], len(paths), (step.sec, step.nanosec))
            assert source.current_pose == ((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))


def kept_unchanged(decoded, limits=PruningConfig()) -> list:
    """Encode every accepted object with all its paths as they came (an identity output)."""
    output = AutowareOutput()
    batch = decoded.agent_batch()
    objects = []
    for index, reason in enumerate(batch.rejections):
        if reason is None:
            num_modes, num_steps = batch.num_modes[index], batch.num_steps[index]
            objects.append(output.agent(
                decoded.agents[index], batch.positions[index].reshape(num_modes, num_steps, 2),
                batch.probabilities[index], None, np.arange(num_modes)))
    return objects


def test_encoded_bytes_deserialize_in_rclpy_to_the_same_message():
    rng = np.random.default_rng(1)
    for _ in range(80):
        msg = random_objects(rng)
        decoded = decode_predicted_objects(serialize_message(msg))
        data = encode_predicted_objects(decoded.header, kept_unchanged(decoded))
        assert deserialize_message(data, PredictedObjects) == msg


def test_the_encoder_writes_what_rclpy_writes_but_padding():
    # rclpy leaves padding bytes as they were in its buffer; every other byte is equal.
    rng = np.random.default_rng(2)
    for _ in range(20):
        msg = random_objects(rng)
        theirs = serialize_message(msg)
        decoded = decode_predicted_objects(theirs)
        ours = encode_predicted_objects(decoded.header, kept_unchanged(decoded))
        assert len(ours) == len(theirs)
        differ = np.flatnonzero(np.frombuffer(ours, np.uint8) != np.frombuffer(theirs, np.uint8))
        assert all(ours[i] == 0 for i in differ)


def test_ragged_paths_differing_time_steps_and_non_finite_values_are_rejected_by_reason():
    rng = np.random.default_rng(3)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=3, num_steps=4) for _ in range(7)]
    paths = [obj.kinematics.predicted_paths for obj in msg.objects]
    paths[1][2].path.pop()  # ragged, even when the poses add up to K * T
    paths[1][1].path.append(paths[1][1].path[-1])
    paths[2][2].time_step.nanosec += 1  # time steps differ
    paths[3][0].path[2].position.z = float('nan')  # carried through: must be finite
    msg.objects[4].kinematics.initial_twist_with_covariance.covariance[7] = float('inf')
    paths[5][1].path[0].orientation.w = float('-inf')
    paths[6][1].path[3].position.x = float('nan')  # the pipeline's own check
    for existence in (-7.0, 3e38, float('nan')):  # published as it came: a probability
        msg.objects.append(random_object(rng, num_paths=3, num_steps=4))
        msg.objects[-1].existence_probability = existence
    decoded = decode_predicted_objects(serialize_message(msg))
    assert decoded.rejections == [None, 'ragged_paths', 'inconsistent_time_steps',
                                  'non_finite_object', 'non_finite_object',
                                  'non_finite_object', None] + [
                                      'invalid_existence_probability'] * 3
    assert decoded.positions[1].size == decoded.positions[2].size == 0  # never read
    result = prune_forecast_array(decoded, PruningConfig(num_modes=2), output=AutowareOutput())
    assert [reason for _, reason in result.rejections] == [
        'ragged_paths', 'inconsistent_time_steps', 'non_finite_object', 'non_finite_object',
        'non_finite_object', 'non_finite_positions'] + ['invalid_existence_probability'] * 3
    out = deserialize_message(result.output.data, PredictedObjects)
    assert [o.object_id for o in out.objects] == [msg.objects[0].object_id]


def test_limits_act_before_any_pose_is_read():
    rng = np.random.default_rng(4)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=1, num_steps=3), random_object(rng, 1, 3),
                   random_object(rng, 5, 2), random_object(rng, 2, 4), random_object(rng, 1, 1)]
    limits = PruningConfig(max_agents=4, max_input_modes=4, max_mode_steps=7)
    decoded = decode_predicted_objects(serialize_message(msg), limits)
    assert decoded.rejections == [None, None, 'too_many_modes', 'too_many_points',
                                  'too_many_agents']
    assert [p.size for p in decoded.positions] == [6, 6, 0, 0, 0]
    result = prune_forecast_array(decoded, limits, output=AutowareOutput())
    assert [reason for _, reason in result.rejections] == decoded.rejections[2:]
    assert len(deserialize_message(result.output.data, PredictedObjects).objects) == 2


def test_one_object_of_100000_poses_and_10000_objects_are_rejected_from_their_lengths():
    # Built as bytes: rclpy would take seconds to write them from Python objects.
    rng = np.random.default_rng(5)
    template = random_objects(rng, max_objects=0)
    template.objects = [random_object(rng, num_paths=1, num_steps=1)]
    decoded = decode_predicted_objects(serialize_message(template))
    output = AutowareOutput()
    source = decoded.agents[0]
    long = output.agent(source, np.zeros((1, 100_000, 2)), np.ones(1), None)
    data = encode_predicted_objects(decoded.header, [long])
    many = output.agent(source, np.zeros((1, 5, 2)), np.ones(1), None)
    crowd = encode_predicted_objects(decoded.header, [many] * 10_000)
    for swap in (lambda data: data, objects_cdr.swap_byte_order):  # and big-endian
        result = decode_predicted_objects(swap(data))
        assert result.rejections == ['too_many_points'] and result.positions[0].size == 0
        result = decode_predicted_objects(swap(crowd))
        assert result.rejections.count('too_many_agents') == 10_000 - 256
        assert sum(p.size for p in result.positions) == 256 * 5 * 2


def count_offsets(data: bytes) -> dict:
    """Byte offsets of each sequence count of a message with one object of one path."""
    record = decode_predicted_objects(data).records[0]
    start, kinematics = 4 + int(record[START]), 4 + int(record[KINEMATICS])
    return {'objects': start - 4, 'classification': start + 20, 'paths': kinematics + 1016,
            'poses': kinematics + 1020, 'points': 4 + int(record[SHAPE]) + 4}


@pytest.mark.parametrize('big_endian', [False, True])
def test_truncated_bytes_and_count_bombs_raise_cdr_error_only(big_endian):
    rng = np.random.default_rng(6)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=1, num_steps=2)]
    data = write_cdr(msg, big_endian)
    for end in range(len(data)):
        with pytest.raises(CdrError):
            decode_predicted_objects(data[:end])
    where = count_offsets(serialize_message(msg))  # the same offsets in both byte orders
    for name, offset in where.items():
        for count in (2 ** 31, 2 ** 32 - 1, len(data)):
            bomb = bytearray(data)
            bomb[offset:offset + 4] = count.to_bytes(4, 'big' if big_endian else 'little')
            with pytest.raises(CdrError, match='runs past the end'):
                decode_predicted_objects(bytes(bomb))
    assert MIN_OBJECT_BYTES * 2 > len(data) - where['objects']  # so 2 objects cannot fit
    with pytest.raises(forecast_cdr.UnsupportedEncapsulation, match='XCDR2 plain little'):
        decode_predicted_objects(b'\x00\x07' + data[2:])


def footprint_bomb(big_endian: bool) -> tuple:
    """Return 2 objects, and them with the last one's footprint point count set to 2^31."""
    rng = np.random.default_rng(21)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=2, num_steps=3) for _ in range(2)]
    data = write_cdr(msg, big_endian)
    at = 4 + int(decode_predicted_objects(data).records[1, SHAPE]) + 4
    bomb = bytearray(data)
    bomb[at:at + 4] = (2 ** 31).to_bytes(4, 'big' if big_endian else 'little')
    return msg, bytes(bomb)


def test_a_big_endian_message_is_read_and_pruned_as_its_little_endian_twin():
    rng = np.random.default_rng(22)
    limits = PruningConfig(max_agents=4, max_input_modes=3, max_mode_steps=9)
    for _ in range(40):
        msg = random_objects(rng, max_objects=5)
        # Twins: each value's bytes reversed, the same (zero) padding. rclpy's padding is
        # what its buffer held, and kept paths, shapes and classifications leave as bytes.
        little, big = write_cdr(msg, big_endian=False), write_cdr(msg, big_endian=True)
        assert deserialize_message(big, PredictedObjects) == msg  # the test's writer is right
        decoded = decode_predicted_objects(big, limits)
        assert same_objects(decoded, msg, limits)
        twin = decode_predicted_objects(little, limits)
        assert decoded.rejections == twin.rejections
        for selection in ('greedy', 'merge'):
            config = PruningConfig(selection=selection, num_modes=2, max_agents=4,
                                   max_input_modes=3, max_mode_steps=9)
            outputs = [prune_forecast_array(message, config, output=AutowareOutput()).output
                       for message in (decoded, twin)]
            assert outputs[0].data == outputs[1].data, selection
        # The codec's own swap (benchmarks use it) writes what the test's writer does.
        swapped = objects_cdr.swap_byte_order(little)
        assert deserialize_message(swapped, PredictedObjects) == msg
        assert swapped == big and objects_cdr.swap_byte_order(big) == little


def test_a_footprint_count_past_the_end_is_refused_in_both_byte_orders():
    # rclpy reads the big-endian bomb with a warning and returns shifted values (the
    # node published them); the decoder refuses it as it does the little-endian one.
    from test_fuzz import rclpy_reads
    for big_endian in (False, True):
        msg, bomb = footprint_bomb(big_endian)
        with pytest.raises(CdrError, match='runs past the end'):
            decode_predicted_objects(bomb)
    theirs, warned = rclpy_reads(bomb, PredictedObjects)
    assert warned and theirs is not None and theirs != msg


def test_merged_paths_are_placed_from_the_initial_pose_in_float64():
    rng = np.random.default_rng(7)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=6, num_steps=5, origin=(4e6, -3e6))]
    decoded = decode_predicted_objects(serialize_message(msg))
    result = prune(decoded.agent_batch(), PruningConfig(selection='merge', num_modes=2))
    offsets, probabilities, _, sources = result.kept[0]
    assert sources is None
    obj = AutowareOutput().agent(decoded.agents[0], offsets, probabilities, None, sources)
    out = deserialize_message(encode_predicted_objects(decoded.header, [obj]),
                              PredictedObjects).objects[0]
    start = msg.objects[0].kinematics.initial_pose_with_covariance.pose.position
    for path, offset, probability in zip(out.kinematics.predicted_paths, offsets,
                                         probabilities):
        placed = xy(path)
        np.testing.assert_array_equal(placed, np.array([start.x, start.y]) + offset)
        delta = np.diff(np.vstack([[0.0, 0.0], offset]), axis=0)
        heading = np.arctan2(delta[:, 1], delta[:, 0])
        np.testing.assert_array_equal([(p.orientation.z, p.orientation.w) for p in path.path],
                                      np.stack([np.sin(heading / 2), np.cos(heading / 2)], 1))
        assert all(p.position.z == start.z for p in path.path)
        assert path.confidence == np.float32(probability)
        assert path.time_step == msg.objects[0].kinematics.predicted_paths[0].time_step


def test_bounded_types_keep_the_most_probable_paths_cut_to_the_bound():
    rng = np.random.default_rng(8)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=5, num_steps=6) for _ in range(3)]
    output = AutowareOutput(path_bound=2, pose_bound=3)
    result = prune_forecast_array(decode_predicted_objects(serialize_message(msg)),
                                  PruningConfig(selection='greedy', num_modes=4), output=output)
    out = deserialize_message(result.output.data, PredictedObjects)
    for sent, obj in zip(msg.objects, out.objects):
        paths = obj.kinematics.predicted_paths
        assert len(paths) == 2 and all(len(p.path) == 3 for p in paths)
        assert sum(p.confidence for p in paths) == pytest.approx(1.0)
        order = np.argsort([-p.confidence for p in sent.kinematics.predicted_paths],
                           kind='stable')
        for path, mode in zip(paths, order):
            assert path.path == sent.kinematics.predicted_paths[mode].path[:3]
    assert output.truncated == 2 * len(out.objects)


def test_ids_that_map_to_one_uuid_leave_once():
    from wta_pruner.tooling.simulated_log import forecast_message
    msg = forecast_message(4, 3, seed=9)
    twin = hashlib.sha256(b'car_17').digest()[:16].hex()
    msg.agents[0].agent_id, msg.agents[2].agent_id = 'car_17', twin
    msg.agents[3].agent_id = 'car_17'  # the same id again: the pipeline's own reason
    result = prune_forecast_array(msg, PruningConfig(num_modes=2), output=AutowareOutput())
    assert result.rejections == [(twin, 'duplicate_object_id'), ('car_17', 'duplicate_agent_id')]
    out = deserialize_message(result.output.data, PredictedObjects)
    uuids = [bytes(o.object_id.uuid) for o in out.objects]
    assert len(uuids) == len(set(uuids)) == 2


def test_markers_are_the_line_strips_rclpy_would_write():
    rng = np.random.default_rng(10)
    for trial in range(20):
        namespaces = ['n' * int(rng.integers(0, 7)) for _ in range(rng.integers(0, 4))]
        counts = [int(rng.integers(0, 4)) for _ in namespaces]
        lengths = rng.integers(0, 5, sum(counts))
        starts = np.concatenate([[0], np.cumsum(lengths)])
        points = rng.normal(size=(int(starts[-1]), 3)) * 1e6
        colors = rng.random((len(lengths), 4))
        header = Header(frame_id='f' * int(rng.integers(0, 9)))
        header.stamp.sec, header.stamp.nanosec = int(rng.integers(-2 ** 31, 2 ** 31)), 7
        data = line_strip_markers(CdrHeader(Time(header.stamp.sec, 7), header.frame_id),
                                  namespaces, counts, colors, points, starts, 0.2)
        markers = [Marker(header=header, action=Marker.DELETEALL)]
        strip = 0
        for namespace, count in zip(namespaces, counts):
            for index in range(count):
                marker = Marker(header=header, ns=namespace, id=index, type=Marker.LINE_STRIP,
                                action=Marker.ADD)
                marker.pose.orientation.w = 1.0
                marker.scale.x = 0.2
                marker.color = ColorRGBA(**dict(zip('rgba', np.float32(colors[strip]).tolist())))
                marker.points = [Point(x=x, y=y, z=z) for x, y, z in
                                 points[starts[strip]:starts[strip + 1]].tolist()]
                markers.append(marker)
                strip += 1
        assert deserialize_message(data, MarkerArray) == MarkerArray(markers=markers), trial


def test_predicted_objects_markers_follow_the_published_poses():
    rng = np.random.default_rng(11)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=4, num_steps=3, origin=(5e5, 5e6))
                   for _ in range(2)]
    result = prune_forecast_array(decode_predicted_objects(serialize_message(msg)),
                                  PruningConfig(selection='nms', num_modes=3),
                                  output=AutowareOutput())
    out = deserialize_message(result.output.data, PredictedObjects)
    array = deserialize_message(predicted_objects_markers(result.output), MarkerArray).markers
    assert array[0].action == Marker.DELETEALL and len(array) == 1 + 3 * 2
    for obj, strips in zip(out.objects, (array[1:4], array[4:])):
        start = obj.kinematics.initial_pose_with_covariance.pose.position
        confidences = [p.confidence for p in obj.kinematics.predicted_paths]
        colors = probability_colors(confidences)
        for rank, (marker, path) in enumerate(zip(strips, obj.kinematics.predicted_paths)):
            assert (marker.ns, marker.id, marker.type) == (
                bytes(obj.object_id.uuid).hex(), rank, Marker.LINE_STRIP)
            assert marker.points[0] == Point(x=start.x, y=start.y, z=start.z)
            assert marker.points[1:] == [p.position for p in path.path]  # float64, exact
            assert marker.color.a == pytest.approx(colors[rank, 3])


def reference_rejection(index, obj, limits) -> object:
    """Return why an object is refused before the pipeline's own checks, per pose in Python."""
    paths = obj.kinematics.predicted_paths
    steps = len(paths[0].path) if paths else 0
    if index >= limits.max_agents:
        return 'too_many_agents'
    if len(paths) > limits.max_input_modes:
        return 'too_many_modes'
    if len(paths) * steps > limits.max_mode_steps:
        return 'too_many_points'
    if any(len(path.path) != steps for path in paths):
        return 'ragged_paths'
    if any(path.time_step != paths[0].time_step for path in paths):
        return 'inconsistent_time_steps'
    if not 0.0 <= obj.existence_probability <= 1.0:
        return 'invalid_existence_probability'
    kinematics = obj.kinematics
    twist = kinematics.initial_twist_with_covariance
    accel = kinematics.initial_acceleration_with_covariance
    vectors = (twist.twist.linear, twist.twist.angular, accel.accel.linear,
               accel.accel.angular, obj.shape.dimensions)
    carried = np.concatenate([
        [obj.existence_probability], [c.probability for c in obj.classification],
        kinematics.initial_pose_with_covariance.covariance, twist.covariance,
        accel.covariance, [value for v in vectors for value in (v.x, v.y, v.z)],
        [value for p in obj.shape.footprint.points for value in (p.x, p.y, p.z)],
        [value for path in paths for p in path.path for value in (
            p.position.z, p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w)]])
    return None if np.isfinite(carried).all() else 'non_finite_object'


def same_objects(decoded, msg, limits) -> bool:
    """Return whether the decoder read what rclpy reads, and refused what it should."""
    if (decoded.header.stamp != (msg.header.stamp.sec, msg.header.stamp.nanosec)
            or decoded.header.frame_id != msg.header.frame_id
            or len(decoded.agent_ids) != len(msg.objects)):
        return False
    batch = decoded.agent_batch()
    for index, obj in enumerate(msg.objects):
        paths = obj.kinematics.predicted_paths
        pose = obj.kinematics.initial_pose_with_covariance.pose
        p, q = pose.position, pose.orientation
        if (batch.agent_ids[index] != bytes(obj.object_id.uuid).hex()
                or batch.num_modes[index] != len(paths)
                or batch.rejections[index] != reference_rejection(index, obj, limits)
                or not np.array_equal(batch.poses[index], (p.x, p.y, p.z, q.x, q.y, q.z, q.w),
                                      equal_nan=True)):
            return False
        if batch.rejections[index] is None:
            origin = np.array([p.x, p.y]) if np.isfinite([p.x, p.y]).all() else np.zeros(2)
            offsets = np.array([xy(path) - origin for path in paths]).reshape(-1)
            confidences = np.array([path.confidence for path in paths], np.float32)
            if not (np.array_equal(batch.positions[index], offsets, equal_nan=True)
                    and np.array_equal(batch.probabilities[index], confidences, equal_nan=True)
                    and (not paths or batch.agent_types[index] == expected_agent_type(obj))):
                return False
    return True


def test_the_decoder_agrees_with_rclpy_on_damaged_bytes():
    from collections import Counter
    from test_fuzz import compare_with_rclpy, mutations
    rng = np.random.default_rng(12)
    limits = PruningConfig(max_agents=3, max_input_modes=3, max_mode_steps=9)
    outcomes = Counter()
    for _ in range(30):
        msg = random_objects(rng, max_objects=4)
        for data in (serialize_message(msg), write_cdr(msg, big_endian=True)):
            compare_with_rclpy(mutations(data, rng, 20), PredictedObjects,
                               lambda data: decode_predicted_objects(data, limits),
                               lambda ours, theirs: same_objects(ours, theirs, limits),
                               outcomes)
    for prefix in ('', 'big-endian '):
        assert outcomes[prefix + 'both read'] > 150, outcomes
        assert outcomes[prefix + 'both refuse'] > 150, outcomes
    assert outcomes['big-endian rclpy reads a sequence past the end'] > 0, outcomes


def test_random_legal_objects_get_the_reasons_of_a_per_pose_reference():
    rng = np.random.default_rng(13)
    limits = PruningConfig(max_agents=5, max_input_modes=3, max_mode_steps=8)
    reasons = set()
    for _ in range(150):
        msg = random_objects(rng, max_objects=6)
        for obj in msg.objects:  # borderline values and shapes, now and then
            paths = obj.kinematics.predicted_paths
            kind = rng.integers(0, 6)
            if kind == 0 and len(paths) > 1:
                paths[-1].path.append(Pose())
            elif kind == 1 and len(paths) > 1:
                paths[-1].time_step.sec += 1
            elif kind == 2 and paths and paths[0].path:
                pose = paths[0].path[-1]
                setattr(pose.orientation if rng.random() < 0.5 else pose.position,
                        str(rng.choice(['x', 'y', 'z'])), float(rng.choice([np.nan, np.inf])))
            elif kind == 3:
                obj.shape.dimensions.y = float('nan')
            elif kind == 4:
                obj.existence_probability = float(rng.choice([-1e-3, 1.5, np.nan, 1.0]))
        decoded = decode_predicted_objects(serialize_message(msg), limits)
        assert same_objects(decoded, float32_exact(msg), limits)
        reasons.update(decoded.rejections)
    assert reasons >= {None, 'too_many_agents', 'too_many_modes', 'too_many_points',
                       'ragged_paths', 'inconsistent_time_steps', 'non_finite_object',
                       'invalid_existence_probability'}


# Through the node: bytes in, bytes out.

def captured_node(context, **parameters):
    """Return a real node of PredictedObjects in and out, and the bytes it publishes."""
    from node_helpers import CapturedNode
    parameters = {'input_type': 'predicted_objects', 'output_type': 'predicted_objects',
                  **parameters}
    node = CapturedNode(context, **parameters)
    return node, node.published


def test_the_node_survives_damaged_objects_and_publishes_only_finite_sorted_paths(
        ros_context):
    from test_fuzz import mutations
    node, published = captured_node(ros_context, num_modes=2, max_input_modes=3,
                                    selection='merge')
    rng = np.random.default_rng(14)
    try:
        sent = 0
        for _ in range(12):
            msg = random_objects(rng, max_objects=3, num_paths=int(rng.integers(1, 5)),
                                 num_steps=int(rng.integers(1, 4)))
            for data in (serialize_message(msg), write_cdr(msg, big_endian=True)):
                for damaged in mutations(data, rng, 13):
                    node.node.process_serialized(damaged)
                    sent += 1
        counts = node.node.message_counts()
        values = node.diagnostics()
        assert counts['received'] == sent
        assert counts['malformed'] + counts['published'] == sent
        assert values['exceptions'] == '0' and values['messages_failed'] == '0'
        assert counts['published'] > 50 and counts['malformed'] > 50
        for data in published:
            for obj in deserialize_message(data, PredictedObjects).objects:
                confidences = [p.confidence for p in obj.kinematics.predicted_paths]
                assert confidences == sorted(confidences, reverse=True)
                assert sum(confidences) == pytest.approx(1.0, abs=1e-5)
                values = [v for p in obj.kinematics.predicted_paths for pose in p.path
                          for v in (pose.position.x, pose.position.y, pose.position.z,
                                    pose.orientation.z, pose.orientation.w)]
                assert np.isfinite(values).all()
    finally:
        node.node.destroy_node()


def test_the_node_reads_big_endian_as_its_twin_and_refuses_other_encapsulations_by_name(
        ros_context):
    from test_fuzz import c_stderr
    rng = np.random.default_rng(23)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=4, num_steps=3) for _ in range(3)]
    node, published = captured_node(ros_context, num_modes=2)
    try:
        node.node.process_serialized(write_cdr(msg, big_endian=False))  # twins, to the padding
        node.node.process_serialized(write_cdr(msg, big_endian=True))
        assert len(published) == 2 and published[0] == published[1]
        for big_endian in (False, True):  # the bomb: refused, never published
            node.node.process_serialized(footprint_bomb(big_endian)[1])
        assert len(published) == 2 and node.node.message_counts()['malformed'] == 2
        kinds = OTHER_KINDS + [b'\x00\x04', b'\xca\xfe']
        logged = []
        with c_stderr(logged):
            for kind in kinds:
                node.node.process_serialized(kind + serialize_message(msg)[2:])
        assert len(published) == 2
        assert 'unsupported_encapsulation: encapsulation 00 02 (PL_CDR big-endian' in logged[0]
        status = node.node._stats
        values = node.diagnostics()
        assert values['messages_unsupported_encapsulation'] == str(len(kinds))
        assert values['messages_malformed'] == '2' and values['agents_rejected'] == '0'
        assert f'{len(kinds)} messages in an unsupported encapsulation' in ', '.join(
            status.problems())
    finally:
        node.node.destroy_node()


def test_the_node_rejects_huge_objects_from_their_lengths_and_counts_them(ros_context):
    rng = np.random.default_rng(15)
    template = random_objects(rng, max_objects=0)
    template.objects = [random_object(rng, num_paths=1, num_steps=1)]
    decoded = decode_predicted_objects(serialize_message(template))
    output = AutowareOutput()
    long = output.agent(decoded.agents[0], np.zeros((1, 100_000, 2)), np.ones(1), None)
    short = output.agent(decoded.agents[0], np.zeros((1, 5, 2)), np.ones(1), None)
    node, published = captured_node(ros_context, num_modes=1)
    try:
        node.node.process_serialized(encode_predicted_objects(decoded.header, [long]))
        node.node.process_serialized(encode_predicted_objects(decoded.header, [short] * 10_000))
        values = node.diagnostics()
        assert values['rejected_too_many_points'] == '1'
        assert values['rejected_too_many_agents'] == str(10_000 - 256)
        # The 256 accepted share one UUID: the first is published.
        assert values['rejected_duplicate_agent_id'] == '255'
        assert [len(deserialize_message(d, PredictedObjects).objects) for d in published] == [
            0, 1]
    finally:
        node.node.destroy_node()


def test_the_node_keeps_output_uuids_unique_from_a_forecast_array(ros_context):
    from node_helpers import CapturedNode
    from wta_pruner.tooling.simulated_log import forecast_message
    msg = forecast_message(3, 4, seed=16)
    msg.agents[0].agent_id = 'car_17'
    msg.agents[1].agent_id = hashlib.sha256(b'car_17').digest()[:16].hex()
    node = CapturedNode(ros_context, output_type='predicted_objects', num_modes=2)
    try:
        node.node.process_serialized(serialize_message(msg))
        out = deserialize_message(node.published[-1], PredictedObjects)
        assert len(out.objects) == 2
        assert node.diagnostics()['rejected_duplicate_object_id'] == '1'
    finally:
        node.node.destroy_node()


def shifted(msg: PredictedObjects, dx: float, dy: float) -> PredictedObjects:
    """Return the message with every object, its initial pose and paths moved by (dx, dy)."""
    moved = float32_exact(msg)
    for obj in moved.objects:
        pose = obj.kinematics.initial_pose_with_covariance.pose
        pose.position.x += dx
        pose.position.y += dy
        for path in obj.kinematics.predicted_paths:
            for p in path.path:
                p.position.x += dx
                p.position.y += dy
    return moved


def picks(out: PredictedObjects, sent: PredictedObjects) -> list:
    """Return per object the input path index and confidence of each published path."""
    result = []
    for obj, source in zip(out.objects, sent.objects):
        inputs = [path.path for path in source.kinematics.predicted_paths]
        result.append([(inputs.index(path.path), path.confidence)
                       for path in obj.kinematics.predicted_paths])
    return result


def map_scale_objects(seed: int) -> PredictedObjects:
    """Objects of 16 paths fanning out from near the origin, as a forecaster gives them."""
    rng = np.random.default_rng(seed)
    msg = random_objects(rng, max_objects=0)
    msg.header.frame_id = 'map'
    msg.objects = [random_object(rng, num_paths=16, num_steps=6) for _ in range(5)]
    for obj in msg.objects:
        start = obj.kinematics.initial_pose_with_covariance.pose.position
        for path in obj.kinematics.predicted_paths:
            velocity = rng.normal(0, 3, 2)
            for step, pose in enumerate(path.path, 1):
                pose.position.x = start.x + step * velocity[0]
                pose.position.y = start.y + step * velocity[1]
    return float32_exact(msg)


@pytest.mark.parametrize('selection', ['greedy', 'nms'])
def test_kept_paths_are_the_same_bit_for_bit_at_any_map_offset(selection):
    msg = map_scale_objects(17)
    config = PruningConfig(selection=selection, num_modes=4, nms_distance_m=3.0)
    chosen = None
    for offset in (0.0, 1e5, 1e7):
        sent = shifted(msg, offset, -0.5 * offset)
        result = prune_forecast_array(decode_predicted_objects(serialize_message(sent)),
                                      config, output=AutowareOutput())
        out = deserialize_message(result.output.data, PredictedObjects)
        kept = picks(out, sent)  # raises if a published path is not an input path exactly
        assert chosen is None or kept == chosen, offset
        chosen = kept
    assert any(index != rank for obj in chosen for rank, (index, _) in enumerate(obj))


def test_kept_paths_are_the_same_bit_for_bit_at_any_map_offset_through_dds(ros, ros_context):
    from wta_pruner.ros.interfaces import forecast_qos
    from wta_pruner.ros.node import WtaPrunerNode
    ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter(name, value=value) for name, value in (
            ('input_type', 'predicted_objects'), ('output_type', 'predicted_objects'),
            ('selection', 'nms'), ('num_modes', 4), ('nms_distance_m', 3.0))]))
    outputs = ros.collect(PredictedObjects, '/wta_pruner/output/objects')
    markers = ros.collect(MarkerArray, '/wta_pruner/output/markers')
    publisher = ros.node.create_publisher(PredictedObjects, '/wta_pruner/input/objects',
                                          forecast_qos(10))
    ros.wait_for(lambda: publisher.get_subscription_count() > 0, what='the pruner')
    ros.wait_for_publishers()
    msg = map_scale_objects(18)
    chosen = None
    for offset in (0.0, 1e5, 1e7):
        sent = shifted(msg, -offset, offset)
        before = len(outputs)
        publisher.publish(sent)
        ros.wait_for(lambda: len(outputs) > before, what='an output')
        out = outputs[-1]
        assert out.header == sent.header
        kept = picks(out, sent)
        assert chosen is None or kept == chosen, offset
        chosen = kept
    ros.wait_for(lambda: len(markers) >= 3, what='markers')
    strips = markers[-1].markers[1:]
    assert len(strips) == 4 * len(msg.objects)
    first = out.objects[0].kinematics.predicted_paths[0].path
    assert strips[0].points[1:] == [pose.position for pose in first]


def test_time_steps_that_are_not_positive_or_normalised_are_rejected():
    rng = np.random.default_rng(19)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=2, num_steps=3) for _ in range(5)]
    steps = [(0, 100_000_000), (-1, 0), (0, 0), (0, 4_000_000_000), (2 ** 31 - 1, 0)]
    for obj, (sec, nanosec) in zip(msg.objects, steps):
        for path in obj.kinematics.predicted_paths:
            path.time_step.sec, path.time_step.nanosec = sec, nanosec
    decoded = decode_predicted_objects(serialize_message(msg))
    assert [decoded.agents[i].time_step for i in range(5)] == steps  # read as they came
    result = prune_forecast_array(decoded, PruningConfig(num_modes=1), output=AutowareOutput())
    assert [reason for _, reason in result.rejections] == ['invalid_time_step'] * 4
    out = deserialize_message(result.output.data, PredictedObjects)
    assert [o.kinematics.predicted_paths[0].time_step for o in out.objects] == [
        DurationMsg(sec=0, nanosec=100_000_000)]


def test_a_pruned_message_frees_its_arrays_without_the_garbage_collector():
    # A reference cycle kept the float64 offsets (2.5 MB per 32 objects) until a
    # collection: the node's memory grew by hundreds of megabytes.
    import gc
    import weakref
    rng = np.random.default_rng(20)
    msg = random_objects(rng, max_objects=0)
    msg.objects = [random_object(rng, num_paths=4, num_steps=3) for _ in range(3)]
    data = serialize_message(msg)
    gc.disable()
    try:
        decoded = decode_predicted_objects(data)
        offsets = weakref.ref(decoded.positions[0].base)
        result = prune_forecast_array(decoded, PruningConfig(num_modes=2),
                                      output=AutowareOutput())
        assert result.output.data
        del decoded, result
        assert offsets() is None
    finally:
        gc.enable()

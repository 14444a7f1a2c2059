"""The node's CDR reader and writer for ForecastArray, against rclpy's serializer."""

import array
import struct

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.pruner.pipeline import PruningConfig
from wta_pruner.ros import forecast_cdr
from wta_pruner.ros.conversions import agent_forecast, duration_from_ns, pose_from_xy_heading
from wta_pruner.ros.forecast_cdr import (AGENT_FIELDS, CDR_LE, CdrError, decode_forecast_array,
                                         encode_forecast_array, OutputAgent)
from wta_pruner.ros.pruning import CdrOutput, MessageOutput, prune_forecast_array
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner_msgs.msg import AgentForecast, ForecastArray


def random_message(rng, max_agents=6):
    """Build a ForecastArray with varied sizes, ids and empty fields: varied alignment."""
    msg = ForecastArray(selection=''.join(rng.choice(list('abc(); é'), rng.integers(0, 9))))
    msg.header.frame_id = ''.join(rng.choice(list('map_1'), rng.integers(0, 6)))
    msg.header.stamp.sec = int(rng.integers(-2**31, 2**31))
    msg.header.stamp.nanosec = int(rng.integers(0, 10**9))
    for index in range(rng.integers(0, max_agents + 1)):
        modes, steps = int(rng.integers(0, 5)), int(rng.integers(0, 4))
        covariances = (rng.normal(size=(modes, steps, 3)) if rng.random() < 0.7 else None)
        agent = agent_forecast(
            ''.join(rng.choice(list('ag_ü7'), rng.integers(0, 7))), int(rng.integers(0, 256)),
            pose_from_xy_heading(*rng.normal(0, 100, 2), rng.uniform(-3, 3)),
            duration_from_ns(0), rng.normal(size=(modes, steps, 2)), rng.random(modes),
            covariances)
        agent.time_step.sec, agent.time_step.nanosec = index, int(rng.integers(0, 10**9))
        agent.num_modes += int(rng.integers(0, 2))  # declared sizes are carried, not trusted
        agent.current_pose.position.z = float(rng.normal())
        agent.current_pose.orientation.x = float(rng.normal())
        msg.agents.append(agent)
    return msg


_PRIMITIVES = {'boolean': '?', 'octet': 'B', 'uint8': 'B', 'int8': 'b', 'int16': 'h',
               'uint16': 'H', 'int32': 'i', 'uint32': 'I', 'int64': 'q', 'uint64': 'Q',
               'float': 'f', 'double': 'd'}


def write_cdr(msg, big_endian: bool) -> bytes:
    """
    Serialise any message as plain CDR, field by field from its type description.

    Independent of the codecs under test (and slow: a struct call per value): the test
    source of big-endian input. Alignment counts from after the 4-byte header.
    """
    order = '>' if big_endian else '<'
    out = bytearray()

    def primitive(kind, value):
        layout = struct.Struct(order + _PRIMITIVES[kind])
        out.extend(b'\x00' * (-len(out) % layout.size))
        out.extend(layout.pack(value))

    def field(kind, value):
        if kind.startswith('sequence<'):
            primitive('uint32', len(value))
            kind = kind[len('sequence<'):-1].split(',')[0]
            for item in value:
                field(kind, item)
        elif kind.endswith(']'):
            for item in value:
                field(kind[:kind.index('[')], item)
        elif kind.startswith('string'):
            encoded = value.encode('utf-8') + b'\x00'
            primitive('uint32', len(encoded))
            out.extend(encoded)
        elif kind in _PRIMITIVES:
            primitive(kind, value)
        else:
            message(value)

    def message(value):
        for name, kind in value.get_fields_and_field_types().items():
            field(kind, getattr(value, name))
    message(msg)
    return (b'\x00\x00' if big_endian else b'\x00\x01') + b'\x00\x00' + out


def values(field):
    """Return a float32[] field (array.array or numpy) as a numpy array."""
    return np.frombuffer(field, dtype=np.float32) if isinstance(field, array.array) else field


def test_the_message_fields_are_the_ones_the_codec_reads_in_order():
    assert ForecastArray.get_fields_and_field_types() == {
        'header': 'std_msgs/Header', 'agents': 'sequence<wta_pruner_msgs/AgentForecast>',
        'selection': 'string'}
    assert AgentForecast.get_fields_and_field_types() == {
        'agent_id': 'string', 'agent_type': 'uint8', 'current_pose': 'geometry_msgs/Pose',
        'num_modes': 'uint32', 'num_steps': 'uint32',
        'time_step': 'builtin_interfaces/Duration', 'offsets': 'sequence<float>',
        'covariances': 'sequence<float>', 'probabilities': 'sequence<float>'}
    assert tuple(AgentForecast.get_fields_and_field_types()) == AGENT_FIELDS


def test_decoding_rclpy_bytes_gives_every_field_over_random_messages():
    rng = np.random.default_rng(0)
    for _ in range(60):
        msg = random_message(rng)
        data = serialize_message(msg)
        assert data[:2] == CDR_LE  # what rclpy writes
        decoded = decode_forecast_array(data)
        assert decoded.header.stamp == (msg.header.stamp.sec, msg.header.stamp.nanosec)
        assert decoded.header.frame_id == msg.header.frame_id
        assert decoded.selection == msg.selection
        assert len(decoded.agents) == len(msg.agents)
        for got, sent in zip(decoded.agents, msg.agents):
            assert (got.agent_id, got.agent_type, got.num_modes, got.num_steps) == (
                sent.agent_id, sent.agent_type, sent.num_modes, sent.num_steps)
            assert got.time_step == (sent.time_step.sec, sent.time_step.nanosec)
            p, q = sent.current_pose.position, sent.current_pose.orientation
            assert got.current_pose == ((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
            for name in ('offsets', 'covariances', 'probabilities'):
                np.testing.assert_array_equal(getattr(got, name), values(getattr(sent, name)))


def test_encoded_bytes_deserialize_in_rclpy_to_the_same_message():
    rng = np.random.default_rng(1)
    for _ in range(60):
        msg = random_message(rng)
        decoded = decode_forecast_array(serialize_message(msg))
        agents = []
        for agent in decoded.agents:
            shape = (agent.offsets.size // 2, 1, 2)  # any (K, T, 2) of the right size
            covariances = agent.covariances if agent.covariances.size else None
            output = OutputAgent(agent, agent.offsets.reshape(shape), agent.probabilities,
                                 covariances)
            output.num_modes, output.num_steps = agent.num_modes, agent.num_steps
            agents.append(output)
        data = encode_forecast_array(decoded.header, agents, decoded.selection)
        assert deserialize_message(data, ForecastArray) == msg


@pytest.mark.parametrize('seed', range(3))
def test_truncated_or_corrupted_bytes_raise_cdr_error_only(seed):
    rng = np.random.default_rng(seed)
    msg = random_message(rng, max_agents=3)
    while not msg.agents:
        msg = random_message(rng, max_agents=3)
    data = serialize_message(msg)
    for end in range(len(data)):
        try:
            decode_forecast_array(data[:end])
        except CdrError:
            continue
        # A prefix that decodes must end inside trailing padding of the last string.
        assert end >= len(data) - 4
    corrupted = bytearray(data)
    corrupted[12:16] = (2**31).to_bytes(4, 'little')  # an absurd count or length
    with pytest.raises(CdrError, match='runs past the end'):
        decode_forecast_array(bytes(corrupted))
    with pytest.raises(forecast_cdr.UnsupportedEncapsulation, match='PL_CDR little-endian'):
        decode_forecast_array(b'\x00\x03' + data[2:])
    for _ in range(200):  # random byte damage: decodes or says why, never anything else
        damaged = bytearray(data)
        damaged[rng.integers(4, len(data))] = rng.integers(0, 256)
        try:
            decode_forecast_array(bytes(damaged))
        except CdrError:
            pass


def test_pruning_decoded_bytes_publishes_what_pruning_the_message_does():
    rng = np.random.default_rng(2)
    msg = forecast_message(5, 12, seed=3, stamp_ns=1_234_567_890_123)
    msg.agents[2].agent_id = msg.agents[1].agent_id  # a duplicate: rejected either way
    msg.agents[4].covariances = array.array('f', rng.normal(size=7))  # bad size
    for selection in ('greedy', 'nms', 'merge'):
        config = PruningConfig(selection=selection, num_modes=3)
        by_message = prune_forecast_array(msg, config, output=MessageOutput)
        by_bytes = prune_forecast_array(decode_forecast_array(serialize_message(msg)), config,
                                        output=CdrOutput)
        assert by_bytes.rejections == by_message.rejections
        assert len(by_message.output.agents) == 3
        assert deserialize_message(by_bytes.output.data, ForecastArray) == by_message.output


def test_a_string_ends_at_its_first_nul_as_rclpy_reads_it():
    msg = ForecastArray(selection='nms')
    msg.agents = [AgentForecast(agent_id='abc')]
    data = serialize_message(msg)
    # A foreign writer's 'a\0c': same length, a NUL inside.
    patched = data.replace(b'\x04\x00\x00\x00abc\x00', b'\x04\x00\x00\x00a\x00c\x00')
    assert patched != data
    assert decode_forecast_array(patched).agents[0].agent_id == 'a'
    assert deserialize_message(patched, ForecastArray).agents[0].agent_id == 'a'


def test_the_test_writer_writes_what_rclpy_writes_and_reads_in_both_byte_orders():
    rng = np.random.default_rng(3)
    for _ in range(30):
        msg = random_message(rng)
        theirs, ours = serialize_message(msg), write_cdr(msg, big_endian=False)
        assert len(ours) == len(theirs)
        differ = np.flatnonzero(np.frombuffer(ours, np.uint8) != np.frombuffer(theirs, np.uint8))
        assert all(ours[i] == 0 for i in differ)  # rclpy leaves its padding as it was
        assert deserialize_message(write_cdr(msg, big_endian=True), ForecastArray) == msg


def test_a_big_endian_message_is_read_and_pruned_as_its_little_endian_twin():
    rng = np.random.default_rng(4)
    for trial in range(40):
        msg = random_message(rng)
        little = decode_forecast_array(serialize_message(msg))
        big = decode_forecast_array(write_cdr(msg, big_endian=True))
        assert (big.header, big.selection) == (little.header, little.selection)
        assert len(big.agents) == len(little.agents)
        for ours, twin in zip(big.agents, little.agents):
            for name in AGENT_FIELDS:
                got, expected = getattr(ours, name), getattr(twin, name)
                if isinstance(expected, np.ndarray):  # native order, bit for bit
                    assert got.dtype == expected.dtype and got.tobytes() == expected.tobytes()
                else:
                    assert got == expected, name
    msg = forecast_message(6, 12, seed=5, stamp_ns=987_654_321)
    for selection in ('greedy', 'nms', 'merge'):
        config = PruningConfig(selection=selection, num_modes=3)
        outputs = [prune_forecast_array(decode_forecast_array(data), config,
                                        output=CdrOutput).output.data
                   for data in (serialize_message(msg), write_cdr(msg, big_endian=True))]
        assert outputs[0] == outputs[1], selection


# Encapsulation kinds (RTPS, DDS-XTypes) that are not plain CDR: PL_CDR BE and LE, then
# XCDR2 plain, delimited and parameter-list, BE and LE.
OTHER_KINDS = [bytes((0, kind)) for kind in (2, 3, 6, 7, 8, 9, 10, 11)]


@pytest.mark.parametrize('kind', OTHER_KINDS + [b'\x00\x04', b'\x01\x01', b'\xff\xff'])
def test_other_encapsulations_are_refused_by_name(kind):
    assert sorted(forecast_cdr.UNSUPPORTED_ENCAPSULATIONS) == OTHER_KINDS
    msg = forecast_message(2, 4, seed=6)
    for body in (serialize_message(msg)[2:], write_cdr(msg, big_endian=True)[2:]):
        with pytest.raises(forecast_cdr.UnsupportedEncapsulation) as refused:
            decode_forecast_array(kind + body)
        name = forecast_cdr.UNSUPPORTED_ENCAPSULATIONS.get(kind, 'unknown')
        assert str(refused.value) == (f'encapsulation {kind.hex(" ")} ({name}) is not plain '
                                      'CDR')
    with pytest.raises(CdrError, match='no encapsulation header'):
        decode_forecast_array(b'\x00\x01\x00')

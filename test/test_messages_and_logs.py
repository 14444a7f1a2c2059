"""Messages, schemas and MCAP logs: round trips, Foxglove's decoder, bad files."""

import subprocess

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.ros.conversions import (agent_state_positions, float32_values,
                                        forecast_frame_to_msg, forecast_positions, heading_of,
                                        track_frame_to_msg)
from wta_pruner.tooling import schemas
from wta_pruner.tooling.log_data import load_tracks, read_forecasts
from wta_pruner.tooling.mcap_log import LogError, LogReader, LogWriter
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import simulate, SimulationConfig
from wta_pruner_msgs.msg import AgentForecast, AgentStateArray, ForecastArray

SMALL = SimulationConfig(seed=1, duration_s=8.0)


@pytest.fixture(scope='module')
def small_log(tmp_path_factory):
    path = str(tmp_path_factory.mktemp('logs') / 'small.mcap')
    write_simulated_log(path, SMALL)
    return path


def test_agent_forecast_constants_and_fields():
    assert (AgentForecast.UNKNOWN, AgentForecast.VEHICLE, AgentForecast.PEDESTRIAN,
            AgentForecast.CYCLIST) == (0, 1, 2, 3)
    fields = AgentForecast.get_fields_and_field_types()
    assert fields['offsets'] == 'sequence<float>'
    assert 'positions' not in fields
    assert AgentStateArray.get_fields_and_field_types()['positions'] == 'sequence<double>'
    assert fields['time_step'] == 'builtin_interfaces/Duration'
    assert fields['current_pose'] == 'geometry_msgs/Pose'
    assert ForecastArray.get_fields_and_field_types()['selection'] == 'string'


def test_forecast_message_round_trip_preserves_arrays():
    frame = simulate(SMALL).forecasts[0]
    msg = forecast_frame_to_msg(frame, 'map')
    back = deserialize_message(serialize_message(msg), ForecastArray)
    assert back.header.frame_id == 'map'
    assert [a.agent_id for a in back.agents] == frame.agent_ids
    agent = back.agents[0]
    assert (agent.num_modes, agent.num_steps) == (64, SMALL.num_steps)
    np.testing.assert_allclose(forecast_positions(agent), frame.positions[0], rtol=0,
                               atol=1e-5)
    np.testing.assert_array_equal(float32_values(agent.covariances).reshape(64, -1, 3),
                                  frame.covariances[0])
    assert heading_of(agent.current_pose) == pytest.approx(frame.poses[0, 2], abs=1e-6)
    assert agent.time_step.nanosec == frame.step_ns


def test_track_message_round_trip():
    frame = simulate(SMALL).tracks[5]
    back = deserialize_message(serialize_message(track_frame_to_msg(frame, 'map')),
                               AgentStateArray)
    assert list(back.agent_ids) == frame.agent_ids
    np.testing.assert_array_equal(agent_state_positions(back), frame.positions)


def test_schema_text_is_the_msg_files_with_each_dependency_once():
    text = schemas.ros2msg_schema('wta_pruner_msgs/msg/ForecastArray')
    assert text.startswith(schemas.message_definition('wta_pruner_msgs/msg/ForecastArray'))
    names = [line[5:] for line in text.splitlines() if line.startswith('MSG: ')]
    assert names == ['std_msgs/Header', 'builtin_interfaces/Time',
                     'wta_pruner_msgs/AgentForecast', 'geometry_msgs/Pose',
                     'geometry_msgs/Point', 'geometry_msgs/Quaternion',
                     'builtin_interfaces/Duration']
    assert text.count('=' * 80) == len(names)
    assert schemas.type_hash('wta_pruner_msgs/msg/ForecastArray').startswith('RIHS01_')


def test_log_is_rosbag2_style_and_foxglove_decodes_it(small_log):
    with open(small_log, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        for channel in summary.channels.values():
            assert channel.message_encoding == 'cdr'
            assert 'reliability: reliable' in channel.metadata['offered_qos_profiles']
            assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
            assert summary.schemas[channel.schema_id].encoding == 'ros2msg'
        decoded = {}
        for _, channel, _, message in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append(message)
    sim = simulate(SMALL)
    forecasts = decoded['/wta_pruner/input/forecasts']
    assert len(forecasts) == len(sim.forecasts)
    first = forecasts[0].agents[0]
    assert first.agent_id == sim.forecasts[0].agent_ids[0]
    pose = first.current_pose.position
    np.testing.assert_allclose(np.array(first.offsets).reshape(64, -1, 2) + (pose.x, pose.y),
                               sim.forecasts[0].positions[0], rtol=0, atol=1e-5)
    assert len(decoded['/tracks']) == len(sim.tracks)


def test_reader_round_trip_and_ground_truth_from_the_log(small_log):
    reader = LogReader(small_log)
    assert reader.topics == {'/tracks': 'wta_pruner_msgs/msg/AgentStateArray',
                             '/wta_pruner/input/forecasts': 'wta_pruner_msgs/msg/ForecastArray'}
    sim = simulate(SMALL)
    tracks = load_tracks(reader)
    messages = list(read_forecasts(reader))
    assert len(messages) == len(sim.forecasts)
    log_message, msg = messages[0]
    assert log_message.log_time_ns == sim.forecasts[0].stamp_ns
    truth, valid = tracks.futures([msg.agents[0].agent_id], sim.forecasts[0].stamp_ns,
                                  sim.forecasts[0].step_ns, SMALL.num_steps)
    assert valid.all()
    assert np.linalg.norm(truth[0, 0] - sim.forecasts[0].poses[0, :2]) < 3.0


def test_writer_accepts_any_ros_message(tmp_path):
    from std_msgs.msg import Float64
    path = str(tmp_path / 'float.mcap')
    with LogWriter(path) as writer:
        for i in range(3):
            writer.write('/value', Float64(data=float(i)), 1000 + i)
    values = [msg.data for _, msg in LogReader(path).decoded()]
    assert values == [0.0, 1.0, 2.0]


@pytest.mark.parametrize('damage', ['truncated', 'garbage', 'empty'])
def test_bad_files_give_one_line_errors(tmp_path, small_log, damage):
    data = open(small_log, 'rb').read()
    path = tmp_path / f'{damage}.mcap'
    path.write_bytes({'truncated': data[:len(data) // 2], 'garbage': b'not an mcap' * 50,
                      'empty': b''}[damage])
    with pytest.raises(LogError) as error:
        list(LogReader(str(path)).messages())
    assert '\n' not in str(error.value) and str(path) in str(error.value)


def test_cli_reports_a_truncated_log_in_one_line(tmp_path, small_log, installed_executable,
                                                 ros_domain):
    data = open(small_log, 'rb').read()
    path = tmp_path / 'cut.mcap'
    path.write_bytes(data[:len(data) - 100])
    result = subprocess.run([installed_executable('wta_pruner'), 'replay', str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and 'error' in lines[0] and 'Traceback' not in result.stderr


def test_unknown_topic_is_a_clear_error(small_log):
    with pytest.raises(LogError, match='no topic /nope'):
        list(LogReader(small_log).messages(['/nope']))


def _write_with_schema(path, topic, type_name, schema_text, data, *more):
    """Write one message per channel, each (topic, type, schema text, data)."""
    from mcap.writer import Writer
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        channels = ((topic, type_name, schema_text, data),) + more
        for topic, type_name, schema_text, data in channels:
            schema = writer.register_schema(name=type_name, encoding='ros2msg',
                                            data=schema_text.encode('utf-8'))
            channel = writer.register_channel(topic=topic, message_encoding='cdr',
                                              schema_id=schema)
            writer.add_message(channel_id=channel, log_time=1, publish_time=1, data=data)
        writer.finish()


def test_a_log_of_the_old_layout_is_one_line_that_says_so(tmp_path):
    name = 'wta_pruner_msgs/msg/ForecastArray'
    current = schemas.ros2msg_schema(name)
    old = current.replace('float32[] offsets', 'float32[] positions')
    assert old != current
    path = tmp_path / 'old.mcap'
    _write_with_schema(path, '/forecasts', name, old, serialize_message(ForecastArray()))
    with pytest.raises(LogError) as caught:
        list(LogReader(str(path)).messages())
    message = str(caught.value)
    assert '\n' not in message and 'old layout' in message and 'offsets' in message
    # The same fields with other comments are the same layout.
    commented = current.replace('# Track identifier', '# The track identifier')
    assert commented != current
    _write_with_schema(path, '/forecasts', name, commented, serialize_message(ForecastArray()))
    assert len(list(LogReader(str(path)).messages())) == 1
    # Through a command, on a log of both old types: one line on stderr, exit status 2.
    track_type = 'wta_pruner_msgs/msg/AgentStateArray'
    old_tracks = schemas.ros2msg_schema(track_type).replace('float64[] positions',
                                                            'float32[] positions')
    _write_with_schema(path, '/forecasts', name, old, serialize_message(ForecastArray()),
                       ('/tracks', track_type, old_tracks,
                        serialize_message(AgentStateArray())))
    result = subprocess.run(['wta_pruner', 'wta-report', str(path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and 'old layout' in result.stderr


@pytest.mark.parametrize('origin', [0.0, 1e5, 1e7])
def test_map_scale_positions_round_trip_through_messages_and_the_log(tmp_path, origin):
    frame = simulate(SMALL).forecasts[3]
    frame.positions = frame.positions.astype(np.float64) + origin
    frame.poses = frame.poses.astype(np.float64)
    frame.poses[:, :2] += origin
    msg = deserialize_message(serialize_message(forecast_frame_to_msg(frame, 'map')),
                              ForecastArray)
    for agent, positions in zip(msg.agents, frame.positions):
        # float32 offsets from a float64 pose: within float32 rounding of the offsets,
        # whatever the origin (float32 positions would be off by 0.5 m at 1e7 m).
        np.testing.assert_allclose(forecast_positions(agent), positions, rtol=0, atol=2e-5)


def _tracks_cdr_with_float32_positions(stamp_s: int, ids, xy) -> bytes:
    """Write AgentStateArray bytes as the old version, float32 positions, did."""
    from crafted_logs import CdrBytes
    out = CdrBytes()
    out.pack('iI', stamp_s, 0, alignment=4)
    out.string('map')
    out.pack('I', len(ids), alignment=4)
    for agent_id in ids:
        out.string(agent_id)
    out.pack('I', len(ids), alignment=4)
    out.pack(f'{len(ids)}B', *([0] * len(ids)))
    out.pack('I', len(xy), alignment=4)
    out.pack(f'{len(xy)}f', *xy, alignment=4)
    for _ in range(2):  # no velocities, no headings
        out.pack('I', 0, alignment=4)
    return bytes(out.data)


def test_a_log_written_with_other_fields_is_refused_in_one_line(tmp_path, installed_executable,
                                                                ros_domain):
    from mcap.writer import Writer
    path = tmp_path / 'other_fields.mcap'
    track_type = 'wta_pruner_msgs/msg/AgentStateArray'
    other = schemas.ros2msg_schema(track_type).replace('float64[] positions',
                                                       'float32[] positions')
    assert other != schemas.ros2msg_schema(track_type)
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='ros2', library='test')
        schema = writer.register_schema(name=track_type, encoding='ros2msg',
                                        data=other.encode())
        channel = writer.register_channel(topic='/tracks', message_encoding='cdr',
                                          schema_id=schema)
        for second in range(3):
            data = _tracks_cdr_with_float32_positions(
                second, ['a', 'b'], [1.5e5 + second, 4.2e6, 1.5e5, 4.2e6])
            writer.add_message(channel_id=channel, log_time=second * 10**9,
                               publish_time=second * 10**9, data=data)
        writer.finish()
    with pytest.raises(LogError, match='topic /tracks was written with other fields than the '
                       'installed wta_pruner_msgs/msg/AgentStateArray .*field 4 is float32'
                       '.*old layout'):
        load_tracks(LogReader(str(path)))
    result = subprocess.run([installed_executable('wta_pruner'), 'wta-report', str(path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and 'other fields' in lines[0], result.stderr  # no C-layer line
    assert 'error not set' not in result.stderr


def test_a_message_that_does_not_decode_is_named_not_error_not_set(tmp_path):
    path = tmp_path / 'cut.mcap'
    with LogWriter(str(path)) as writer:
        # Two positions declared, one written: the message ends inside the sequence.
        data = _tracks_cdr_with_float32_positions(0, ['a'], [1.5e5, 4.2e6])[:-12]
        writer.write_serialized('/tracks', 'wta_pruner_msgs/msg/AgentStateArray', data, 1)
    with pytest.raises(LogError) as error:
        load_tracks(LogReader(str(path)))
    assert 'does not decode as wta_pruner_msgs/msg/AgentStateArray' in str(error.value)
    assert 'error not set' not in str(error.value)

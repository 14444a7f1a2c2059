"""What one log can cost the offline tools: chunk bombs and forecasts beyond the node's limits."""

import dataclasses
import os
import subprocess
import tracemalloc

from crafted_logs import write_chunked_log
import numpy as np
import pytest

from wta_pruner.ros.conversions import agent_forecast, duration_from_ns, pose_from_xy_heading
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC
from wta_pruner.tooling.log_data import forecast_arrays, load_tracks
from wta_pruner.tooling.mcap_log import LogError, LogReader, LogWriter, MAX_CHUNK_BYTES
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench.log_truth import batches_with_truth
from wta_pruner_msgs.msg import ForecastArray

from test_forecast_cdr import write_cdr  # noqa: I100 (a test module)

BOMB_STEPS = 33_554_432  # K = 1: 268 MB of positions, a few KB of zstd
# Run a command from a small process and write its peak resident memory (KB) to a file: a
# child forked straight from pytest would count pytest's own pages as its peak.
MEASURE = ('import os, subprocess, sys; child = subprocess.Popen(sys.argv[2:]); '
           '_, status, usage = os.wait4(child.pid, 0); '
           'open(sys.argv[1], "w").write(str(usage.ru_maxrss)); '
           'sys.exit(os.waitstatus_to_exitcode(status))')


@pytest.fixture(scope='module')
def simulated_log(tmp_path_factory):
    path = str(tmp_path_factory.mktemp('limits') / 'sim.mcap')
    write_simulated_log(path, SimulationConfig(seed=1, duration_s=6.0))
    return path


@pytest.fixture(scope='module')
def bomb_log(simulated_log, tmp_path_factory):
    messages = list(LogReader(simulated_log).messages())
    path = str(tmp_path_factory.mktemp('bomb') / 'bomb.mcap')
    size = write_chunked_log(path, messages, bomb_steps=BOMB_STEPS,
                             bomb_log_time=messages[3].log_time_ns)
    assert size > 2 * MAX_CHUNK_BYTES
    return path


def test_a_chunk_bomb_is_skipped_and_counted_not_decompressed(bomb_log, simulated_log):
    reader = LogReader(bomb_log)
    messages = list(reader.messages())
    assert reader.skipped_chunks == 1 and reader.skipped_chunk_bytes > 2 * MAX_CHUNK_BYTES
    assert [(m.topic, m.log_time_ns, m.data) for m in messages] == [
        (m.topic, m.log_time_ns, m.data) for m in LogReader(simulated_log).messages()]
    counts = {}
    batches = list(batches_with_truth(LogReader(bomb_log), counts=counts))
    assert batches and counts['skipped_chunks'] == 1


def test_a_log_without_a_chunk_index_is_read_and_bounded_the_same(tmp_path, simulated_log):
    messages = list(LogReader(simulated_log).messages())
    path = str(tmp_path / 'unindexed.mcap')
    write_chunked_log(path, messages, bomb_steps=BOMB_STEPS,
                      bomb_log_time=messages[3].log_time_ns, chunk_index=False)
    reader = LogReader(path)
    assert [(m.topic, m.log_time_ns) for m in reader.messages()] == [
        (m.topic, m.log_time_ns) for m in messages]
    assert reader.skipped_chunks == 1


def test_big_endian_forecasts_are_read_as_their_twins_and_other_encapsulations_named(
        tmp_path, simulated_log):
    messages = list(LogReader(simulated_log).messages())
    forecasts = [m for m in messages if m.topic == DEFAULT_INPUT_TOPIC][:3]
    swapped = [dataclasses.replace(m, data=write_cdr(m.decode(), big_endian=True)) if m in
               forecasts else m for m in messages]
    path = str(tmp_path / 'big_endian.mcap')
    write_chunked_log(path, swapped)
    ours = list(forecast_arrays(LogReader(path)))[:3]
    twins = list(forecast_arrays(LogReader(simulated_log)))[:3]
    assert [m.header for m in ours] == [m.header for m in twins]
    for got, twin in zip(ours, twins):  # decoded by the node's reader, not rclpy's
        assert [a.offsets.tobytes() for a in got.agents] == [
            a.offsets.tobytes() for a in twin.agents]
    forecasts[1] = dataclasses.replace(forecasts[1], data=b'\x00\x07' + forecasts[1].data[2:])
    write_chunked_log(path, forecasts)
    with pytest.raises(LogError, match='encapsulation 00 07 .XCDR2 plain little-endian.'):
        list(forecast_arrays(LogReader(path)))


@pytest.mark.parametrize('command, options, says', [
    ('evaluate', ['--bootstrap', '5'], '1 log chunks too large to decompress'),
    ('wta-report', [], '1 log chunks too large to decompress'),
    ('fit-em', ['--epochs', '1', '--temperatures', '1', '--hidden', '8', '--targets',
                'posterior', '--out', '{tmp}/head'], 'log chunks too large'),
    ('replay', ['--rate', '100'], 'skipped 1 log chunks larger than 128 MiB decompressed'),
])
def test_every_tool_skips_a_chunk_bomb_and_says_so(bomb_log, tmp_path, installed_executable,
                                                   python_executable, ros_domain, command,
                                                   options, says):
    peak_file = tmp_path / 'peak_kb'
    process = subprocess.run(
        [python_executable, '-c', MEASURE, str(peak_file), installed_executable('wta_pruner'),
         command, bomb_log] + [o.format(tmp=tmp_path) for o in options],
        capture_output=True, text=True, timeout=600)
    text, errors = process.stdout, process.stderr
    peak_mb = int(peak_file.read_text()) / 1024
    print(f'{command} on a {os.path.getsize(bomb_log)} B log holding a 268 MB chunk: peak '
          f'{peak_mb:.0f} MB resident')
    assert process.returncode == 0, errors
    assert says in text + errors and 'Traceback' not in errors
    assert peak_mb < 800  # evaluate and wta-report 1.7 GB, replay 0.9 GB when decompressed


def _forecast_of(agent_id, num_modes, num_steps, step_ns=200_000_000):
    positions = np.zeros((num_modes, num_steps, 2), np.float32)
    return agent_forecast(agent_id, 1, pose_from_xy_heading(0.0, 0.0, 0.0),
                          duration_from_ns(step_ns), positions,
                          np.ones(num_modes, np.float32), None)


def test_forecasts_beyond_the_nodes_limits_are_skipped_before_arrays_are_built(
        tmp_path, simulated_log):
    tracks = load_tracks(LogReader(simulated_log))
    long = ForecastArray(agents=[_forecast_of('vehicle_000', 1, 4_000_000)])  # K*T 4M
    many_modes = ForecastArray(agents=[_forecast_of('vehicle_000', 129, 4)])
    many_agents = ForecastArray(agents=[_forecast_of(f'a{i}', 2, 4) for i in range(300)])
    path = str(tmp_path / 'beyond.mcap')
    with LogWriter(path) as writer:
        for index, msg in enumerate((long, many_modes, many_agents)):
            msg.header.stamp.sec = index
            writer.write(DEFAULT_INPUT_TOPIC, msg, index)
    counts = {}
    tracemalloc.start()
    try:
        list(batches_with_truth(LogReader(path), tracks=tracks, counts=counts))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert counts['skipped_reasons'] == {'too_many_points': 1, 'too_many_modes': 1,
                                         'too_many_agents': 300 - 256}
    # The 32 MB of positions are read as views: the decompressed chunk and the message
    # bytes, never a float64 copy, a stack or a 4M-step ground truth (over 200 MB).
    print(f'peak traced memory reading a 32 MB forecast: {peak / 1e6:.0f} MB')
    assert peak < 100e6

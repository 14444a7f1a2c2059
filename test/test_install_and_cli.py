"""The colcon install layout that ros2 run relies on, and the command line tools."""

import os
import pathlib
import subprocess
import time
from xml.etree import ElementTree

from ament_index_python.packages import get_package_prefix, get_package_share_directory
import pytest

from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC
from wta_pruner.tooling.log_data import read_forecasts
from wta_pruner.tooling.mcap_log import LogReader
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig

INSTALL = pathlib.Path(__file__).resolve().parents[1] / 'install'


def test_install_tree_has_what_ros2_run_needs():
    prefix = INSTALL / 'wta_pruner'
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'wta_pruner'
    assert marker.is_file()
    for executable in ('wta_pruner_node', 'wta_pruner_lifecycle_node', 'wta_pruner'):
        path = prefix / 'lib' / 'wta_pruner' / executable
        assert path.is_file() and os.access(path, os.X_OK), path
    share = prefix / 'share' / 'wta_pruner'
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'wta_pruner.yaml').is_file()
    profile = ElementTree.parse(share / 'config' / 'fastdds_shm_large.xml').getroot()
    namespace = {'dds': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    assert profile.find('.//dds:segment_size', namespace).text == str(64 << 20)
    assert profile.find('.//dds:useBuiltinTransports', namespace).text == 'false'
    assert (share / 'launch' / 'wta_pruner.launch.py').is_file()
    assert (share / 'launch' / 'wta_pruner_managed.launch.py').is_file()
    messages = INSTALL / 'wta_pruner_msgs' / 'share' / 'wta_pruner_msgs' / 'msg'
    for name in ('AgentForecast', 'ForecastArray', 'AgentStateArray'):
        assert (messages / f'{name}.msg').is_file()
    # ros2 run looks the package up through the ament index, as here.
    assert get_package_prefix('wta_pruner') == str(prefix)
    assert get_package_share_directory('wta_pruner_msgs').startswith(str(INSTALL))


def test_config_yaml_matches_the_node_defaults():
    import yaml

    from wta_pruner.ros.parameters import defaults
    with open(INSTALL / 'wta_pruner' / 'share' / 'wta_pruner' / 'config'
              / 'wta_pruner.yaml') as stream:
        values = yaml.safe_load(stream)['wta_pruner']['ros__parameters']
    assert values == defaults()


@pytest.mark.parametrize('line, message', [
    ('selection: best', 'selection must be one of greedy, nms, merge'),
    ('num_modes: 0', 'num_modes'),
    ('nms_distance_m: fast', 'nms_distance_m'),
])
def test_node_refuses_bad_startup_parameters_in_one_line(tmp_path, installed_executable,
                                                         ros_domain, line, message):
    bad = tmp_path / 'bad.yaml'
    bad.write_text(f'wta_pruner:\n  ros__parameters:\n    {line}\n')
    result = subprocess.run([installed_executable('wta_pruner_node'), '--ros-args',
                             '--params-file', str(bad)], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 1
    assert 'Traceback' not in result.stderr
    assert message in result.stderr.strip().splitlines()[-1]


def test_simulate_is_deterministic_by_seed(tmp_path, installed_executable):
    paths = [tmp_path / name for name in ('a.mcap', 'b.mcap', 'c.mcap')]
    for path, seed in zip(paths, (3, 3, 4)):
        result = subprocess.run([installed_executable('wta_pruner'), 'simulate', '--out',
                                 str(path), '--seed', str(seed), '--duration', '8'],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert 'forecast messages' in result.stdout

    def payloads(path):
        # Compare decoded messages: the CDR serializer leaves alignment padding unset.
        return [(m.topic, m.log_time_ns, msg) for m, msg in LogReader(str(path)).decoded()]
    assert payloads(paths[0]) == payloads(paths[1])
    assert payloads(paths[0]) != payloads(paths[2])


def test_record_captures_a_replay_with_remapping(tmp_path, installed_executable, ros_domain):
    log = tmp_path / 'in.mcap'
    # What `wta_pruner simulate --duration 8` writes (test_simulate_is_deterministic_by_seed
    # runs the command), without a process start.
    write_simulated_log(str(log), SimulationConfig(duration_s=8.0))
    inputs = list(read_forecasts(LogReader(str(log))))
    recorded = tmp_path / 'out.mcap'
    recorder = subprocess.Popen(
        [installed_executable('wta_pruner'), 'record', str(recorded), '/copy',
         '--type', '/copy:=wta_pruner_msgs/msg/ForecastArray', '--count', str(len(inputs)),
         '--duration', '60'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(1.0)
        replay = subprocess.run(
            [installed_executable('wta_pruner'), 'replay', str(log), '--rate', '4',
             '--topics', DEFAULT_INPUT_TOPIC, '--remap', f'{DEFAULT_INPUT_TOPIC}:=/copy',
             '--wait-for-subscribers', '20'], capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        assert '/copy' in replay.stdout
        out, err = recorder.communicate(timeout=60)
    finally:
        if recorder.poll() is None:
            recorder.kill()
    assert recorder.returncode == 0, err
    assert f'{len(inputs):8d}  /copy' in out
    copies = list(read_forecasts(LogReader(str(recorded)), '/copy'))
    assert [m.header for _, m in copies] == [m.header for _, m in inputs]
    assert all(log_message.log_time_ns > 0 for log_message, _ in copies)


@pytest.fixture(scope='module')
def bad_inputs(tmp_path_factory):
    """Return a folder with the simulated log ``in.mcap`` and an ``empty`` folder."""
    folder = tmp_path_factory.mktemp('bad_inputs')
    (folder / 'empty').mkdir()
    write_simulated_log(str(folder / 'in.mcap'), SimulationConfig(duration_s=6.0))
    return folder


@pytest.mark.parametrize('arguments, message', [
    (['replay', 'missing.mcap'], 'missing.mcap: no such file'),
    (['replay', '{dir}'], 'is a directory, not an MCAP file'),
    # evaluate takes a folder of logs (issue 22): one without any is the error.
    (['evaluate', '{dir}/empty'], 'a folder without .mcap logs'),
    (['replay', '/dev/null'], '/dev/null: not a regular file'),
    (['replay', '{log}', '--topics', '/nope'], 'no topic /nope'),
    (['replay', '{log}', '--rate', '0'], '--rate: must be > 0'),
])
def test_cli_errors_are_one_line(bad_inputs, installed_executable, ros_domain, arguments,
                                 message):
    log = bad_inputs / 'in.mcap'
    command = [installed_executable('wta_pruner')] + [a.format(log=log, dir=bad_inputs)
                                                      for a in arguments]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert 'Traceback' not in result.stderr and message in lines[-1]
    if arguments[-1] != '0':  # argparse prints its usage before a usage error
        assert len(lines) == 1


def _log_with_gaps(path, log_times_s):
    from wta_pruner.tooling.mcap_log import LogWriter
    from wta_pruner.tooling.simulated_log import forecast_message
    with LogWriter(str(path)) as writer:
        for index, log_time_s in enumerate(log_times_s):
            writer.write(DEFAULT_INPUT_TOPIC, forecast_message(1, 4, seed=index),
                         int(log_time_s * 1e9))
    return str(path)


def test_replay_plays_a_gap_in_log_time_as_at_most_max_gap(tmp_path, installed_executable,
                                                           ros_domain):
    log = _log_with_gaps(tmp_path / 'gap.mcap', [0.0, 700.0, 700.1])
    started = time.monotonic()
    result = subprocess.run([installed_executable('wta_pruner'), 'replay', log,
                             '--max-gap', '0.5'], capture_output=True, text=True, timeout=60)
    elapsed_s = time.monotonic() - started
    assert result.returncode == 0, result.stderr
    assert 'a gap in log time over 0.5 s is played as 0.5 s' in result.stdout
    assert f'       3  {DEFAULT_INPUT_TOPIC}' in result.stdout
    assert 'cut 1 gaps in log time, 699.500 s of log time left out' in result.stdout
    assert elapsed_s < 30.0


@pytest.mark.parametrize('signal_name, wait_option', [
    ('SIGTERM', []), ('SIGINT', []),
    ('SIGTERM', ['--wait-for-subscribers', '600']),  # waiting for a subscriber that never comes
])
def test_replay_stops_soon_on_a_signal_while_it_waits(tmp_path, installed_executable,
                                                      ros_domain, signal_name, wait_option):
    import signal
    log = _log_with_gaps(tmp_path / 'gap.mcap', [0.0, 600.0])
    process = subprocess.Popen(
        [installed_executable('wta_pruner'), 'replay', log, '--max-gap', 'inf', *wait_option],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first_line = process.stdout.readline()  # said once the player is set up
        assert 'a gap in log time over inf s is played as inf s' in first_line
        time.sleep(1.0)  # into the 600 s wait
        assert process.poll() is None
        sent = time.monotonic()
        process.send_signal(getattr(signal, signal_name))
        out, err = process.communicate(timeout=30)
        elapsed_s = time.monotonic() - sent
    finally:
        if process.poll() is None:
            process.kill()
    print(f'replay ended {elapsed_s:.3f} s after {signal_name}')
    assert 'Traceback' not in err, err
    expected = {'SIGTERM': (0, 143), 'SIGINT': (0, 130)}[signal_name]
    assert process.returncode in expected, (process.returncode, err)
    assert elapsed_s < 5.0  # within 1 s when the machine is not loaded


def test_a_log_on_a_pipe_is_not_reported_missing(tmp_path, installed_executable, ros_domain):
    log = _log_with_gaps(tmp_path / 'one.mcap', [0.0])
    with open(log, 'rb') as data:
        piped = subprocess.Popen(['cat'], stdin=data, stdout=subprocess.PIPE)
        result = subprocess.run([installed_executable('wta_pruner'), 'replay', '/dev/stdin'],
                                stdin=piped.stdout, capture_output=True, text=True, timeout=60)
        piped.stdout.close()
        piped.wait()
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        'wta_pruner replay: error: /dev/stdin: not a regular file (MCAP logs are read by '
        'seeking: save a pipe or device to a file first)']
    # Redirected from a file, /dev/stdin is that file: it is read.
    with open(log, 'rb') as data:
        result = subprocess.run([installed_executable('wta_pruner'), 'replay', '/dev/stdin'],
                                stdin=data, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


def test_replay_says_its_default_max_gap_on_start(tmp_path, installed_executable, ros_domain):
    log = _log_with_gaps(tmp_path / 'one.mcap', [0.0])
    result = subprocess.run([installed_executable('wta_pruner'), 'replay', log],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert 'a gap in log time over 5 s is played as 5 s (--max-gap)' in result.stdout


def test_the_command_line_does_not_import_torch_to_parse(python_executable):
    # Torch costs a second to import and half a second to unload: replay, record and
    # simulate never need it, and replay must end within a second of a signal.
    check = ('import sys; from wta_pruner.cli.main import build_parser; build_parser(); '
             'print("torch" in sys.modules)')
    result = subprocess.run([python_executable, '-c', check], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == 'False'

"""The colcon install layout that ros2 run relies on, and the command line tools."""

import os
import pathlib
import subprocess
import time
from xml.etree import ElementTree

from ament_index_python.packages import get_package_prefix, get_package_share_directory
import pytest

from wta_pruner.ros.log_data import read_forecasts
from wta_pruner.ros.mcap_log import LogReader
from wta_pruner.ros.node import DEFAULT_INPUT_TOPIC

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
    subprocess.run([installed_executable('wta_pruner'), 'simulate', '--out', str(log),
                    '--duration', '8'], check=True, capture_output=True, timeout=60)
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


@pytest.mark.parametrize('arguments, message', [
    (['replay', 'missing.mcap'], 'no such file'),
    (['replay', '{log}', '--topics', '/nope'], 'no topic /nope'),
    (['replay', '{log}', '--rate', '0'], '--rate: must be > 0'),
])
def test_cli_errors_are_one_line(tmp_path, installed_executable, ros_domain, arguments,
                                 message):
    log = tmp_path / 'in.mcap'
    subprocess.run([installed_executable('wta_pruner'), 'simulate', '--out', str(log),
                    '--duration', '6'], check=True, capture_output=True, timeout=60)
    command = [installed_executable('wta_pruner')] + [a.format(log=log) for a in arguments]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert 'Traceback' not in result.stderr and message in lines[-1]
    if arguments[-1] != '0':  # argparse prints its usage before a usage error
        assert len(lines) == 1

"""Forecast logs from tracks, the online forecaster node, and the commands around them."""

import contextlib
import io
import os
import pathlib
import subprocess
from unittest import mock

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import pytest

from wta_pruner.ros.conversions import float32_values, stamp_to_ns
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC
from wta_pruner.tooling.log_data import load_tracks, read_forecasts
from wta_pruner.tooling.mcap_log import LogReader
from wta_pruner.workbench.datasets import Track
from wta_pruner.workbench.forecast_log import write_forecast_log
from wta_pruner.workbench.forecaster import ForecasterConfig, save_model, train_forecaster
from wta_pruner_msgs.msg import ForecastArray

pytestmark = pytest.mark.slow  # training

ETH_UCY = pathlib.Path(__file__).resolve().parents[2] / 'shared' / 'data' / 'eth_ucy'
CONFIG = ForecasterConfig(num_modes=8, hidden=32)


def walking_tracks(count=12, seed=0, steps=40, step=0.4):
    """Pedestrians walking straight or curving, entering at different times."""
    rng = np.random.default_rng(seed)
    tracks = []
    for index in range(count):
        start = int(rng.integers(0, 10))
        length = int(rng.integers(22, steps))
        heading = rng.uniform(-np.pi, np.pi) + rng.choice([-0.05, 0.0, 0.05]) * np.arange(
            length)
        velocity = rng.uniform(0.8, 1.5) * np.stack([np.cos(heading), np.sin(heading)], -1)
        positions = rng.uniform(-10, 10, 2) + np.cumsum(velocity * step, axis=0)
        tracks.append(Track(f'scene/{index}', 2, (start + np.arange(length)) * step,
                            positions, 'scene'))
    return tracks


@pytest.fixture(scope='module')
def model_and_log(tmp_path_factory):
    from wta_pruner.workbench.datasets import make_windows
    tracks = walking_tracks()
    windows = make_windows(tracks, 8, 12)
    model = train_forecaster((windows.history, windows.future),
                             (windows.history[:40], windows.future[:40]), CONFIG, epochs=2,
                             progress=None)[0]
    folder = tmp_path_factory.mktemp('forecaster')
    save_model(model, str(folder / 'model'))
    log = str(folder / 'forecasts.mcap')
    counts = write_forecast_log(log, model, tracks)
    return model, str(folder / 'model'), log, tracks, counts


def test_forecast_log_has_forecasts_at_every_full_history_and_the_truth(model_and_log):
    model, _, log, tracks, counts = model_and_log
    reader = LogReader(log)
    history = load_tracks(reader)
    messages = list(read_forecasts(reader))
    assert len(messages) == counts['forecast_messages'] > 10
    by_id = {t.agent_id: t for t in tracks}
    checked = 0
    for _, msg in messages:
        stamp = stamp_to_ns(msg.header.stamp)
        for agent in msg.agents:
            assert agent.num_modes == 8 and agent.num_steps == 12
            assert len(agent.covariances) == 8 * 12 * 3
            track = by_id[agent.agent_id]
            # The forecast instant is an observation; current_pose is the agent there.
            truth, valid = history.futures([agent.agent_id], stamp, 400_000_000, 12)
            past, _ = history.futures([agent.agent_id], stamp - 400_000_000, 400_000_000, 1)
            assert past[0, 0] == pytest.approx([agent.current_pose.position.x,
                                                agent.current_pose.position.y], abs=1e-4)
            # Ground truth from the log equals the track's own next positions.
            now = int(np.argmin(np.abs(track.positions - past[0, 0]).sum(axis=1)))
            expected = track.positions[now + 1:now + 13]
            np.testing.assert_allclose(truth[0, :len(expected)], expected, atol=1e-4)
            assert valid[0].sum() == len(expected)
            checked += 1
    assert checked == counts['agent_forecasts']


def test_foxglove_decodes_the_forecast_log(model_and_log):
    log = model_and_log[2]
    with open(log, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        topics = {}
        for _, channel, _, message in reader.iter_decoded_messages():
            topics.setdefault(channel.topic, []).append(message)
    forecasts = topics[DEFAULT_INPUT_TOPIC]
    assert len(forecasts) == model_and_log[4]['forecast_messages']
    assert len(forecasts[0].agents[0].probabilities) == 8
    assert len(topics['/tracks']) == model_and_log[4]['track_messages']


def test_online_chain_tracks_forecaster_pruner(tmp_path, model_and_log, ros,
                                               installed_executable):
    _, model_dir, log, _, counts = model_and_log
    offline = [msg for _, msg in read_forecasts(LogReader(log))]
    # Keep-last histories deeper than the replay's 39 forecasts: on a loaded machine a
    # reader ran more than 10 behind and the writer's history of 10 dropped the rest
    # (CI, 22 of 39 pruned); every forecast must still be pruned.
    forecaster = subprocess.Popen(
        [installed_executable('forecaster_node'), '--ros-args', '-p',
         f'model_path:={model_dir}', '-p', 'qos_depth:=64'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pruner = subprocess.Popen(
        [installed_executable('wta_pruner_node'), '--ros-args', '-p', 'num_modes:=3', '-p',
         'qos_depth:=64', '-p', 'input_queue_depth:=64'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        forecasts = ros.collect(ForecastArray, DEFAULT_INPUT_TOPIC)
        pruned = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
        ros.wait_for_publishers(timeout_s=30.0)
        # The pruner's subscription to the forecasts discovered too (they are volatile:
        # on a loaded machine the first ones went by before it matched).
        ros.wait_for(lambda: any(info.node_name == 'wta_pruner' for info in
                                 ros.node.get_subscriptions_info_by_topic(
                                     DEFAULT_INPUT_TOPIC)),
                     timeout_s=30.0, what="the pruner's subscription to the forecasts")
        # At 8 times log speed: the subscriptions' queues hold the whole log (tracks 100,
        # forecasts 64), so a node that falls behind still loses no message.
        replay = subprocess.run(
            [installed_executable('wta_pruner'), 'replay', log, '--topics', '/tracks',
             '--rate', '8', '--wait-for-subscribers', '30'],
            capture_output=True, text=True, timeout=120)
        assert replay.returncode == 0, replay.stderr
        ros.wait_for(lambda: len(pruned) >= len(offline), timeout_s=30.0,
                     what=f'pruned forecasts for every forecast (have {len(forecasts)} '
                          f'forecasts, {len(pruned)} pruned of {len(offline)})')
    finally:
        for process in (forecaster, pruner):
            process.terminate()
            try:
                process.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()  # never leave a node behind on a test's domain
                process.communicate()
    assert len(forecasts) == len(offline) == counts['forecast_messages']
    for online, expected in zip(forecasts, offline):
        assert online.header == expected.header
        assert [a.agent_id for a in online.agents] == [a.agent_id for a in expected.agents]
        np.testing.assert_allclose(float32_values(online.agents[0].offsets),
                                   float32_values(expected.agents[0].offsets), atol=1e-3)
    assert all(a.num_modes == 3 for msg in pruned for a in msg.agents)
    assert [m.header for m in pruned] == [m.header for m in offline]


def test_commands_train_and_forecast_from_csv(tmp_path, installed_executable):
    rows = ['t,agent_id,x,y,agent_type']
    for track in walking_tracks(count=10, seed=3):
        rows += [f'{t:.2f},{track.agent_id},{x:.3f},{y:.3f},pedestrian'
                 for t, (x, y) in zip(track.times, track.positions)]
    csv = tmp_path / 'tracks.csv'
    csv.write_text('\n'.join(rows) + '\n')
    tool = installed_executable('wta_pruner')
    trained = subprocess.run([tool, 'train-forecaster', '--tracks', str(csv), '--out',
                              str(tmp_path / 'model'), '--modes', '8', '--hidden', '32',
                              '--epochs', '2', '--split', 'agent'],
                             capture_output=True, text=True, timeout=300)
    assert trained.returncode == 0, trained.stderr
    assert 'modes win on validation' in trained.stdout
    assert 'epoch 2/2' in trained.stderr  # the progress bar
    forecast = subprocess.run([tool, 'forecast', '--model', str(tmp_path / 'model'),
                               '--tracks', str(csv), '--out', str(tmp_path / 'f.mcap')],
                              capture_output=True, text=True, timeout=300)
    assert forecast.returncode == 0, forecast.stderr
    assert LogReader(str(tmp_path / 'f.mcap')).message_counts[DEFAULT_INPUT_TOPIC] > 0
    report = subprocess.run([tool, 'wta-report', str(tmp_path / 'f.mcap'), '--json',
                             str(tmp_path / 'r.json')], capture_output=True, text=True,
                            timeout=300)
    assert report.returncode == 0, report.stderr
    assert 'redundant' in report.stdout and (tmp_path / 'r.json').is_file()
    (tmp_path / 'model' / 'weights.npz').write_bytes(b'tampered')
    # The command the forecast above ran, in this process: a fourth start of torch
    # would cost seconds (main() sets the math libraries' variables: restored after).
    from wta_pruner.cli.main import main
    errors = io.StringIO()
    with mock.patch.dict(os.environ), contextlib.redirect_stdout(io.StringIO()), \
            contextlib.redirect_stderr(errors):
        code = main(['forecast', '--model', str(tmp_path / 'model'), '--tracks', str(csv),
                     '--out', str(tmp_path / 'g.mcap')])
    assert code == 2
    assert 'do not match the hash' in errors.getvalue()
    assert len(errors.getvalue().strip().splitlines()) == 1
    assert not (tmp_path / 'g.mcap').exists()


@pytest.mark.skipif(not ETH_UCY.is_dir(), reason=f'ETH/UCY data not found at {ETH_UCY}')
def test_real_eth_split_trains_and_shows_redundant_modes(tmp_path):
    from wta_pruner.workbench.fleet import wta_report_of_logs
    from wta_pruner.workbench.datasets import eth_ucy_split, make_windows
    parts = eth_ucy_split(str(ETH_UCY), 'eth')
    train = make_windows(parts['train'], 8, 12)
    val = make_windows(parts['val'], 8, 12)
    model = train_forecaster((train.history[::10], train.future[::10]),
                             (val.history[::10], val.future[::10]),
                             ForecasterConfig(hidden=64), epochs=3, progress=None)[0]
    log = str(tmp_path / 'eth.mcap')
    # Every other test track: some 1300 agents over the whole split's time, half the cost.
    write_forecast_log(log, model, parts['test'][::2])
    report = wta_report_of_logs([log])
    assert report['agents'] > 1000
    # The WTA failure: most modes end within 1 m of a higher-weighted one.
    assert report['redundant_modes_within_1m'] > 16
    assert report['oracle']['min_fde'] < report['greedy']['min_fde']

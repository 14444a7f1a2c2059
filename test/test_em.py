"""One-step EM: responsibilities, the probability head, its fit, its file and the node."""

import json

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.parameter import Parameter
import torch

from wta_pruner.pruner.em_head import HeadConfig, HeadError, load_head, rescore, save_head
from wta_pruner.ros.conversions import float32_values, forecast_frame_to_msg
from wta_pruner.ros.interfaces import DEFAULT_INPUT_TOPIC, DEFAULT_OUTPUT_TOPIC
from wta_pruner.ros.node import WtaPrunerNode
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import simulate, SimulationConfig
from wta_pruner.workbench.em import clustered, entropy, responsibilities, trajectory_log_likelihood
from wta_pruner.workbench.em_fit import fit_head, head_data, split_by_track
from wta_pruner.workbench.head_model import ProbabilityHead, soft_cross_entropy
from wta_pruner.workbench.log_truth import logs_with_truth
from wta_pruner_msgs.msg import ForecastArray

SIM = SimulationConfig(seed=1, duration_s=60.0)


def gaussian(point, mean, sx, sy, rho):
    dx, dy = (point[0] - mean[0]) / sx, (point[1] - mean[1]) / sy
    q = (dx * dx + dy * dy - 2 * rho * dx * dy) / (1 - rho * rho)
    return np.exp(-0.5 * q) / (2 * np.pi * sx * sy * np.sqrt(1 - rho * rho))


def test_responsibilities_match_a_direct_computation():
    positions = np.array([[[[0.0, 0.0]], [[1.0, 0.5]], [[3.0, -1.0]]]])  # (1, 3, 1, 2)
    covariances = np.array([[[[1.0, 0.5, 0.3]], [[0.7, 1.2, -0.2]], [[2.0, 2.0, 0.0]]]])
    probabilities = np.array([[0.2, 0.5, 0.3]])
    truth = np.array([[[0.8, 0.1]]])
    direct = np.array([p * gaussian(truth[0, 0], positions[0, k, 0], *covariances[0, k, 0])
                       for k, p in enumerate(probabilities[0])])
    got = responsibilities(positions, probabilities, covariances, truth, np.ones((1, 1), bool))
    np.testing.assert_allclose(got[0], direct / direct.sum(), rtol=1e-12)
    # Without covariances, the fixed sigma; invalid steps are ignored.
    loglik = trajectory_log_likelihood(positions, None, truth, np.zeros((1, 1), bool))
    np.testing.assert_array_equal(loglik, 0.0)


def test_responsibilities_stay_finite_where_the_direct_product_underflows():
    rng = np.random.default_rng(0)
    truth = np.cumsum(rng.normal(size=(1, 80, 2)), axis=1)
    positions = truth[:, None] + rng.normal(0, 0.5, (1, 4, 80, 2))
    positions[0, 2] = truth[0] + 0.3  # the closest by far, yet each step only ~1e-14
    covariances = np.tile([0.05, 0.05, 0.0], (1, 4, 80, 1))
    probabilities = np.array([[0.4, 0.3, 0.2, 0.1]])
    direct = np.prod([[gaussian(truth[0, t], positions[0, k, t], 0.05, 0.05, 0.0)
                       for t in range(80)] for k in range(4)], axis=1)
    assert np.all(direct == 0.0)  # the naive product underflows
    got = responsibilities(positions, probabilities, covariances, truth, np.ones((1, 80), bool))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, [[0.0, 0.0, 1.0, 0.0]], atol=1e-12)


def test_higher_temperature_gives_higher_entropy():
    rng = np.random.default_rng(2)
    positions = rng.normal(0, 2, (20, 16, 12, 2))
    truth = rng.normal(0, 2, (20, 12, 2))
    covariances = np.tile([0.5, 0.5, 0.0], (20, 16, 12, 1))
    probabilities = rng.dirichlet(np.ones(16), 20)
    valid = np.ones((20, 12), bool)
    entropies = [entropy(responsibilities(positions, probabilities, covariances, truth, valid,
                                          temperature=t)).mean() for t in (1, 3, 10, 30, 1e6)]
    assert all(a < b for a, b in zip(entropies, entropies[1:]))
    # At an infinite temperature the E-step gives back the prior.
    np.testing.assert_allclose(responsibilities(positions, probabilities, covariances, truth,
                                                valid, temperature=1e12), probabilities)
    with pytest.raises(ValueError):
        responsibilities(positions, probabilities, covariances, truth, valid, temperature=0)


def random_forecasts(rng, count=5, modes=8, steps=6):
    positions = np.cumsum(rng.normal(0, 1, (count, modes, steps, 2)), axis=2)
    return (positions, rng.dirichlet(np.ones(modes), count), rng.normal(size=(count, 2)),
            rng.uniform(-3, 3, count))


def test_untrained_head_is_the_identity_and_any_head_is_order_equivariant():
    rng = np.random.default_rng(4)
    positions, probabilities, current, headings = random_forecasts(rng)
    config = HeadConfig(num_modes=8, num_steps=6)
    module = ProbabilityHead(config)
    np.testing.assert_allclose(rescore(module.to_head(), positions, probabilities, current,
                                       headings), probabilities, rtol=1e-5)
    torch.manual_seed(0)
    for parameter in module.parameters():
        torch.nn.init.normal_(parameter)
    head = module.to_head()
    new = rescore(head, positions, probabilities, current, headings)
    assert not np.allclose(new, probabilities, atol=1e-3)
    order = rng.permutation(8)
    permuted = rescore(head, positions[:, order], probabilities[:, order], current, headings)
    np.testing.assert_allclose(permuted, new[:, order], rtol=1e-4, atol=1e-7)
    with pytest.raises(HeadError, match='K=8, T=6'):
        rescore(head, positions[:, :, :5], probabilities, current, headings)


@pytest.fixture(scope='module')
def simulated_head(tmp_path_factory):
    folder = tmp_path_factory.mktemp('em')
    log = str(folder / 'sim.mcap')
    write_simulated_log(log, SIM)
    data, _ = head_data(logs_with_truth([log]))
    train, val = split_by_track(data, 0.3, seed=0)
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    head, report = fit_head(train, val, config, temperatures=(1.0, 10.0), epochs=15,
                            criterion='mixture', progress=None)
    save_head(head, str(folder / 'head'))
    return head, report, str(folder / 'head'), log


def test_a_short_fit_lowers_the_validation_nll(simulated_head):
    # On the K-mode NLL: the demo scenes' NMS picks hardly move with the weights.
    head, report, _, _ = simulated_head
    assert report.temperature in (1.0, 10.0)
    assert report.val_nll_after < report.val_nll_before - 0.05
    assert report.entropy_nats > 0.0
    # The file records what the head was trained for and on.
    assert head.config.num_modes == 64 and len(head.config.data_hash) == 64
    assert head.config.training['val_nll_after'] == pytest.approx(report.val_nll_after)


def test_the_fit_lowers_the_validation_soft_cross_entropy(simulated_head):
    head, report, _, log = simulated_head
    data, _ = head_data(logs_with_truth([log]))
    _, val = split_by_track(data, 0.3, seed=0)
    targets = torch.from_numpy(responsibilities(
        val.positions, val.probabilities, val.covariances, val.truth, val.valid,
        temperature=report.temperature))
    new = val.rescored(head)
    before = soft_cross_entropy(torch.log(torch.from_numpy(val.probabilities)), targets)
    after = soft_cross_entropy(torch.log(torch.from_numpy(new)), targets)
    assert float(after) < float(before) - 0.01


def test_head_file_round_trip_and_refusals(simulated_head, tmp_path):
    head, _, path, _ = simulated_head
    loaded = load_head(path)
    rng = np.random.default_rng(1)
    positions, probabilities, current, headings = random_forecasts(rng, modes=64,
                                                                   steps=SIM.num_steps)
    np.testing.assert_array_equal(rescore(loaded, positions, probabilities, current, headings),
                                  rescore(head, positions, probabilities, current, headings))
    with pytest.raises(HeadError, match='missing'):
        load_head(str(tmp_path))
    broken = tmp_path / 'broken'
    save_head(head, str(broken))
    (broken / 'weights.npz').write_bytes(b'xx' + (broken / 'weights.npz').read_bytes()[2:])
    with pytest.raises(HeadError, match='do not match the hash'):
        load_head(str(broken))
    record = json.loads((broken / 'head.json').read_text())
    record['config']['format_version'] = 99
    (broken / 'head.json').write_text(json.dumps(record))
    with pytest.raises(HeadError, match='format 99'):
        load_head(str(broken))


def test_node_rescores_with_a_head_and_handles_misfits(simulated_head, ros, ros_context,
                                                       tmp_path):
    head, _, path, _ = simulated_head
    ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('em_head_path', value=path), Parameter('selection', value='greedy'),
        Parameter('diagnostics_period_s', value=0.2)]))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    publisher = ros.pruner_input_publisher()
    ros.wait_for_publishers()
    frame = simulate(SIM).forecasts[2]
    msg = forecast_frame_to_msg(frame, 'map')

    def send(message):
        before = len(outputs)
        publisher.publish(message)
        ros.wait_for(lambda: len(outputs) > before, what='an output')
        return outputs[-1]

    rescored = send(msg)
    assert rescored.selection == 'em+greedy'
    expected = rescore(head, frame.positions.astype(np.float64),
                       frame.probabilities.astype(np.float64), frame.poses[:, :2],
                       frame.poses[:, 2], frame.covariances.astype(np.float32),
                       frame.agent_types)
    top = np.sort(expected[0])[::-1][:6]
    np.testing.assert_allclose(float32_values(rescored.agents[0].probabilities),
                               top / top.sum(), rtol=1e-4)

    short = forecast_frame_to_msg(frame, 'map')
    for agent in short.agents:  # a forecast of another horizon than the head's
        agent.offsets = agent.offsets[:64 * 10 * 2]
        agent.covariances = agent.covariances[:0]
        agent.num_steps = 10
    passed = send(short)
    assert passed.selection == 'greedy' and len(passed.agents) == len(short.agents)

    def counted():
        values = ros.diagnostic_values(diagnostics)
        return values.get('agents_not_rescored_head_mismatch') == str(len(short.agents))
    ros.wait_for(counted, what='the misfit count on diagnostics')

    assert all(r.successful for r in ros.set_parameters({'strict': True}))
    assert len(send(short).agents) == 0
    (refused,) = ros.set_parameters({'em_head_path': str(tmp_path / 'nothing')})
    assert not refused.successful and 'not an EM head' in refused.reason
    assert all(r.successful for r in ros.set_parameters({'em_head_path': ''}))
    assert send(msg).selection == 'greedy'


def test_evaluating_the_node_output_equals_offline_evaluation(simulated_head, ros, ros_context,
                                                              tmp_path):
    from wta_pruner.workbench.log_commands import evaluate_logs
    from wta_pruner.tooling.mcap_log import LogReader, LogWriter
    from wta_pruner.tooling.transport import LogPlayer, TopicRecorder
    head, _, _, log = simulated_head
    # With a calibration for NMS: the node applies it as evaluate does.
    calibrated = load_head(simulated_head[2])
    calibrated.config.calibration = {'nms': 1.7}
    head_path = str(tmp_path / 'calibrated_head')
    save_head(calibrated, head_path)
    ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('em_head_path', value=head_path), Parameter('selection', value='nms'),
        Parameter('num_modes', value=5), Parameter('nms_distance_m', value=1.0),
        # Queues longer than the log: on a loaded machine the node falls behind a replay at
        # 20x, and what this test compares must not lose a message to keep-last.
        Parameter('qos_depth', value=1000), Parameter('input_queue_depth', value=1000)]))
    recorded = str(tmp_path / 'node_output.mcap')
    reader = LogReader(log)
    expected = reader.message_counts[DEFAULT_INPUT_TOPIC]
    with LogWriter(recorded) as writer:
        recorder = TopicRecorder(ros.node, writer, [DEFAULT_OUTPUT_TOPIC, '/tracks'], types={
            DEFAULT_OUTPUT_TOPIC: 'wta_pruner_msgs/msg/ForecastArray',
            '/tracks': 'wta_pruner_msgs/msg/AgentStateArray'}, depth=1000)
        player = LogPlayer(ros.node, reader, rate=20.0, depth=1000)
        assert player.wait_for_subscribers(20.0) and recorder.wait_for_publishers(20.0)
        player.play()
        # The tracks too: the truth of the last forecasts is in tracks replayed after them,
        # and closing before they arrive cuts those futures short (a flaky mismatch).
        tracks = reader.message_counts['/tracks']
        ros.wait_for(lambda: recorder.counts[DEFAULT_OUTPUT_TOPIC] >= expected
                     and recorder.counts.get('/tracks', 0) >= tracks,
                     what='every output and track recorded')
        recorder.close()
    offline = evaluate_logs([log], head=head_path, direct_paths=[recorded], num_modes=5,
                            nms_distance=1.0, num_resamples=50)
    rows = {row['method']: row for row in offline['rows']}
    from_node, computed = rows['direct-5'], rows['NMS+EM']
    assert from_node['agents'] == computed['agents'] > 100
    for key in ('brier_min_fde', 'min_ade', 'min_fde', 'miss', 'nll', 'nll_top1',
                'mass_within', 'ece'):
        assert from_node[key]['mean'] == pytest.approx(computed[key]['mean'], rel=1e-4,
                                                       abs=1e-4), key
    # The calibration changed the published probabilities, not the kept modes.
    uncalibrated = {row['method']: row for row in evaluate_logs(
        [log], head=head, num_modes=5, nms_distance=1.0, num_resamples=10,
        methods=['nms'])['rows']}['NMS+EM']
    assert uncalibrated['min_fde']['mean'] == pytest.approx(computed['min_fde']['mean'])
    assert uncalibrated['ece']['mean'] != pytest.approx(computed['ece']['mean'], abs=1e-4)


def test_clustered_targets_go_to_the_mode_a_selection_keeps():
    # Final points on a line: A 0 m (0.4), B 0.5 m (0.3), C 10 m (0.2), D 10.5 m (0.1).
    positions = np.zeros((1, 4, 2, 2))
    positions[0, :, -1, 0] = [0.0, 0.5, 10.0, 10.5]
    probabilities = np.array([[0.4, 0.3, 0.2, 0.1]])
    weights = np.array([[0.1, 0.6, 0.05, 0.25]])
    np.testing.assert_allclose(clustered(weights, positions, probabilities, 1.0),
                               [[0.7, 0.0, 0.3, 0.0]])
    # A chain climbs to its top: G (0.2) -> F (0.3) -> E (0.5), E not within 1 m of G.
    chain = np.zeros((1, 3, 1, 2))
    chain[0, :, -1, 0] = [0.0, 0.9, 1.8]
    got = clustered(np.array([[0.2, 0.3, 0.5]]), chain, np.array([[0.5, 0.3, 0.2]]), 1.0)
    np.testing.assert_allclose(got, [[1.0, 0.0, 0.0]])
    # Equal weights: the lower index keeps; nothing within the distance: unchanged.
    np.testing.assert_allclose(clustered(weights, positions, np.full((1, 4), 0.25), 1.0),
                               [[0.7, 0.0, 0.3, 0.0]])
    np.testing.assert_allclose(clustered(weights, positions, probabilities, 0.1), weights)
    rng = np.random.default_rng(3)
    many = rng.dirichlet(np.ones(16), 8)
    moved = clustered(many, rng.normal(0, 2, (8, 16, 3, 2)), rng.dirichlet(np.ones(16), 8), 1.5)
    np.testing.assert_allclose(moved.sum(axis=1), 1.0)
    assert (moved >= 0).all()
    # Agents are independent: more than one block of agents gives the same as each alone.
    weights = rng.dirichlet(np.ones(8), 2100)
    paths, priors = rng.normal(0, 2, (2100, 8, 2, 2)), rng.dirichlet(np.ones(8), 2100)
    np.testing.assert_array_equal(clustered(weights, paths, priors, 1.5), np.concatenate(
        [clustered(weights[i:i + 700], paths[i:i + 700], priors[i:i + 700], 1.5)
         for i in range(0, 2100, 700)]))

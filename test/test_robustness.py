"""The node never dies of its input: the defects found by probing, one test each."""

import json
import os
import subprocess

from diagnostic_msgs.msg import DiagnosticArray
from node_helpers import assert_planner_ready, publish_and_receive
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
import torch

from wta_pruner.pruner import methods as registry, pipeline
from wta_pruner.pruner.budget import CostModel
from wta_pruner.pruner.em_head import HeadConfig, HeadError, load_head, rescore, save_head
from wta_pruner.pruner.pipeline import PruningConfig
from wta_pruner.ros.conversions import float32_field, float32_values, heading_of
from wta_pruner.ros.forecast_cdr import decode_forecast_array
from wta_pruner.ros.node import WtaPrunerNode
from wta_pruner.ros.pruning import CdrOutput, prune_forecast_array
from wta_pruner.tooling.processes import start_node, stop_node
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner.workbench.head_model import ProbabilityHead
from wta_pruner_msgs.msg import AgentForecast, ForecastArray

STEPS = 12  # forecast_message: K = 64, time step 0.1 s


def random_head(path, num_steps=STEPS, step_s=0.1, seed=0):
    """Save a head with random weights (far from the identity) and return it."""
    torch.manual_seed(seed)
    module = ProbabilityHead(HeadConfig(num_modes=64, num_steps=num_steps, step_s=step_s))
    for parameter in module.parameters():
        torch.nn.init.normal_(parameter, std=0.3)
    head = module.to_head()
    save_head(head, str(path))
    return head


# 1. A legal forecast killed the node when an EM head was loaded.
def test_zero_weights_rescore_and_bad_poses_are_rejected_with_a_head(captured, tmp_path):
    head = random_head(tmp_path / 'head')
    node = captured(em_head_path=str(tmp_path / 'head'), selection='nms', num_modes=5)
    msg = forecast_message(4, STEPS, seed=1)
    zeros = float32_values(msg.agents[0].probabilities).copy()
    zeros[::3] = 0.0  # a float32 softmax gives exact zeros
    msg.agents[0].probabilities = float32_field(zeros)
    msg.agents[1].current_pose.position.x = float('nan')
    msg.agents[2].current_pose.position.y = 1e300
    output = node.prune(msg)
    assert [a.agent_id for a in output.agents] == ['agent_0', 'agent_3']
    assert output.selection == 'em+nms(2.5 m)'
    assert_planner_ready(output)
    values = node.diagnostics()
    assert values['rejected_invalid_current_pose'] == '2'
    assert values['agents_rescored'] == '2' and values['exceptions'] == '0'
    # The zero-weight modes were rescored, not dropped: the head's weights, renormalised.
    agent = msg.agents[0]
    pose = agent.current_pose
    new = rescore(head, float32_values(agent.offsets).reshape(1, 64, STEPS, 2),
                  zeros[None], np.zeros((1, 2)), np.array([heading_of(pose)]))
    assert np.isfinite(new).all() and np.all(new[0, ::3] == 0.0)
    assert new.sum() == pytest.approx(1.0) and not np.allclose(new[0], zeros / zeros.sum())


# 2. Heads that passed "validated on load" and then killed the node.
def tampered(path, head_path, change_config=None, change_weights=None):
    """
    Copy a head folder with a change, the weights' hash recomputed.

    ``change_weights`` changes the dict of arrays in place; the weights are written again
    with numpy's own ``np.savez``, whatever their dtypes.
    """
    import hashlib
    import shutil
    shutil.copytree(head_path, path)
    record = json.loads((path / 'head.json').read_text())
    if change_weights is not None:
        with np.load(path / 'weights.npz') as saved:
            arrays = {name: saved[name] for name in saved.files}
        change_weights(arrays)
        np.savez(path / 'weights.npz', **arrays)
    if change_config is not None:
        change_config(record['config'])
    record['weights_sha256'] = hashlib.sha256((path / 'weights.npz').read_bytes()).hexdigest()
    (path / 'head.json').write_text(json.dumps(record))
    return str(path)


def set_in(name, value):
    return lambda config: config.__setitem__(name, value)


def as_dtype(name, dtype, value=None):
    """Change array ``name`` to ``dtype`` (holding ``value`` everywhere if given)."""
    def change(arrays):
        array = arrays[name].astype(dtype)
        if value is not None:
            array[...] = value
        arrays[name] = array
    return change


@pytest.mark.parametrize('label, change_config, change_weights, message', [
    ('nan weights', None, lambda s: s['mlp.0.weight'].__setitem__((0, 0), float('nan')),
     'NaN or infinite'),
    ('inf bias', None, lambda s: s['mlp.2.bias'].fill(float('inf')), 'NaN or infinite'),
    # Each was cast to float32 before, and became inf or NaN in the model.
    ('float64 1e300', None, as_dtype('mlp.0.weight', np.float64, 1e300), 'float64, not float32'),
    ('complex NaN', None, as_dtype('mlp.2.weight', np.complex64, complex(float('nan'), 0)),
     'complex64, not float32'),
    ('float64 finite', None, as_dtype('mlp.0.bias', np.float64), 'float64, not float32'),
    ('float16', None, as_dtype('mlp.0.bias', np.float16), 'float16, not float32'),
    ('big-endian', None, as_dtype('mlp.0.bias', '>f4'), 'not float32'),
    ('objects', None, as_dtype('mlp.2.bias', object), 'object, not float32'),
    ('integers', None, as_dtype('mlp.2.bias', np.int32), 'int32, not float32'),
    ('wrong shape', None, lambda s: s.__setitem__('mlp.0.bias', s['mlp.0.bias'][:-1]),
     'has shape'),
    ('extra array', None, lambda s: s.__setitem__('extra', np.zeros(1, np.float32)), 'holds'),
    ('missing array', None, lambda s: s.pop('mlp.2.bias'), 'holds'),
    ('nan radius', lambda c: c['density_radii_m'].__setitem__(1, float('nan')), None,
     'density_radii_m'),
    ('zero scale', set_in('position_scale', 0), None, 'position_scale'),
    ('nan step', set_in('step_s', float('nan')), None, 'step_s'),
    ('zero step', set_in('step_s', 0.0), None, 'step_s'),
    ('negative temperature', set_in('temperature', -1.0), None, 'temperature'),
    ('huge hidden', set_in('hidden', 10 ** 9), None, 'hidden'),
    ('bool modes', set_in('num_modes', True), None, 'num_modes'),
    ('string steps', set_in('num_steps', '12'), None, 'num_steps'),
])
def test_every_number_of_a_head_is_checked_on_load(tmp_path, label, change_config,
                                                   change_weights, message):
    random_head(tmp_path / 'good')
    path = tampered(tmp_path / 'bad', tmp_path / 'good', change_config, change_weights)
    with pytest.raises(HeadError, match=message):
        load_head(path)


def test_a_bad_head_at_run_time_is_refused_and_the_previous_one_stays(ros, ros_context,
                                                                      tmp_path):
    random_head(tmp_path / 'good')
    bad = tampered(tmp_path / 'bad', tmp_path / 'good', set_in('step_s', 0.0))
    node = ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('em_head_path', value=str(tmp_path / 'good'))]))
    (result,) = ros.set_parameters({'em_head_path': bad})
    assert not result.successful and 'step_s' in result.reason
    assert node._head is not None and node._head_path == str(tmp_path / 'good')
    (result,) = ros.set_parameters({'em_head_path': '/dev/zero'})
    assert not result.successful and 'not an EM head' in result.reason


# 3. Head read errors other than ValueError escaped.
def test_head_files_that_are_special_or_huge_are_refused(tmp_path):
    random_head(tmp_path / 'good')
    link = tmp_path / 'link'
    link.mkdir()
    (link / 'head.json').write_bytes((tmp_path / 'good' / 'head.json').read_bytes())
    os.symlink('/dev/zero', link / 'weights.npz')
    with pytest.raises(HeadError, match='not a regular file'):
        load_head(str(link))
    fifo = tmp_path / 'fifo'
    fifo.mkdir()
    (fifo / 'weights.npz').write_bytes((tmp_path / 'good' / 'weights.npz').read_bytes())
    os.mkfifo(fifo / 'head.json')  # opening must not wait for a writer
    with pytest.raises(HeadError, match='not a regular file'):
        load_head(str(fifo))
    huge = tmp_path / 'huge'
    huge.mkdir()
    (huge / 'head.json').write_bytes((tmp_path / 'good' / 'head.json').read_bytes())
    with open(huge / 'weights.npz', 'wb') as stream:
        stream.truncate(3 << 30)  # sparse: 3 GB that were read whole before
    with pytest.raises(HeadError, match='more than the'):
        load_head(str(huge))
    folder = tmp_path / 'folder'
    (folder / 'head.json').mkdir(parents=True)
    (folder / 'weights.npz').write_bytes(b'')
    with pytest.raises(HeadError, match='not a regular file|cannot open'):
        load_head(str(folder))


def test_a_head_that_cannot_be_read_stops_the_node_with_one_line(tmp_path, ros_domain,
                                                                 installed_executable):
    random_head(tmp_path / 'good')
    link = tmp_path / 'link'
    link.mkdir()
    (link / 'head.json').write_bytes((tmp_path / 'good' / 'head.json').read_bytes())
    os.symlink('/dev/zero', link / 'weights.npz')
    run = subprocess.run([installed_executable('wta_pruner_node'), '--ros-args', '-p',
                          f'em_head_path:={link}'], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert run.stderr.strip().count('\n') == 0, run.stderr
    assert 'not a regular file' in run.stderr and 'Traceback' not in run.stderr


# 4. The head's time step was never checked.
def test_a_head_for_another_time_step_does_not_rescore(captured, tmp_path):
    random_head(tmp_path / 'head', step_s=0.2)  # forecasts have 0.1 s
    node = captured(em_head_path=str(tmp_path / 'head'), selection='nms')
    output = node.prune(forecast_message(3, STEPS, seed=2))
    assert output.selection == 'nms(2.5 m)'
    assert len(output.agents) == 3
    assert node.diagnostics()['agents_not_rescored_head_mismatch'] == '3'
    assert node.diagnostics()['agents_rescored'] == '0'
    strict = captured(em_head_path=str(tmp_path / 'head'), strict=True)
    assert strict.prune(forecast_message(3, STEPS, seed=2)).agents == []
    assert strict.diagnostics()['rejected_head_mismatch'] == '3'
    random_head(tmp_path / 'close', step_s=0.1 + 1e-6)  # float rounding fits
    close = captured(em_head_path=str(tmp_path / 'close'), selection='nms')
    assert close.prune(forecast_message(3, STEPS, seed=2)).selection == 'em+nms(2.5 m)'


# 6. Non-finite covariances were published for inputs the validation accepts.
def test_huge_but_valid_values_never_publish_non_finite_numbers(captured):
    node = captured(selection='merge', num_modes=1)  # one cluster: every spread counts
    msg = forecast_message(4, STEPS, seed=3)
    covariances = float32_values(msg.agents[0].covariances).reshape(-1, 3).copy()
    covariances[:, :2] = 1e20
    msg.agents[0].covariances = float32_field(covariances)
    msg.agents[1].offsets = float32_field(float32_values(msg.agents[1].offsets) * 1e20)
    # Sigma 3e38 and modes 6e38 apart: the merged sigma is past float32 even in float64.
    extreme = float32_values(msg.agents[2].offsets).reshape(64, STEPS, 2).copy()
    extreme[::2], extreme[1::2] = 3.0e38, -3.0e38
    msg.agents[2].offsets = float32_field(extreme)
    covariances = float32_values(msg.agents[2].covariances).reshape(-1, 3).copy()
    covariances[:, 0] = 3.0e38
    msg.agents[2].covariances = float32_field(covariances)
    output = node.prune(msg)
    assert_planner_ready(output)
    assert [a.agent_id for a in output.agents] == ['agent_0', 'agent_1', 'agent_3']
    assert float32_values(output.agents[0].covariances).max() == pytest.approx(1e20, rel=1e-2)
    assert node.diagnostics()['rejected_non_finite_output'] == '1'


def test_merged_covariances_overflowing_float32_are_computed_in_float64():
    rng = np.random.default_rng(0)
    positions = rng.normal(size=(2, 8, 3, 2)).astype(np.float32)
    covariances = np.tile(np.float32([1e20, 2e20, 0.1]), (2, 8, 3, 1))
    covariances[1] = [0.5, 0.5, 0.0]
    result = registry.select(positions, rng.random((2, 8)), covariances, method='merge',
                             num_modes=2)
    assert np.isfinite(result.covariances).all()
    np.testing.assert_allclose(result.covariances[0, :, :, 0], 1e20, rtol=1e-3)
    np.testing.assert_allclose(result.covariances[0, :, :, 2], 0.1, atol=1e-3)


# 7. The cost model grew without bound.
def test_the_cost_model_keeps_a_bounded_number_of_shapes():
    costs = CostModel(max_keys=8)
    for shape in range(4000):
        costs.observe('greedy', (shape,), 1, 0.001)
        costs.observe('greedy', (0,), 1, 0.002)  # kept: measured again and again
    assert len(costs) == 8
    assert costs.predict('greedy', (0,), 1) == 0.002
    assert costs.predict('greedy', (3999,), 1) == 0.001
    assert costs.predict('greedy', (5,), 1) is None
    timing = pipeline.Timing()
    for steps in range(1, 400):  # distinct (K, T) shapes, as over DDS
        prune_forecast_array(forecast_message(1, steps, seed=steps), PruningConfig(),
                             timing=timing)
    assert len(timing.costs) <= timing.costs.max_keys


# The resource limit: a single absurd message no longer blocks the node.
def test_agents_beyond_the_per_message_limits_are_rejected_and_counted(captured):
    node = captured(num_modes=1024, max_agents=3, max_input_modes=128, max_mode_steps=128 * 20)
    msg = forecast_message(5, STEPS, seed=4)
    wide = AgentForecast(agent_id='wide', num_modes=100_000, num_steps=1)
    wide.offsets = float32_field(np.zeros(200_000))
    wide.probabilities = float32_field(np.ones(100_000))
    long = AgentForecast(agent_id='long', num_modes=64, num_steps=100)
    long.offsets = float32_field(np.zeros(64 * 100 * 2))
    long.probabilities = float32_field(np.ones(64))
    msg.agents = [wide, long] + msg.agents
    output = node.prune(msg)
    assert [a.agent_id for a in output.agents] == ['agent_0']
    values = node.diagnostics()
    assert (values['rejected_too_many_modes'], values['rejected_too_many_points'],
            values['rejected_too_many_agents']) == ('1', '1', '4')


# Defence in depth: an unexpected exception costs a batch its method, never the node.
def test_errors_inside_pruning_are_survived_counted_and_answered(captured, tmp_path,
                                                                 monkeypatch):
    random_head(tmp_path / 'head')
    node = captured(em_head_path=str(tmp_path / 'head'), selection='merge', num_modes=3)
    msg = forecast_message(3, STEPS, seed=5)
    real_select = registry.select

    def broken_merge(*args, method, **kwargs):
        if method == 'merge':
            raise RuntimeError('a bug in merge')
        return real_select(*args, method=method, **kwargs)
    monkeypatch.setattr(registry, 'select', broken_merge)
    output = node.prune(msg)
    assert output.selection == 'em+greedy(error)' and len(output.agents) == 3
    assert_planner_ready(output)

    def broken_rescore(*args, **kwargs):
        raise FloatingPointError('a bug in the head')
    monkeypatch.setattr('wta_pruner.pruner.em_head.rescore', broken_rescore)
    output = node.prune(msg)
    assert output.selection == 'greedy(error)'  # no agent rescored: no em+
    greedy = real_select(
        np.stack([float32_values(a.offsets).reshape(64, STEPS, 2) for a in msg.agents]),
        np.stack([float32_values(a.probabilities) for a in msg.agents]), method='greedy',
        num_modes=3)
    np.testing.assert_allclose(float32_values(output.agents[0].probabilities),
                               greedy.probabilities[0], rtol=1e-5)

    def broken_everything(*args, **kwargs):
        raise KeyError('a bug before the batches')
    monkeypatch.setattr(pipeline, 'check_limits', broken_everything)
    before = len(node.published)
    assert np.isnan(node.node.process_serialized(serialize_message(msg)))
    assert len(node.published) == before
    values = node.diagnostics()
    assert values['exceptions_RuntimeError'] == '2'
    assert values['exceptions_FloatingPointError'] == '1'
    assert values['exceptions_KeyError'] == '1' and values['messages_failed'] == '1'
    assert values['agents_not_rescored_head_failed'] == '3'


def test_errors_in_the_parameter_and_diagnostics_callbacks_are_survived(ros, ros_context,
                                                                        monkeypatch):
    node = ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('diagnostics_period_s', value=0.1)]))
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')

    def broken(*args, **kwargs):
        raise MemoryError('while loading')
    monkeypatch.setattr('wta_pruner.ros.node.load_em_head', broken)
    (result,) = ros.set_parameters({'em_head_path': '/somewhere'})
    assert not result.successful and 'MemoryError' in result.reason
    monkeypatch.setattr(node._stats, 'report_values', broken)
    ros.wait_for(lambda: node._stats.exceptions['MemoryError'] >= 2, what='a survived report')
    monkeypatch.undo()
    ros.wait_for(lambda: any(kv.key == 'exceptions_MemoryError'
                             for d in diagnostics for s in d.status for kv in s.values),
                 what='the errors on diagnostics')
    assert all(r.successful for r in ros.set_parameters({'num_modes': 2}))


# 8. The little-endian CDR reader was stricter than rclpy about strings.
@pytest.mark.parametrize('patch', [
    (b'\x04\x00\x00\x00abc\x00', b'\x04\x00\x00\x00abcd'),  # no NUL terminator
    (b'\x04\x00\x00\x00abc\x00', b'\x04\x00\x00\x00a\xffc\x00'),  # not UTF-8
    (b'\x04\x00\x00\x00abc\x00', b'\x04\x00\x00\x00\xe2\x82\x00\x00'),  # cut code point
])
def test_strings_decode_as_rclpy_decodes_them(patch):
    msg = ForecastArray(selection='nms')
    msg.agents = [AgentForecast(agent_id='abc')]
    data = serialize_message(msg)
    patched = data.replace(*patch)
    assert patched != data
    expected = deserialize_message(patched, ForecastArray).agents[0].agent_id
    assert decode_forecast_array(patched).agents[0].agent_id == expected


def test_an_absurd_message_costs_the_node_little(captured):
    # The probe's message: one agent, K = 100,000, T = 1, with num_modes 1024.
    node = captured(num_modes=1024)
    msg = ForecastArray()
    agent = AgentForecast(agent_id='absurd', num_modes=100_000, num_steps=1)
    agent.offsets = float32_field(np.random.default_rng(0).normal(size=200_000))
    agent.probabilities = float32_field(np.ones(100_000))
    msg.agents = [agent]
    output = node.prune(msg)
    assert output.agents == [] and node.diagnostics()['rejected_too_many_modes'] == '1'


def test_pruning_bytes_with_limits_matches_pruning_the_message():
    msg = forecast_message(6, STEPS, seed=6)
    config = PruningConfig(selection='nms', num_modes=3, max_agents=4)
    by_bytes = prune_forecast_array(decode_forecast_array(serialize_message(msg)), config,
                                    output=CdrOutput)
    by_message = prune_forecast_array(msg, config)
    assert by_bytes.rejections == by_message.rejections == [
        ('agent_4', 'too_many_agents'), ('agent_5', 'too_many_agents')]
    assert deserialize_message(by_bytes.output.data, ForecastArray) == by_message.output


def test_the_node_process_survives_borderline_input_over_dds(ros, tmp_path,
                                                             installed_executable):
    random_head(tmp_path / 'head')
    process = start_node({'em_head_path': f'{tmp_path / "head"}', 'selection': 'merge',
                          'diagnostics_period_s': '0.2'},
                         executable=installed_executable('wta_pruner_node'))
    try:
        outputs = ros.collect(ForecastArray, '/wta_pruner/output/forecasts')
        diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
        publisher = ros.pruner_input_publisher(what='the node')
        ros.wait_for_publishers()
        msg = forecast_message(5, STEPS, seed=7)
        zeros = float32_values(msg.agents[0].probabilities).copy()
        zeros[1::2] = 0.0
        msg.agents[0].probabilities = float32_field(zeros)
        msg.agents[1].current_pose.position.x = float('nan')
        msg.agents[2].current_pose.orientation.w = 1e300
        covariances = float32_values(msg.agents[3].covariances).reshape(-1, 3).copy()
        covariances[:, :2] = 1e20
        msg.agents[3].covariances = float32_field(covariances)
        output = publish_and_receive(ros, publisher, outputs, msg)
        assert [a.agent_id for a in output.agents] == ['agent_0', 'agent_3', 'agent_4']
        assert output.selection.startswith('em+merge(')
        assert_planner_ready(output)
        assert process.poll() is None
        ros.wait_for(lambda: ros.diagnostic_values(diagnostics).get(
            'rejected_invalid_current_pose') == '2', what='the rejections on diagnostics')
        assert ros.diagnostic_values(diagnostics)['exceptions'] == '0'
    finally:
        log_text = stop_node(process)
    assert 'Traceback' not in log_text


def test_merged_covariances_are_valid_covariances_at_the_extremes():
    # Two far modes of tiny sigma merged into one: rho would round to 1. Two equal modes
    # of sigma 1e-23: the variance underflows float32 to 0.
    positions = np.array([[[[0.0, 0.0]], [[40.0, 40.0]]],
                          [[[0.0, 0.0]], [[0.0, 0.0]]]], np.float32)
    covariances = np.array([[[[1e-3, 1e-3, 0.0]], [[1e-3, 1e-3, 0.0]]],
                            [[[1e-23, 1e-23, 0.0]], [[1e-23, 1e-23, 0.0]]]], np.float32)
    result = registry.select(positions, np.full((2, 2), 0.5), covariances, method='merge',
                             num_modes=1)
    published = result.covariances.astype(np.float32)
    assert (published[..., :2] > 0).all() and (np.abs(published[..., 2]) < 1).all()
    assert published[0, 0, 0, 2] == pytest.approx(1.0, abs=1e-5)

"""The EM head's file: npz read by numpy alone, float32 only, the old format converted."""

import hashlib
import io
import json
import os
import pickle
import subprocess
import zipfile

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.parameter import Parameter
from test_robustness import as_dtype, random_head, STEPS, tampered
import torch

from wta_pruner.pruner.checkpoint import CheckpointError, decode_arrays, encode_arrays
from wta_pruner.pruner.em_head import (EmHead, HeadConfig, HeadError, load_head, rescore,
                                       save_head, weight_shapes)
from wta_pruner.ros.interfaces import DEFAULT_OUTPUT_TOPIC
from wta_pruner.ros.node import WtaPrunerNode
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner.workbench.head_model import ProbabilityHead
from wta_pruner_msgs.msg import ForecastArray

CONFIG = HeadConfig(num_modes=64, num_steps=STEPS, step_s=0.1)


def old_format_head(folder, state=None, config=CONFIG):
    """Write a head folder as the torch format wrote it: head.json and weights.pt."""
    torch.manual_seed(0)
    module = ProbabilityHead(config)
    for parameter in module.parameters():
        torch.nn.init.normal_(parameter, std=0.3)
    state = module.state_dict() if state is None else state(module.state_dict())
    buffer = io.BytesIO()
    torch.save(state, buffer)
    os.makedirs(folder)
    (folder / 'weights.pt').write_bytes(buffer.getvalue())
    from dataclasses import asdict
    (folder / 'head.json').write_text(json.dumps({
        'config': asdict(config),
        'weights_sha256': hashlib.sha256(buffer.getvalue()).hexdigest()}))
    return module


def test_the_weights_are_plain_npz_with_the_same_bytes_every_time(tmp_path):
    head = random_head(tmp_path / 'a')
    save_head(head, str(tmp_path / 'b'))
    data = (tmp_path / 'a' / 'weights.npz').read_bytes()
    assert data == (tmp_path / 'b' / 'weights.npz').read_bytes()  # no time stamps
    with np.load(tmp_path / 'a' / 'weights.npz', allow_pickle=False) as saved:
        assert {name: saved[name].shape for name in saved.files} == weight_shapes(CONFIG)
        assert all(saved[name].dtype == np.float32 for name in saved.files)
    loaded = load_head(str(tmp_path / 'a'))
    for name, array in head.weights.items():
        np.testing.assert_array_equal(loaded.weights[name], array)
    # What numpy's own writers give is read too: savez and savez_compressed.
    for write in (np.savez, np.savez_compressed):
        buffer = io.BytesIO()
        write(buffer, **head.weights)
        decoded = decode_arrays(buffer.getvalue(), weight_shapes(CONFIG), 'test')
        np.testing.assert_array_equal(decoded['mlp.0.weight'], head.weights['mlp.0.weight'])
    with pytest.raises(ValueError, match='only finite float32'):
        encode_arrays({'x': np.zeros(3)})


def test_only_an_archive_of_exactly_the_arrays_the_config_needs_is_read():
    shapes = {'w': (2, 3), 'b': (2,)}
    good = {'w': np.ones((2, 3), np.float32), 'b': np.zeros(2, np.float32)}

    def npz(**arrays):
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        return buffer.getvalue()
    assert decode_arrays(npz(**good), shapes, 'x')['w'].sum() == 6.0
    lone = io.BytesIO()
    np.lib.format.write_array_header_1_0(lone, {'descr': '<f4', 'fortran_order': False,
                                                'shape': (1 << 40,)})
    # Not handed to numpy, which would allocate what a lone .npy header claims.
    for data, message in ((lone.getvalue(), 'not an npz archive'),
                          (pickle.dumps(good), 'not an npz archive'),
                          (b'PK\x03\x04 damaged', 'not an npz archive'),
                          (npz(w=good['w']), 'holds w; expected b, w'),
                          (npz(**good, c=good['b']), 'holds b, c, w'),
                          (npz(w=np.ones((3, 2), np.float32), b=good['b']), r'shape \(3, 2\)'),
                          (npz(w=good['w'], b=np.array([0.0, np.nan], np.float32)),
                           'b has NaN')):
        with pytest.raises(CheckpointError, match=message):
            decode_arrays(data, shapes, 'x')
    # A header claiming a huge shape is refused before its data is read.
    huge = io.BytesIO()
    with zipfile.ZipFile(huge, 'w') as archive:
        entry = io.BytesIO()
        np.lib.format.write_array_header_1_0(entry, {'descr': '<f4', 'fortran_order': False,
                                                     'shape': (1 << 40,)})
        archive.writestr('w.npy', entry.getvalue())
        archive.writestr('b.npy', _npy(good['b']))
    with pytest.raises(CheckpointError, match=r'w has shape \(1099511627776,\)'):
        decode_arrays(huge.getvalue(), shapes, 'x')


def _npy(array):
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def test_a_head_is_built_from_float32_finite_arrays_only():
    weights = {name: np.zeros(shape, np.float32) for name, shape in weight_shapes(CONFIG).items()}
    EmHead(CONFIG, weights)
    for name, value, message in (('mlp.0.weight', np.zeros((64, 37)), 'float64'),
                                 ('mlp.2.bias', np.array([np.inf], np.float32), 'NaN or inf'),
                                 ('mlp.0.bias', np.zeros(3, np.float32), r'\(3,\)')):
        with pytest.raises(HeadError, match=message):
            EmHead(CONFIG, {**weights, name: value})
    with pytest.raises(HeadError, match='expected'):
        EmHead(CONFIG, {name: weights[name] for name in list(weights)[:3]})


def test_an_old_head_folder_names_the_command_that_converts_it(tmp_path, installed_executable):
    module = old_format_head(tmp_path / 'old')
    with pytest.raises(HeadError) as refused:
        load_head(str(tmp_path / 'old'))
    message = str(refused.value)
    assert '\n' not in message and 'weights.pt is the old torch format' in message
    assert f'wta_pruner convert-head {tmp_path / "old"} --out' in message

    tool = installed_executable('wta_pruner')
    run = subprocess.run([tool, 'convert-head', str(tmp_path / 'old'), '--out',
                          str(tmp_path / 'new')], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert 'converted the EM head' in run.stdout
    head = load_head(str(tmp_path / 'new'))
    assert head.config == module.config
    rng = np.random.default_rng(0)
    positions = np.cumsum(rng.normal(size=(3, 64, STEPS, 2)), axis=2)
    probabilities = rng.dirichlet(np.ones(64), 3)
    current, headings = rng.normal(size=(3, 2)), rng.uniform(-3, 3, 3)
    np.testing.assert_array_equal(
        rescore(head, positions, probabilities, current, headings),
        rescore(module.to_head(), positions, probabilities, current, headings))
    again = subprocess.run([tool, 'convert-head', str(tmp_path / 'old'), '--out',
                            str(tmp_path / 'new')], capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and 'exists' in again.stderr


class _Exploit:
    def __reduce__(self):
        return (print, ('code ran',))


@pytest.mark.parametrize('label, change, message', [
    ('float64 1e300', lambda s: {**s, 'mlp.0.weight': s['mlp.0.weight'].double() * 1e300},
     'mlp.0.weight has values that are not finite as float32'),
    ('complex NaN', lambda s: {**s, 'mlp.2.weight': torch.full(
        s['mlp.2.weight'].shape, complex(float('nan'), 1.0), dtype=torch.complex64)},
     'mlp.2.weight is torch.complex64'),
    # torch.save pickles the object; weights_only refuses to unpickle it.
    ('code', lambda s: {**s, 'x': _Exploit()}, 'refused to load'),
])
def test_convert_head_refuses_weights_that_do_not_survive_float32(tmp_path, label, change,
                                                                  message):
    from wta_pruner.workbench.torch_checkpoint import convert_checkpoint
    old_format_head(tmp_path / 'old', change)
    with pytest.raises(CheckpointError, match=message):
        convert_checkpoint(str(tmp_path / 'old'), str(tmp_path / 'new'))
    assert not (tmp_path / 'new').exists()
    assert [p for p in os.listdir(tmp_path) if p.startswith('.converting')] == []


def test_convert_head_refuses_a_legacy_pickle_in_one_line(tmp_path, installed_executable):
    # A plain pickle (torch's legacy format) of an object that would run code: torch warns
    # about its protocol in two lines before the refusal; the refusal alone is shown.
    old_format_head(tmp_path / 'old')
    data = pickle.dumps({'x': _Exploit()}, protocol=4)
    (tmp_path / 'old' / 'weights.pt').write_bytes(data)
    record = json.loads((tmp_path / 'old' / 'head.json').read_text())
    record['weights_sha256'] = hashlib.sha256(data).hexdigest()
    (tmp_path / 'old' / 'head.json').write_text(json.dumps(record))
    run = subprocess.run([installed_executable('wta_pruner'), 'convert-head',
                          str(tmp_path / 'old'), '--out', str(tmp_path / 'new')],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and 'code ran' not in run.stdout + run.stderr
    assert run.stderr.splitlines() == [
        f'wta_pruner convert-head: error: {tmp_path / "old" / "weights.pt"}: refused to load '
        '(UnpicklingError: Weights only load failed): not a plain state dict of tensors']
    assert not (tmp_path / 'new').exists()


def test_convert_head_names_the_out_path_it_cannot_write(tmp_path):
    # /proc takes no new folders, even from root: the error names --out, not the
    # hidden folder the conversion is staged in.
    from wta_pruner.workbench.torch_checkpoint import convert_checkpoint
    old_format_head(tmp_path / 'old')
    with pytest.raises(CheckpointError) as refused:
        convert_checkpoint(str(tmp_path / 'old'), '/proc/wta_pruner_converted')
    assert str(refused.value).startswith('/proc/wta_pruner_converted: cannot write the '
                                         'converted EM head there ('), str(refused.value)
    assert '.converting' not in str(refused.value)


def bad_heads(tmp_path):
    """Write a good head and three it must refuse: float64 1e300, complex NaN, old format."""
    random_head(tmp_path / 'good')
    old_format_head(tmp_path / 'old')
    return {'good': str(tmp_path / 'good'),
            'float64': tampered(tmp_path / 'float64', tmp_path / 'good', None,
                                as_dtype('mlp.0.weight', np.float64, 1e300)),
            'complex': tampered(tmp_path / 'complex', tmp_path / 'good', None,
                                as_dtype('mlp.2.weight', np.complex64,
                                         complex(float('nan'), 0.0))),
            'old': str(tmp_path / 'old')}


EXPECTED = {'float64': 'mlp.0.weight is float64, not float32',
            'complex': 'mlp.2.weight is complex64, not float32',
            'old': 'convert-head'}


@pytest.mark.parametrize('kind', sorted(EXPECTED))
def test_a_head_of_another_dtype_or_format_stops_the_node_at_start(tmp_path, ros_domain,
                                                                   installed_executable, kind):
    path = bad_heads(tmp_path)[kind]
    run = subprocess.run([installed_executable('wta_pruner_node'), '--ros-args', '-p',
                          f'em_head_path:={path}'], capture_output=True, text=True, timeout=60)
    assert run.returncode == 1
    assert run.stderr.strip().count('\n') == 0, run.stderr
    assert EXPECTED[kind] in run.stderr and 'Traceback' not in run.stderr


def test_a_head_of_another_dtype_is_refused_at_run_time_and_the_good_one_stays(
        ros, ros_context, tmp_path):
    heads = bad_heads(tmp_path)
    node = ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('em_head_path', value=heads['good']), Parameter('selection', value='nms')]))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    publisher = ros.pruner_input_publisher()
    ros.wait_for_publishers()
    for kind, reason in EXPECTED.items():
        (result,) = ros.set_parameters({'em_head_path': heads[kind]})
        assert not result.successful and reason in result.reason, result.reason
        assert '\n' not in result.reason
    assert node._head_path == heads['good']
    publisher.publish(forecast_message(3, STEPS, seed=1))
    ros.wait_for(lambda: outputs, what='an output')
    assert outputs[-1].selection == 'em+nms(2.5 m)' and len(outputs[-1].agents) == 3


def test_diagnostics_warn_while_the_head_fails_on_agents(ros, ros_context, tmp_path):
    # Finite float32 weights that overflow in use (3e38 * 3e38 in the last layer): every
    # agent keeps its own weights. Validated for what it runs, so nothing else warns.
    config = HeadConfig(num_modes=64, num_steps=STEPS, step_s=0.1, training={
        'validated_for': {'methods': ['nms'], 'num_modes': 6, 'nms_distance_m': 2.5}})
    weights = {name: np.full(shape, 0.0 if name == 'mlp.0.weight' else 3e38, np.float32)
               for name, shape in weight_shapes(config).items()}
    save_head(EmHead(config, weights), str(tmp_path / 'overflowing'))
    ros.add_node(WtaPrunerNode(context=ros_context, parameter_overrides=[
        Parameter('em_head_path', value=str(tmp_path / 'overflowing')),
        Parameter('selection', value='nms'), Parameter('diagnostics_period_s', value=0.1)]))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    publisher = ros.pruner_input_publisher()
    ros.wait_for_publishers()
    ros.wait_for(lambda: any(s.level == s.OK for d in diagnostics for s in d.status),
                 what='an OK report before any input')
    publisher.publish(forecast_message(4, STEPS, seed=2))
    ros.wait_for(lambda: outputs, what='an output')
    assert outputs[-1].selection == 'nms(2.5 m)' and len(outputs[-1].agents) == 4

    def statuses():
        return [s for d in diagnostics for s in d.status]
    ros.wait_for(lambda: any('not rescored' in s.message for s in statuses()),
                 what='the failed rescoring on diagnostics')
    index, warned = next((i, s) for i, s in enumerate(statuses())
                         if 'not rescored' in s.message)
    assert warned.level == warned.WARN
    assert warned.message.startswith('4 agents not rescored (the EM head failed)')
    assert {kv.key: kv.value for kv in warned.values}['agents_not_rescored_head_failed'] == '4'
    # Counted since the last report: the next report, with no new failure, is OK again.
    ros.wait_for(lambda: len(statuses()) > index + 1, what='the next report')
    assert statuses()[index + 1].level == warned.OK

"""A head chosen for the selection it serves: never worse than none, and says what it is for."""

from diagnostic_msgs.msg import DiagnosticArray
from node_helpers import CapturedNode
import numpy as np
import pytest
from rclpy.parameter import Parameter
import torch

from wta_pruner.pruner.em_head import EmHead, HeadConfig, load_head, save_head, validation_mismatch
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench.em import entropy
from wta_pruner.workbench.em_fit import (choose_for_selection, feature_set_label, fit_head,
                                         head_data, parse_feature_set, selection_scores,
                                         split_by_track)
from wta_pruner.workbench.head_model import ProbabilityHead
from wta_pruner.workbench.log_truth import logs_with_truth

SIM = SimulationConfig(seed=1, duration_s=40.0)


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    log = str(tmp_path_factory.mktemp('serving') / 'sim.mcap')
    write_simulated_log(log, SIM)
    all_data, _ = head_data(logs_with_truth([log]))
    return split_by_track(all_data, 0.3, seed=0)


def harmful_head(config):
    torch.manual_seed(0)
    head = ProbabilityHead(config)
    for parameter in head.parameters():
        torch.nn.init.normal_(parameter, std=2.0)
    return head.to_head()


def test_the_identity_wins_when_no_candidate_helps(data):
    _, val = data
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    candidates = [('identity', None), ('harmful', harmful_head(config))]
    chosen, table = choose_for_selection(val, candidates, ['greedy', 'nms'], 5, 1.0)
    assert chosen == 0
    assert all(table[1]['brier_min_fde'][m] > table[0]['brier_min_fde'][m]
               for m in ('greedy', 'nms'))
    with pytest.raises(ValueError, match='identity'):
        choose_for_selection(val, candidates[1:], ['nms'], 5, 1.0)


def test_a_head_fitted_for_its_methods_is_never_worse_on_validation(data, tmp_path):
    train, val = data
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    head, report = fit_head(train, val, config, temperatures=(1.0, 10.0), epochs=6,
                            methods=['greedy', 'nms'], selection_modes=5, nms_distance=1.0,
                            progress=None)
    record = head.config.training
    assert record['validated_for'] == {'methods': ['greedy', 'nms'], 'num_modes': 5,
                                       'nms_distance_m': 1.0}
    assert [row['name'] for row in record['candidates']] == [
        'identity', 'temperature 1', 'temperature 10']
    assert record['target'] in ('posterior', None)
    assert record['chosen'] == report.chosen
    after = selection_scores(val, val.rescored(head), ['greedy', 'nms'], 5, 1.0)
    before = selection_scores(val, val.probabilities, ['greedy', 'nms'], 5, 1.0)
    for method in ('greedy', 'nms'):
        assert after[method] <= before[method] + 1e-9
        # The head's own figure; 'after' is as served, with its calibration.
        assert record['validation'][method]['brier_min_fde_head'] == pytest.approx(
            after[method], rel=1e-6)
        assert record['validation'][method]['brier_min_fde_before'] == pytest.approx(
            before[method], rel=1e-9)
    save_head(head, str(tmp_path / 'head'))  # the record survives the file's checks


def test_feature_sets_and_head_sizes_are_candidates_and_the_file_keeps_them(data, tmp_path):
    train, val = data
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    sets = [parse_feature_set('trajectory+weight'), parse_feature_set('all')]
    head, report = fit_head(train, val, config, temperatures=(3.0,), epochs=3,
                            methods=['nms'], selection_modes=5, nms_distance=1.0,
                            progress=None, feature_sets=sets, hidden_sizes=[8, 16])
    names = [row['name'] for row in head.config.training['candidates']]
    assert names == ['identity'] + [f'{label}, hidden {h}, temperature 3'
                                    for label in ('trajectory+weight', 'all') for h in (8, 16)]
    if report.chosen != 'identity':
        label, hidden, _ = report.chosen.split(', ')
        assert head.config.feature_groups == parse_feature_set(label)
        assert head.config.hidden == int(hidden.split()[1])
    save_head(head, str(tmp_path / 'head'))
    loaded = load_head(str(tmp_path / 'head'))
    assert loaded.config.feature_groups == head.config.feature_groups
    np.testing.assert_array_equal(loaded.config.columns, head.config.columns)
    np.testing.assert_allclose(val.rescored(loaded), val.rescored(head), rtol=1e-6)
    assert feature_set_label(parse_feature_set('weight,trajectory')) == 'trajectory+weight'
    with pytest.raises(ValueError, match='unknown feature groups'):
        parse_feature_set('trajectory+speed')


def test_validation_mismatch_names_method_modes_and_distance():
    config = HeadConfig(training={'validated_for': {'methods': ['nms'], 'num_modes': 5,
                                                    'nms_distance_m': 1.0}})
    assert validation_mismatch(config, 'nms', 5, 1.0, True) is None
    assert validation_mismatch(config, 'greedy', 5, 2.5, False) == (
        'selection greedy (validated for nms)')
    assert 'num_modes 6' in validation_mismatch(config, 'nms', 6, 1.0, True)
    assert 'NMS distance 2.5 m' in validation_mismatch(config, 'nms', 5, 2.5, True)
    assert 'per class' in validation_mismatch(config, 'nms', 5, None, True)
    assert 'records no selection' in validation_mismatch(HeadConfig(), 'nms', 5, 1.0, True)


def test_the_node_warns_once_when_it_runs_a_head_outside_its_validation(ros, ros_context,
                                                                        tmp_path):
    config = HeadConfig(num_modes=64, num_steps=12, step_s=0.1, calibration={'nms': 1.5},
                        training={
        'validated_for': {'methods': ['nms'], 'num_modes': 5, 'nms_distance_m': 1.0},
        'objective': 'guarded', 'tolerance': 0.005,
        'validation': {'nms': {'brier_min_fde_before': 1.0, 'brier_min_fde_after': 0.9,
                               'min_fde_before': 0.52, 'min_fde_after': 0.51,
                               'nll_before': 44.6, 'nll_after': 40.25,
                               'ece_before': 0.049, 'ece_after': 0.031}}})
    save_head(EmHead.identity(config), str(tmp_path / 'head'))
    node = CapturedNode(ros_context, em_head_path=str(tmp_path / 'head'), selection='nms',
                        num_modes=5, nms_distance_m=1.0, diagnostics_period_s=0.1)
    ros.add_node(node.node)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    try:
        assert node.node._head_mismatch is None
        assert all(r.successful for r in node.node.set_parameters(
            [Parameter('selection', value='greedy')]))
        assert node.node._head_mismatch == 'selection greedy (validated for nms)'

        def warned():
            return [s for d in diagnostics for s in d.status if 'not validated' in s.message]
        ros.wait_for(warned, what='the mismatch on diagnostics')
        status = warned()[-1]
        assert status.level == status.WARN
        values = {kv.key: kv.value for kv in status.values}
        assert values['em_head_validated_for'] == 'nms; M=5; 1.0 m'
        assert values['em_head_mismatch'] == 'selection greedy (validated for nms)'
        assert values['em_head_objective'] == (
            'best brier-minFDE of those not worse than no head in brier-minFDE, minFDE and '
            'NLL within 0.5 %')
        assert values['em_head_validation'] == (
            'nms: brier-minFDE 1.000 -> 0.900, minFDE 0.520 -> 0.510, NLL 44.60 -> 40.25, '
            'ECE 0.049 -> 0.031 (temperature 1.5)')
        node.node.set_parameters([Parameter('selection', value='nms')])
        assert node.node._head_mismatch is None
    finally:
        ros.executor.remove_node(node.node)
        node.node.destroy_node()


def test_a_malformed_validation_record_is_refused_on_load(tmp_path):
    from wta_pruner.pruner.em_head import HeadError, load_head
    for record in ({'methods': ['nms'], 'num_modes': 5},  # no distance
                   {'methods': 'nms', 'num_modes': 5, 'nms_distance_m': 1.0},
                   {'methods': ['nms'], 'num_modes': 5, 'nms_distance_m': 'far'},
                   {'methods': ['nms'], 'num_modes': True, 'nms_distance_m': 1.0}):
        with pytest.raises(ValueError, match='validated_for'):
            HeadConfig(training={'validated_for': record})
    # Tampered in the file (the hash covers the weights only): refused with the reason.
    import json
    save_head(EmHead.identity(HeadConfig()), str(tmp_path / 'head'))
    path = tmp_path / 'head' / 'head.json'
    saved = json.loads(path.read_text())
    saved['config']['training'] = {'validated_for': {'methods': ['nms'], 'num_modes': 5}}
    path.write_text(json.dumps(saved))
    with pytest.raises(HeadError, match='validated_for'):
        load_head(str(tmp_path / 'head'))


def test_the_clustered_target_trains_a_head_that_concentrates_weight(data):
    train, val = data
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    head, _ = fit_head(train, val, config, temperatures=(3.0,), epochs=4, progress=None,
                       targets=['clustered'], nms_distance=1.0)
    assert head.config.training['target'] == 'clustered'
    both, _ = fit_head(train, val, config, temperatures=(3.0,), epochs=1, progress=None,
                       targets=['posterior', 'clustered'], methods=['nms'])
    assert [row['name'] for row in both.config.training['candidates']] == [
        'identity', 'posterior, temperature 3', 'clustered, temperature 3']
    # Trained to give each group's weight to one mode, it sharpens the weights.
    before = entropy(val.probabilities / val.probabilities.sum(axis=1, keepdims=True))
    assert entropy(val.rescored(head)).mean() < before.mean()
    with pytest.raises(ValueError, match='targets'):
        fit_head(train, val, config, targets=['hard'])

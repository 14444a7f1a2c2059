"""The head's choice guards the kept set; the kept set's probabilities are calibrated."""

import numpy as np
import pytest

from wta_pruner.pruner.em_head import EmHead, HeadConfig, HeadError, load_head, save_head
from wta_pruner.pruner.pipeline import AgentBatch, prune, PruningConfig
from wta_pruner.pruner.weights import temperature_scaled
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.tooling.synthetic import synthetic_forecasts
from wta_pruner.workbench.em_fit import (candidate_row, fit_head, fit_temperature,
                                         GUARDED_METRICS, head_data, passes_guard,
                                         pick_admissible, split_by_track, worse_bounds)
from wta_pruner.workbench.evaluation import calibration_counts, expected_calibration_error
from wta_pruner.workbench.log_truth import logs_with_truth

SIM = SimulationConfig(seed=1, duration_s=40.0)
METHODS = ['greedy', 'nms']


def row(name, **figures):
    """Build a candidate row: figures as metric=(greedy, nms), or metric=value for NMS alone."""
    out = {'name': name}
    for metric, values in figures.items():
        values = values if isinstance(values, tuple) else (values,)
        out[metric] = dict(zip(METHODS if len(values) == 2 else ['nms'], values))
    return out


def test_the_guard_refuses_a_head_that_trades_the_set_for_its_score():
    table = [row('identity', brier_min_fde=1.0, min_fde=0.50, nll=40.0),
             row('sharp', brier_min_fde=0.85, min_fde=0.60, nll=30.0),  # the set worse
             row('small', brier_min_fde=0.98, min_fde=0.502, nll=40.1),  # within 0.5 %
             row('nll worse', brier_min_fde=0.90, min_fde=0.49, nll=40.3)]  # NLL beyond
    assert pick_admissible(table, ['nms']) == 2
    assert pick_admissible(table, ['nms'], 'guarded', tolerance=0.0) == 0
    # One figure alone, never worse than no head in it: brier alone is the old choice.
    assert pick_admissible(table, ['nms'], 'brier_min_fde') == 1
    assert pick_admissible(table, ['nms'], 'min_fde') == 3
    assert pick_admissible(table, ['nms'], 'nll') == 1
    with pytest.raises(ValueError, match='objective'):
        pick_admissible(table, ['nms'], 'miss_rate')
    # Not better than no head in brier-minFDE: no head stays (ties go to it).
    assert pick_admissible([table[0], row('same', brier_min_fde=1.0, min_fde=0.5,
                                          nll=40.0)], ['nms']) == 0
    # Every served method must pass: better for NMS, its set worse for greedy.
    two = [row('identity', brier_min_fde=(1.2, 1.0), min_fde=(0.6, 0.5), nll=(90.0, 40.0)),
           row('for nms', brier_min_fde=(1.1, 0.8), min_fde=(0.65, 0.5), nll=(80.0, 35.0)),
           row('for both', brier_min_fde=(1.15, 0.95), min_fde=(0.6, 0.5), nll=(85.0, 39.0))]
    assert pick_admissible(two, METHODS) == 2
    assert pick_admissible(two, ['nms']) == 1


def test_the_nll_tolerance_is_relative_to_at_least_one_nat():
    base = {'brier_min_fde': 1.0, 'min_fde': 0.5, 'nll': -4.0}
    assert passes_guard(dict(base, nll=-3.99), base)  # 0.01 worse, slack 0.02
    assert not passes_guard(dict(base, nll=-3.9), base)
    near_zero = dict(base, nll=0.1)
    assert passes_guard(dict(near_zero, nll=0.104), near_zero)  # slack 0.005 nats
    assert not passes_guard(dict(near_zero, nll=0.11), near_zero)
    assert not passes_guard(dict(base, min_fde=0.5026), base)
    assert passes_guard(dict(base, min_fde=0.5024), base)


def test_the_guard_holds_a_head_to_its_bound_not_its_luck():
    rng = np.random.default_rng(7)
    tracks = np.repeat(np.arange(40), 25).astype(str)  # 40 tracks of 25 forecasts
    base = {'brier_min_fde': rng.uniform(0.5, 1.5, 1000), 'min_fde': rng.uniform(0.2, 1, 1000),
            'nll': rng.normal(20.0, 5.0, 1000)}
    means = {k: float(v.mean()) for k, v in base.items()}
    # Better on average, from one lucky track: mean within the slack, bound beyond it.
    lucky = {k: v.copy() for k, v in base.items()}
    lucky['min_fde'][tracks == '3'] -= 2.0
    lucky['min_fde'][tracks != '3'] += 0.02
    figures = {k: float(v.mean()) for k, v in lucky.items()}
    assert figures['min_fde'] < means['min_fde']
    assert passes_guard(figures, means)  # the mean alone lets it through
    bounds = worse_bounds(lucky, base, tracks)
    assert bounds['min_fde'] > 0.005 * means['min_fde']
    assert not passes_guard(figures, means, bounds=bounds)
    # Better on every track: the bound is below zero and it passes.
    steady = {k: v - 0.01 for k, v in base.items()}
    bounds = worse_bounds(steady, base, tracks)
    assert all(bound < 0 for bound in bounds.values())
    assert passes_guard({k: float(v.mean()) for k, v in steady.items()}, means, bounds=bounds)
    # In a table: the lucky row is refused, the steady one kept.
    table = [{'name': 'identity', **{k: {'nms': means[k]} for k in means}},
             {'name': 'lucky', **{k: {'nms': figures[k] - (0.5 if k == 'brier_min_fde' else 0)}
                                  for k in figures},
              'bound': {k: {'nms': v} for k, v in worse_bounds(lucky, base, tracks).items()}},
             {'name': 'steady', **{k: {'nms': float(v.mean())} for k, v in steady.items()},
              'bound': {k: {'nms': v} for k, v in bounds.items()}}]
    assert pick_admissible(table, ['nms']) == 2


@pytest.fixture(scope='module')
def data(tmp_path_factory):
    log = str(tmp_path_factory.mktemp('guard') / 'sim.mcap')
    write_simulated_log(log, SIM)
    all_data, _ = head_data(logs_with_truth([log]))
    train, val = split_by_track(all_data, 0.3, seed=0)
    return train, val, log


def fit(data, **options):
    train, val, _ = data
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    return fit_head(train, val, config, temperatures=(1.0, 30.0), epochs=4, methods=METHODS,
                    selection_modes=5, nms_distance=2.5, progress=None,
                    targets=('posterior', 'clustered'), **options)


@pytest.fixture(scope='module')
def guarded(data):
    return fit(data)


def test_the_default_choice_passes_the_guard_and_is_the_best_that_does(data, guarded):
    _, val, _ = data
    head, report = guarded
    training = head.config.training
    assert training['objective'] == 'guarded' and training['tolerance'] == 0.005
    assert training['confidence'] == 0.95
    table = training['candidates']
    assert [r['name'] for r in table][0] == 'identity' and len(table) == 5
    baseline = {m: {k: table[0][k][m] for k in GUARDED_METRICS} for m in METHODS}
    chosen = next(r for r in table if r['name'] == report.chosen)
    # The head's figures, scored again from its saved weights, are the ones it was chosen by.
    again = candidate_row('again', val, val.rescored(head), METHODS, 5, 2.5)
    for metric in GUARDED_METRICS:
        for m in METHODS:
            assert again[metric][m] == pytest.approx(chosen[metric][m], rel=1e-6)

    def passes(candidate, m):
        if candidate is table[0]:
            return True
        return passes_guard({k: candidate[k][m] for k in GUARDED_METRICS}, baseline[m],
                            bounds={k: candidate['bound'][k][m] for k in GUARDED_METRICS})
    for m in METHODS:
        assert passes(chosen, m)
        assert passes_guard({k: again[k][m] for k in GUARDED_METRICS}, baseline[m])
    # No candidate that passes has a lower mean brier-minFDE.
    for candidate in table:
        if all(passes(candidate, m) for m in METHODS):
            assert np.mean([candidate['brier_min_fde'][m] for m in METHODS]) >= np.mean(
                [chosen['brier_min_fde'][m] for m in METHODS])
    # The guard must have refused at least one candidate brier alone would keep.
    refused = [c['name'] for c in table[1:] if not all(passes(c, m) for m in METHODS)]
    assert refused


def test_brier_alone_reproduces_the_choice_before_the_guard(data, guarded):
    head, report = fit(data, objective='brier_min_fde', calibrate=False)
    table = head.config.training['candidates']
    # Training is reproducible: the same candidates as the guarded fit, chosen otherwise.
    assert [r['name'] for r in table] == [r['name'] for r in guarded[0].config.training[
        'candidates']]
    for mine, theirs in zip(table, guarded[0].config.training['candidates']):
        assert mine['brier_min_fde'] == theirs['brier_min_fde']
    # The rule before the guard: not worse in brier for any method, best mean brier.
    base = table[0]['brier_min_fde']
    best = 0
    for index, candidate in enumerate(table[1:], start=1):
        scores = candidate['brier_min_fde']
        if all(scores[m] <= base[m] for m in METHODS) and np.mean(
                [scores[m] for m in METHODS]) < np.mean(
                    [table[best]['brier_min_fde'][m] for m in METHODS]):
            best = index
    assert report.chosen == table[best]['name']
    assert head.config.training['objective'] == 'brier_min_fde'
    assert head.config.calibration == {}


def test_head_json_records_objective_figures_and_calibration(data, guarded, tmp_path):
    head, report = guarded
    save_head(head, str(tmp_path / 'head'))
    loaded = load_head(str(tmp_path / 'head'))
    assert loaded.config.calibration == head.config.calibration
    training = loaded.config.training
    assert training['objective'] == 'guarded' and training['chosen'] == report.chosen
    for m in METHODS:
        figures = training['validation'][m]
        for metric in GUARDED_METRICS + ('ece',):
            for when in ('before', 'head', 'after'):
                assert np.isfinite(figures[f'{metric}_{when}'])
        assert figures['temperature'] == head.config.calibration.get(m, 1.0)
        # Calibration never moves a kept mode: the set's minFDE is the head's.
        assert figures['min_fde_after'] == figures['min_fde_head']
        if m in head.config.calibration:
            assert figures['ece_after'] < figures['ece_head']
        else:
            assert figures['ece_after'] == figures['ece_head']
    for bad in ({'objective': 'best'}, {'tolerance': -0.1}, {'confidence': 1.0},
                {'validation': {'nms': {'nll_after': float('nan')}}},
                {'validation': {'nms': 0.5}}):
        with pytest.raises(ValueError, match='training'):
            HeadConfig(training=bad)
    for calibration in ({'nms': 0.0}, {'nms': float('inf')}, {'top5': 2.0}, {'nms': 'warm'},
                        ['nms']):
        with pytest.raises(ValueError, match='calibration'):
            HeadConfig(calibration=calibration)
    # Tampered in the file (the hash covers the weights only): refused on load.
    import json
    path = tmp_path / 'head' / 'head.json'
    record = json.loads(path.read_text())
    record['config']['calibration'] = {'nms': -1.0}
    path.write_text(json.dumps(record))
    with pytest.raises(HeadError, match='calibration'):
        load_head(str(tmp_path / 'head'))


def test_temperature_scaling_keeps_the_order_and_the_zeros():
    rng = np.random.default_rng(5)
    for _ in range(20):
        probabilities = rng.dirichlet(np.full(6, 0.5), 30)
        probabilities[rng.random(probabilities.shape) < 0.2] = 0.0
        probabilities[0] = 0.0  # all zero: uniform
        temperature = float(np.exp(rng.uniform(-2, 2)))
        scaled = temperature_scaled(probabilities, temperature)
        np.testing.assert_allclose(scaled.sum(axis=1), 1.0)
        np.testing.assert_allclose(scaled[0], 1.0 / 6)
        assert (scaled[1:][probabilities[1:] == 0] == 0).all()
        order = np.argsort(-probabilities[1:], axis=1, kind='stable')
        np.testing.assert_array_equal(np.argsort(-scaled[1:], axis=1, kind='stable'), order)
    np.testing.assert_allclose(temperature_scaled(probabilities[1:], 1.0),
                               probabilities[1:] / probabilities[1:].sum(axis=1, keepdims=True))


def known_outcomes(rng, count=4000, modes=5, power=3.0):
    """Kept sets whose true chances q are known; reported q^power renormalised."""
    true = rng.dirichlet(np.ones(modes), count)
    outcome = np.minimum((rng.random((count, 1)) > np.cumsum(true, axis=1)).sum(axis=1),
                         modes - 1)
    reported = temperature_scaled(true, 1.0 / power)
    positions = np.zeros((count, modes, 1, 2))
    positions[:, :, 0, 0] = 10.0 * np.arange(modes)  # mode m ends at x = 10 m
    truth = np.zeros((count, 1, 2))
    truth[:, 0, 0] = 10.0 * outcome  # the outcome's mode is the closest
    return reported, outcome, positions, truth, np.ones((count, 1), bool)


@pytest.mark.parametrize('power', [3.0, 0.4])
def test_temperature_scaling_lowers_the_ece_of_miscalibrated_kept_sets(power):
    reported, outcome, positions, truth, valid = known_outcomes(np.random.default_rng(2),
                                                                power=power)
    temperature = fit_temperature(reported, outcome)
    assert temperature == pytest.approx(power, rel=0.2)  # undoes the distortion
    before = expected_calibration_error(calibration_counts(positions, reported, truth, valid))
    after = expected_calibration_error(calibration_counts(
        positions, temperature_scaled(reported, temperature), truth, valid))
    assert before > 0.05 and after < 0.5 * before
    # Calibrated weights need no temperature.
    calibrated = temperature_scaled(reported, power)
    assert fit_temperature(calibrated, outcome) == pytest.approx(1.0, rel=0.15)


def calibration_batch(num_agents=6, num_modes=16, num_steps=6):
    positions, probabilities, covariances, current, headings = synthetic_forecasts(
        np.random.default_rng(3), num_agents, num_modes=num_modes, num_steps=num_steps)
    poses = np.column_stack([current, np.zeros((num_agents, 3)), np.sin(headings / 2),
                             np.cos(headings / 2)])
    modes = [num_modes] * (num_agents - 2) + [8, 8]  # the last two do not fit the head
    return AgentBatch(
        agent_ids=[f'a{i}' for i in range(num_agents)], num_modes=modes,
        num_steps=[num_steps] * num_agents, step_s=np.full(num_agents, 0.1), poses=poses,
        positions=[p[:k].ravel() for p, k in zip(positions, modes)],
        covariances=[c[:k].ravel() for c, k in zip(covariances, modes)],
        probabilities=[p[:k] for p, k in zip(probabilities, modes)])


def test_the_pipeline_calibrates_after_selection_and_keeps_the_set():
    batch = calibration_batch()
    plain = EmHead.identity(HeadConfig(num_modes=16, num_steps=6, step_s=0.1))
    calibrated = EmHead.identity(HeadConfig(num_modes=16, num_steps=6, step_s=0.1,
                                            calibration={'nms': 2.5, 'greedy': 0.5}))
    for method, temperature in (('nms', 2.5), ('greedy', 0.5), ('merge', None)):
        config = PruningConfig(selection=method, num_modes=4, nms_distance_m=1.0)
        before, after = prune(batch, config, plain), prune(batch, config, calibrated)
        assert after.selection == before.selection and after.errors == []
        for index in range(len(batch)):
            (paths, weights, covariances, sources), (paths_c, weights_c, covariances_c,
                                                     sources_c) = (before.kept[index],
                                                                   after.kept[index])
            np.testing.assert_array_equal(paths_c, paths)
            np.testing.assert_array_equal(covariances_c, covariances)
            if sources is not None:
                np.testing.assert_array_equal(sources_c, sources)
            if temperature is None or index >= 4:  # no temperature, or not rescored
                np.testing.assert_array_equal(weights_c, weights)
            else:
                np.testing.assert_allclose(weights_c, temperature_scaled(weights, temperature),
                                           rtol=1e-9)
                assert (np.diff(weights_c) <= 0).all()
    # The floor applies to the calibrated probabilities: softened, more modes stay.
    config = PruningConfig(selection='nms', num_modes=4, nms_distance_m=1.0,
                           min_probability=0.2)
    floored = prune(batch, config, calibrated)
    full = prune(batch, PruningConfig(selection='nms', num_modes=4, nms_distance_m=1.0),
                 calibrated)
    for index in range(4):
        weights = full.kept[index][1]
        expected = max(int((weights >= 0.2).sum()), 1)
        assert len(floored.kept[index][1]) == expected
        np.testing.assert_array_equal(floored.kept[index][0], full.kept[index][0][:expected])


def test_evaluate_prints_each_em_rows_change_and_scores_the_calibration(data, tmp_path):
    from wta_pruner.workbench.log_commands import evaluate_logs, format_evaluation
    _, _, log = data
    save_head(EmHead.identity(HeadConfig(num_modes=64, num_steps=SIM.num_steps,
                                         step_s=SIM.forecast_step_s,
                                         calibration={'nms': 3.0})), str(tmp_path / 'head'))
    result = evaluate_logs([log], head=str(tmp_path / 'head'), num_modes=5, nms_distance=2.5,
                           num_resamples=50, methods=['greedy', 'nms'])
    rows = {r['method']: r for r in result['rows']}
    nms, em = rows['NMS'], rows['NMS+EM']
    # The kept set is the same; its probabilities are softened, so the ECE moves.
    for key in ('min_ade', 'min_fde', 'miss'):
        assert em[key]['mean'] == pytest.approx(nms[key]['mean'], rel=1e-9)
        assert em['change'][key]['absolute'] == pytest.approx(0.0, abs=1e-9)
    assert em['ece']['mean'] != pytest.approx(nms['ece']['mean'], abs=1e-4)
    for key in ('brier_min_fde', 'nll', 'ece'):
        assert em['change'][key]['absolute'] == pytest.approx(
            em[key]['mean'] - nms[key]['mean'])
    assert em['change']['brier_min_fde']['relative'] == pytest.approx(
        (em['brier_min_fde']['mean'] - nms['brier_min_fde']['mean'])
        / nms['brier_min_fde']['mean'])
    # Without a temperature for greedy, its +EM row is its row.
    assert rows['greedy+EM']['ece']['mean'] == pytest.approx(rows['greedy']['ece']['mean'])
    assert 'change' not in nms
    text = format_evaluation(result)
    line = next(t for t in text.splitlines() if t.startswith('NMS+EM'))
    change = em['change']['brier_min_fde']['relative']
    assert f'{em["brier_min_fde"]["mean"]:.3f} [' in line and f'{100 * change:+.1f}%' in line
    assert '+0.0%' in line  # minADE and minFDE unchanged
    assert f'{em["change"]["ece"]["absolute"]:+.3f}' in line


# The demo test's thresholds, measured with tools/demo_gain_seeds.py (docs/testing.md,
# "Thresholds with margins"): over 8 training seeds on each CPU level, one head's
# relative minFDE gain on the demo log was, for greedy, mean 0.164 (sd 0.021) on
# x86-64-v3 and 0.173 (sd 0.023) on x86-64-v2, and for NMS 0.082 (sd 0.023) and 0.091
# (0.025). Another CPU moves a training as a seed does (seed 0: greedy 0.154 on v3,
# 0.219 on v2), so the test averages three heads (seeds 0-2), whose mean has an sd of
# sd / sqrt(3); each threshold is at most that mean minus 3 sd on every level (greedy
# +0.127 on v3, +0.134 on v2; NMS +0.042, +0.049), and still a gain.
DEMO_GREEDY_GAIN = 0.10
DEMO_NMS_GAIN = 0.03
DEMO_SEEDS = (0, 1, 2)


@pytest.mark.slow  # training on 140 s of scenes, three times
def test_on_the_demo_heads_lower_greedys_and_nms_min_fde(tmp_path):
    # The demo generator's weights are WTA-like: each behaviour's prior shared by its
    # modes with noise, so greedy keeps duplicates and NMS noisy representatives. Heads
    # fitted on other seeds' scenes and chosen for minFDE must make both keep better
    # modes of the demo's own log: the paper's effect, trajectories unchanged. (The
    # default guard keeps no head here: with a few validation tracks its bounds are
    # beyond the tolerance; docs/research.md.)
    from demo_heads import demo_sets, fit_demo_head, min_fde_gain, MODES, NMS_DISTANCE
    from wta_pruner.pruner.methods import select
    demo, train, val = demo_sets(tmp_path)
    gains = {'greedy': [], 'nms': []}
    for training_seed in DEMO_SEEDS:
        head, report = fit_demo_head(train, val, training_seed)
        assert report.chosen != 'identity'
        rescored = demo.rescored(head)
        for method in gains:
            before, after = (select(demo.positions, weights, demo.covariances, method=method,
                                    num_modes=MODES, nms_distance=NMS_DISTANCE)
                             for weights in (demo.probabilities, rescored))
            gains[method].append(min_fde_gain(demo, rescored, method))
            # The kept modes are input modes, as they were: only which ones changed.
            for kept in (before, after):
                np.testing.assert_array_equal(kept.positions, np.take_along_axis(
                    demo.positions, kept.source_indices[:, :, None, None], axis=1))
            assert not np.array_equal(after.source_indices, before.source_indices)
    assert np.mean(gains['greedy']) >= DEMO_GREEDY_GAIN, gains
    assert np.mean(gains['nms']) >= DEMO_NMS_GAIN, gains


def test_the_diagnosis_rows_say_what_they_measure(data):
    from wta_pruner.workbench.em_diagnosis import diagnose
    _, _, log = data
    forecasts, _ = head_data(logs_with_truth([log]))
    diagnosis = diagnose(forecasts, forecasts, num_modes=5, nms_distance=2.5,
                         experiments=('room', 'weights'), checkpoints=(1,))
    rows = diagnosis.rows
    assert list(rows)[:4] == ['no head', 'oracle: responsibilities T=1',
                              'oracle: responsibilities T=10', 'oracle: clustered T=1']
    for m in METHODS:
        # Weights from the truth keep closer modes than any the message can give.
        assert rows['oracle: responsibilities T=1']['test'][m]['min_fde'] < 0.5 * rows[
            'no head']['test'][m]['min_fde']
        # Uniform kept probabilities are calibrated by construction: one hit in M modes.
        assert rows['uniform weights, no head']['test'][m]['ece'] == pytest.approx(0.0,
                                                                                   abs=1e-12)
    head_rows = [name for name in rows if name.endswith('@1')]
    assert head_rows == ['uniform weights, posterior T=10 @1', 'uniform weights, clustered T=3 @1',
                         'noisy weights, posterior T=10 @1', 'noisy weights, clustered T=3 @1']
    for name in head_rows:
        assert set(rows[name]['passes']) == set(METHODS)
        assert all(isinstance(v, bool) for v in rows[name]['passes'].values())
    assert rows['no head']['passes'] is None
    with pytest.raises(ValueError, match='unknown experiments'):
        diagnose(forecasts, forecasts, experiments=('luck',))


@pytest.mark.parametrize('target, temperature', [('clustered', 3.0)])
def test_a_trained_candidate_learns_its_target(data, target, temperature):
    # The E-step's responsibilities differ from the demo's noisy weights; a candidate
    # trained towards them must come closer to them than the weights it starts from,
    # on forecasts it neither trained nor stopped on (the choice among candidates is
    # the guard's business, not training's).
    from wta_pruner.pruner.weights import log_weights
    from wta_pruner.workbench.em import clustered, posterior, trajectory_log_likelihood
    train, val, _ = data
    train, held = split_by_track(train, 0.3, seed=1)
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    head, _ = fit_head(train, val, config, temperatures=(temperature,), epochs=4,
                       targets=(target,), selection_modes=5, nms_distance=2.5,
                       progress=None, calibrate=False)
    log_p = log_weights(held.probabilities)
    wanted = posterior(log_p, trajectory_log_likelihood(
        held.positions, held.covariances, held.truth, held.valid, 1.0), temperature)
    if target == 'clustered':
        wanted = clustered(wanted, held.positions, held.probabilities, 2.5)
    assert np.abs(wanted - held.probabilities).sum(axis=1).mean() > 0.5  # a target to learn

    def loss(weights):
        with np.errstate(divide='ignore', invalid='ignore'):
            return float(-np.mean(np.where(wanted > 0, wanted * np.log(weights), 0.0).sum(1)))
    assert loss(held.rescored(head)) < loss(held.probabilities) - 0.01


def test_a_head_must_show_a_gain_and_few_long_tracks_count_as_few():
    rng = np.random.default_rng(11)
    tracks = np.repeat(np.arange(30), 20).astype(str)
    base = {'brier_min_fde': rng.uniform(0.5, 1.5, 600), 'min_fde': rng.uniform(0.2, 1, 600),
            'nll': rng.normal(20.0, 5.0, 600)}
    means = {k: {'nms': float(v.mean())} for k, v in base.items()}
    # The same kept sets as no head's on validation: nothing shown, nothing kept.
    same = {k: v.copy() for k, v in base.items()}
    bounds = worse_bounds(same, base, tracks)
    table = [dict(name='identity', **means),
             dict(name='same', bound={k: {'nms': v} for k, v in bounds.items()}, **means)]
    assert pick_admissible(table, ['nms']) == 0
    assert table[1]['verdict'].startswith('refused: no brier gain shown')
    assert table[0]['verdict'] == 'no head'
    # A steady gain is kept, and says so.
    better = {k: v - 0.02 * rng.random(600) for k, v in base.items()}
    bounds = worse_bounds(better, base, tracks)
    table.append(dict(name='better', bound={k: {'nms': v} for k, v in bounds.items()},
                      **{k: {'nms': float(v.mean())} for k, v in better.items()}))
    assert pick_admissible(table, ['nms']) == 2 and table[2]['verdict'] == 'kept'
    # One track's forecasts are one observation: its spread is unknown, its bound open.
    one = np.zeros(600, dtype=str)
    assert worse_bounds(better, base, one)['min_fde'] == float('inf')
    # Two long tracks bound the mean far more loosely than thirty short ones.
    two = np.repeat(['a', 'b'], 300)
    assert worse_bounds(better, base, two)['min_fde'] == float('inf')  # below 20 tracks
    wider = worse_bounds(better, base, two, min_tracks=2)['min_fde'] - float(
        np.mean(better['min_fde'] - base['min_fde']))
    narrow = bounds['min_fde'] - float(np.mean(better['min_fde'] - base['min_fde']))
    assert wider > 2.0 * narrow > 0


def test_the_candidate_table_shows_each_bound_and_why_a_row_was_refused():
    from wta_pruner.tooling.tables import format_candidates
    table = [row('identity', brier_min_fde=1.0, min_fde=0.50, nll=40.0, ece=0.05),
             row('worse', brier_min_fde=0.9, min_fde=0.49, nll=39.0, ece=0.05),
             row('better', brier_min_fde=0.8, min_fde=0.45, nll=35.0, ece=0.04)]
    table[1]['bound'] = {'brier_min_fde': {'nms': -0.05}, 'min_fde': {'nms': 0.012},
                         'nll': {'nms': -0.5}}
    table[2]['bound'] = {'brier_min_fde': {'nms': -0.1}, 'min_fde': {'nms': -0.02},
                         'nll': {'nms': -2.0}}
    assert pick_admissible(table, ['nms']) == 2
    text = format_candidates(table, ['nms'], 'better')
    lines = text.splitlines()
    assert lines[0].split()[:4] == ['candidate', 'nms', 'brier', 'bound']
    worse = next(line for line in lines if 'worse' in line.split()[0:2])
    assert '+0.012' in worse and 'refused: nms minFDE bound +0.012 > 0.0025' in worse
    assert lines[-1].startswith('* better') and lines[-1].rstrip().endswith('kept')


def test_training_is_the_same_whatever_method_the_head_serves(data):
    # A candidate stops on its own target's held-out loss: what it learns cannot depend
    # on a kept set of NMS (or any method) that the fit may not even serve.
    train, val, _ = data
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    heads, trained = [], []
    for methods in (['greedy'], ['nms']):
        _, report = fit_head(train, val, config, temperatures=(3.0,), epochs=3,
                             targets=('clustered',), methods=methods, selection_modes=5,
                             nms_distance=2.5, progress=None, calibrate=False)
        trained.append({k: report.by_candidate['temperature 3'][k]
                        for k in ('val_nll', 'epochs')})
        heads.append(report.heads['temperature 3'])
    assert trained[0] == trained[1]
    for name, weights in heads[0].weights.items():
        np.testing.assert_array_equal(weights, heads[1].weights[name])


def test_fit_ems_last_line_says_what_the_head_does_or_what_refused_the_best():
    from wta_pruner.workbench.log_commands import describe_choice
    table = [row('identity', brier_min_fde=1.0, min_fde=0.50, nll=40.0),
             row('sharp', brier_min_fde=0.85, min_fde=0.60, nll=30.0),
             row('small', brier_min_fde=0.98, min_fde=0.49, nll=39.0)]
    for candidate in table[1:]:
        candidate['bound'] = {k: {'nms': candidate[k]['nms'] - table[0][k]['nms'] + 0.005}
                              for k in GUARDED_METRICS}
        candidate['change'] = {k: {'nms': [candidate[k]['nms'] - table[0][k]['nms'] - 0.01,
                                           candidate[k]['nms'] - table[0][k]['nms'] + 0.005]}
                               for k in GUARDED_METRICS}
    training = {'candidates': table, 'validated_for': {'methods': ['nms']}}
    chosen = pick_admissible(table, ['nms'])
    assert table[chosen]['name'] == 'small'
    line = describe_choice(dict(training, chosen='small'), 5)
    assert 'small' in line and 'minFDE_5 0.500 -> 0.490 (-0.01 [-0.02, -0.005])' in line
    # Nothing qualifies: said, with the figure that refused the best by brier.
    table[2]['bound']['nll']['nms'] = 5.0
    assert pick_admissible(table, ['nms']) == 0
    line = describe_choice(dict(training, chosen='identity'), 5)
    assert line.startswith('result: no candidate qualified for nms')
    assert 'the saved head is the identity' in line
    assert 'sharp, was refused: nms minFDE bound +0.105 > 0.0025' in line

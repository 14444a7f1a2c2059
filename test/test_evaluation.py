"""Evaluation metrics on constructed cases, and the ``evaluate`` command on a simulated log."""

import argparse
import json
import math
import os

import numpy as np
import pytest

from wta_pruner.workbench import evaluation
from wta_pruner.workbench.evaluation import displacement_errors

FAR = 100.0


def _case(errors, far_mode=True):
    """Build modes (N, M, T, 2) as truth + errors, truth (N, T, 2) along x, all valid."""
    errors = np.asarray(errors, dtype=np.float64)  # (N, M, T, 2)
    num_agents, _, num_steps, _ = errors.shape
    truth = np.zeros((num_agents, num_steps, 2))
    truth[..., 0] = np.arange(1, num_steps + 1) * 10.0
    modes = truth[:, None] + errors
    if far_mode:
        modes = np.concatenate([modes, truth[:, None] + FAR], axis=1)
    return modes, truth, np.ones((num_agents, num_steps), dtype=bool)


def _error(num_steps=5, at=None):
    """Return a (T, 2) error, zero except the {step: (dx, dy)} of ``at``."""
    error = np.zeros((num_steps, 2))
    for step, value in (at or {}).items():
        error[step] = value
    return error


def _disagreeing_case():
    """Agents on which the three miss definitions disagree (T = 5 steps of 1 s)."""
    spike = _error(at={1: (0.0, 2.5)})  # small ADE, one far step
    uniform = np.tile([1.5, 0.0], (5, 1))  # 1.5 m off everywhere
    errors = [
        [_error(at={4: (2.5, 0.0)}), _error(at={4: (FAR, FAR)})],  # 2.5 m ahead at the end
        [_error(at={2: (0.0, 3.0), 4: (0.0, 1.5)}), _error(at={4: (FAR, FAR)})],  # sideways
        [_error(at={4: (0.0, 2.5)}), _error(at={4: (FAR, FAR)})],  # 2.5 m along y
        [spike, uniform],
    ]
    modes, truth, valid = _case(errors, far_mode=False)
    return modes, truth, valid


def test_miss_definitions_disagree_on_constructed_agents():
    modes, truth, valid = _disagreeing_case()
    headings = np.array([0.0, 0.0, math.pi / 2, 0.0])
    fast = np.full(4, 20.0)  # factor 1: 1.8 m lateral / 3.6 m longitudinal at 5 s
    argoverse = evaluation.miss('argoverse', modes, truth, valid)
    nuscenes = evaluation.miss('nuscenes', modes, truth, valid)
    waymo = evaluation.miss('waymo', modes, truth, valid, headings=headings, speeds=fast,
                            step_s=1.0)
    np.testing.assert_array_equal(argoverse, [1, 0, 1, 0])
    np.testing.assert_array_equal(nuscenes, [1, 1, 1, 0])
    np.testing.assert_array_equal(waymo, [0, 0, 0, 0])
    # Slow agents: thresholds halve (0.9 / 1.8 m); agent 3's first mode ends on the truth.
    slow = evaluation.miss('waymo', modes, truth, valid, headings=headings,
                           speeds=np.full(4, 1.0), step_s=1.0)
    np.testing.assert_array_equal(slow, [1, 1, 1, 0])
    # Agent 2's error is longitudinal only in its own frame: heading 0 makes it lateral.
    sideways = evaluation.miss('waymo', modes, truth, valid, headings=np.zeros(4), speeds=fast,
                               step_s=1.0)
    np.testing.assert_array_equal(sideways, [0, 0, 1, 0])


def test_nuscenes_best_mode_is_the_smallest_maximum_not_the_min_ade_mode():
    modes, truth, valid = _disagreeing_case()
    ade, _ = displacement_errors(modes, truth, valid)
    assert np.argmin(ade[3]) == 0  # the spiky mode has the smaller ADE, max 2.5 m
    # ... yet the agent is a hit, as in the devkit: the uniform mode stays within 1.5 m.
    assert evaluation.nuscenes_miss(modes, truth, valid)[3] == 0.0
    assert evaluation.nuscenes_miss(modes[3:, :1], truth[3:], valid[3:])[0] == 1.0


def test_miss_boundaries_and_invalid_steps():
    modes, truth, valid = _case([[_error(at={4: (2.0, 0.0)})]])
    assert evaluation.argoverse_miss(modes, truth, valid)[0] == 0.0  # > 2 m misses
    assert evaluation.nuscenes_miss(modes, truth, valid)[0] == 1.0  # >= 2 m misses
    # A far step that is not valid counts for nothing; the final step is then step 3.
    modes, truth, valid = _case([[_error(at={1: (0.0, 9.0), 4: (9.0, 0.0)})]])
    valid[0, [1, 4]] = False
    assert evaluation.nuscenes_miss(modes, truth, valid)[0] == 0.0
    assert evaluation.argoverse_miss(modes, truth, valid)[0] == 0.0
    # An agent without a valid step gets NaN.
    valid[:] = False
    for name in ('argoverse', 'nuscenes'):
        assert np.isnan(evaluation.miss(name, modes, truth, valid)[0])


def test_waymo_thresholds_interpolate_clamp_and_scale():
    lateral, longitudinal = evaluation.waymo_thresholds(np.array([2.0, 3.0, 4.0, 6.5, 9.0]),
                                                        np.full(5, 20.0))
    np.testing.assert_allclose(lateral, [1.0, 1.0, 1.4, 2.4, 3.0])
    np.testing.assert_allclose(longitudinal, [2.0, 2.0, 2.8, 4.8, 6.0])
    np.testing.assert_allclose(evaluation.waymo_speed_scale([0.0, 1.4, 6.2, 11.0, 30.0]),
                               [0.5, 0.5, 0.75, 1.0, 1.0])
    lateral, _ = evaluation.waymo_thresholds(5.0, 6.2)
    assert lateral == pytest.approx(1.8 * 0.75)


def test_waymo_uses_the_last_valid_step_time():
    # 1.5 m lateral error at the end: a hit at 5 s (1.8 m), a miss at 3 s (1.0 m).
    modes, truth, valid = _case([[_error(at={2: (0.0, 1.5), 4: (0.0, 1.5)})]])
    kwargs = {'headings': np.zeros(1), 'speeds': np.full(1, 20.0), 'step_s': 1.0}
    assert evaluation.waymo_miss(modes, truth, valid, **kwargs)[0] == 0.0
    valid[0, 3:] = False
    assert evaluation.waymo_miss(modes, truth, valid, **kwargs)[0] == 1.0


def test_miss_rate_names_are_checked():
    modes, truth, valid = _disagreeing_case()
    with pytest.raises(ValueError, match='unknown miss rate .*argoverse, nuscenes, waymo'):
        evaluation.miss('ade', modes, truth, valid)
    with pytest.raises(ValueError, match='needs headings'):
        evaluation.miss('waymo', modes, truth, valid)


def _bivariate_density(point, mean, sigma_x, sigma_y, rho):
    cov = np.array([[sigma_x ** 2, rho * sigma_x * sigma_y],
                    [rho * sigma_x * sigma_y, sigma_y ** 2]])
    delta = np.asarray(point) - np.asarray(mean)
    return math.exp(-0.5 * delta @ np.linalg.inv(cov) @ delta) / (
        2.0 * math.pi * math.sqrt(np.linalg.det(cov)))


def test_gmm_nll_matches_a_direct_computation_one_step_two_modes():
    modes = np.array([[[[0.0, 0.0]], [[1.0, 2.0]]]])  # (1, 2, 1, 2)
    covariances = np.array([[[[0.5, 1.5, 0.3]], [[2.0, 0.7, -0.6]]]])
    probabilities = np.array([[1.0, 3.0]])  # normalised over the kept modes: 0.25 / 0.75
    truth = np.array([[[0.4, 1.1]]])
    valid = np.ones((1, 1), dtype=bool)
    direct = -math.log(0.25 * _bivariate_density([0.4, 1.1], [0, 0], 0.5, 1.5, 0.3)
                       + 0.75 * _bivariate_density([0.4, 1.1], [1, 2], 2.0, 0.7, -0.6))
    nll = evaluation.gmm_nll(modes, probabilities, covariances, truth, valid)
    assert nll[0] == pytest.approx(direct, rel=1e-12)
    # Without covariances: isotropic sigma_m.
    iso = -math.log(0.25 * _bivariate_density([0.4, 1.1], [0, 0], 0.8, 0.8, 0.0)
                    + 0.75 * _bivariate_density([0.4, 1.1], [1, 2], 0.8, 0.8, 0.0))
    assert evaluation.gmm_nll(modes, probabilities, None, truth, valid,
                              sigma_m=0.8)[0] == pytest.approx(iso, rel=1e-12)
    # Top-1: the 0.75 mode alone.
    top1 = -math.log(_bivariate_density([0.4, 1.1], [1, 2], 2.0, 0.7, -0.6))
    assert evaluation.top1_nll(modes, probabilities, covariances, truth,
                               valid)[0] == pytest.approx(top1, rel=1e-12)


def test_gmm_nll_is_finite_where_the_direct_product_underflows():
    num_steps, sigma = 40, 0.05
    truth = np.zeros((1, num_steps, 2))
    modes = np.zeros((1, 2, num_steps, 2))
    modes[0, 0, :, 0] = 1.0  # 1 m off at every step
    modes[0, 1, :, 1] = 2.0  # 2 m off
    valid = np.ones((1, num_steps), dtype=bool)
    probabilities = np.array([[0.1, 0.9]])
    per_step = [-0.5 * (d / sigma) ** 2 - 2 * math.log(sigma) - math.log(2 * math.pi)
                for d in (1.0, 2.0)]
    log_terms = [math.log(0.1) + num_steps * per_step[0],
                 math.log(0.9) + num_steps * per_step[1]]
    with np.errstate(under='ignore'):
        product = sum(math.exp(term) for term in log_terms)
    assert product == 0.0  # what a direct computation would take the log of
    expected = -np.logaddexp(*log_terms)
    nll = evaluation.gmm_nll(modes, probabilities, None, truth, valid, sigma_m=sigma)
    assert np.isfinite(nll[0]) and nll[0] == pytest.approx(expected, rel=1e-12)
    # The far mode is the top-1 one: its NLL is larger than the mixture's.
    top1 = evaluation.top1_nll(modes, probabilities, None, truth, valid, sigma_m=sigma)
    assert top1[0] == pytest.approx(-num_steps * per_step[1], rel=1e-12)
    assert top1[0] > nll[0]


def test_probability_concentration_counts_kept_modes_near_the_truth():
    final_errors = [(0.5, 0.0), (0.0, 2.0), (2.1, 0.0)]  # in, in (<=), out
    errors = [[_error(at={4: e}) for e in final_errors]]
    modes, truth, valid = _case(errors, far_mode=False)
    mass = evaluation.probability_concentration(modes, np.array([[2.0, 1.0, 1.0]]), truth,
                                                valid)
    assert mass[0] == pytest.approx(0.75)
    # At the last valid step: step 3 (all errors zero there) makes every mode count.
    valid[0, 4] = False
    assert evaluation.probability_concentration(modes, np.array([[2.0, 1.0, 1.0]]), truth,
                                                valid)[0] == pytest.approx(1.0)


def test_agent_metrics_has_every_column():
    modes, truth, valid = _disagreeing_case()
    columns = evaluation.agent_metrics(modes, np.ones((4, 2)), None, truth, valid,
                                       miss_rate='nuscenes')
    assert set(columns) == set(evaluation.COLUMN_KEYS)
    np.testing.assert_array_equal(columns['miss'], [1, 1, 1, 0])
    np.testing.assert_allclose(columns['min_fde'], [2.5, 1.5, 2.5, 0.0])
    # brier: minFDE + (1 - p)^2 with p = 0.5 of the best of two equally weighted modes.
    np.testing.assert_allclose(columns['brier_min_fde'], columns['min_fde'] + 0.25)


def test_bootstrap_ci_contains_the_mean_and_is_deterministic():
    rng = np.random.default_rng(3)
    values = rng.normal(1.0, 1.0, 200)
    groups = rng.integers(0, 40, 200)
    mean, low, high = evaluation.bootstrap_ci(values, groups, seed=5)
    assert mean == pytest.approx(values.mean())
    assert low < mean < high
    assert evaluation.bootstrap_ci(values, groups, seed=5) == (mean, low, high)
    assert evaluation.bootstrap_ci(values, groups, seed=6) != (mean, low, high)
    # NaN values are left out; no finite value gives NaNs.
    with_nan = np.append(values, np.nan)
    assert evaluation.bootstrap_ci(with_nan, np.append(groups, 0), seed=5)[0] == mean
    assert all(np.isnan(evaluation.bootstrap_ci([np.nan], [0])))


def test_bootstrap_ci_narrows_with_more_tracks():
    rng = np.random.default_rng(0)

    def width(num_tracks):
        values = rng.normal(0.0, 1.0, num_tracks * 3)
        groups = np.repeat(np.arange(num_tracks), 3)
        _, low, high = evaluation.bootstrap_ci(values, groups, num_resamples=500)
        return high - low

    assert width(400) < 0.5 * width(25)


def test_bootstrap_ci_resamples_tracks_not_agents():
    rng = np.random.default_rng(1)
    track_values = rng.normal(0.0, 1.0, 12)
    one_each = evaluation.bootstrap_ci(track_values, np.arange(12), seed=2)
    # Fifty identical agents per track: the same information as one agent per track.
    agents = np.repeat(track_values, 50)
    tracks = np.repeat(np.array([f'track{i:02d}' for i in range(12)]), 50)
    by_track = evaluation.bootstrap_ci(agents, tracks, seed=2)
    np.testing.assert_allclose(by_track, one_each, rtol=1e-12)
    # Resampling the agents one by one would claim a much narrower interval.
    by_agent = evaluation.bootstrap_ci(agents, np.arange(agents.size), seed=2)
    assert by_agent[2] - by_agent[1] < 0.4 * (by_track[2] - by_track[1])


def test_bootstrap_ci_weights_a_drawn_track_by_its_agents():
    # One track of 100 agents at 1.0 and 19 tracks of one agent at 0.0: the agent mean is
    # 100 / 119. A resample with the big track twice has mean 200 / 218 > 0.9, and that
    # happens in about a quarter of the resamples; averaging track means instead would
    # put the upper bound near 0.15.
    values = np.concatenate([np.ones(100), np.zeros(19)])
    groups = np.concatenate([np.zeros(100, dtype=int), np.arange(1, 20)])
    mean, low, high = evaluation.bootstrap_ci(values, groups, num_resamples=2000)
    assert mean == pytest.approx(100 / 119)
    assert low == 0.0 and high > 0.9


def test_bootstrap_ci_checks_its_arguments():
    with pytest.raises(ValueError, match='differ in length'):
        evaluation.bootstrap_ci([1.0, 2.0], [0])
    with pytest.raises(ValueError, match='level'):
        evaluation.bootstrap_ci([1.0], [0], level=1.0)
    assert evaluation.bootstrap_ci([2.0, 2.0], [0, 1]) == (2.0, 2.0, 2.0)


def test_table_row_has_means_cis_and_medians():
    per_agent = {key: np.array([1.0, 2.0, 3.0, 10.0, np.nan]) for key in evaluation.COLUMN_KEYS}
    row = evaluation.table_row(per_agent, np.array(['a', 'a', 'b', 'c', 'd']), 'greedy',
                               num_resamples=200)
    assert row['method'] == 'greedy' and row['agents'] == 4 and row['tracks'] == 3
    for key in evaluation.COLUMN_KEYS:
        assert row[key]['mean'] == pytest.approx(4.0)
        assert row[key]['low'] <= 4.0 <= row[key]['high']
    assert row['nll_median'] == pytest.approx(2.5)
    assert row['nll_top1_median'] == pytest.approx(2.5)


def test_truth_headings_and_speeds_for_the_waymo_frame():
    from wta_pruner.workbench.evaluation import agent_speeds, truth_headings
    from wta_pruner.tooling.tracks import TrackHistory
    step_ns = 200_000_000
    current = np.array([[0.0, 0.0], [5.0, 5.0], [0.0, 0.0]])
    truth = np.zeros((3, 4, 2))
    truth[0, :, 1] = [1.0, 2.0, 3.0, 4.0]  # north at 5 m/s
    truth[1] = 5.0 + np.array([[0.01, 0.0]] * 4)  # standing still
    truth[2, :, 0] = [-1.0, -2.0, 0.0, 0.0]  # west, then its last two steps are invalid
    valid = np.ones((3, 4), dtype=bool)
    valid[2, 2:] = False
    headings = truth_headings(current, truth, valid, fallback=np.array([0.3, 0.7, 0.0]))
    np.testing.assert_allclose(headings, [math.pi / 2, 0.7, math.pi])
    # Speeds: agent a seen one step before the stamp 1 m south; agent b only in the future.
    tracks = TrackHistory()
    tracks.add_frame(800_000_000, ['a'], np.array([[0.0, -1.0]]))
    speeds = agent_speeds(tracks, ['a', 'b'], 1_000_000_000, step_ns, current[:2],
                          truth[:2], valid[:2])
    np.testing.assert_allclose(speeds, [5.0, 0.01 / 0.2])


# --- the evaluate command, end to end on a simulated log --------------------------------

@pytest.fixture(scope='module')
def simulated(tmp_path_factory):
    """Write a short simulated log, an identity EM head and a head for the wrong K."""
    from wta_pruner.pruner.em_head import EmHead, HeadConfig, save_head
    from wta_pruner.tooling.simulation import SimulationConfig
    from wta_pruner.tooling.simulated_log import write_simulated_log
    root = tmp_path_factory.mktemp('evaluation')
    log = str(root / 'sim.mcap')
    write_simulated_log(log, SimulationConfig(seed=1, duration_s=8.0))
    head = str(root / 'head')
    save_head(EmHead.identity(HeadConfig(num_modes=64, num_steps=25, step_s=0.2)), head)
    wrong = str(root / 'head_k32')
    save_head(EmHead.identity(HeadConfig(num_modes=32, num_steps=25, step_s=0.2)), wrong)
    return {'root': root, 'log': log, 'head': head, 'wrong_head': wrong}


@pytest.fixture(scope='module')
def collected(simulated):
    """Score the simulated log with the identity head."""
    from wta_pruner.workbench.log_commands import collect_logs
    return collect_logs([simulated['log']], head=simulated['head'], num_modes=5,
                        nms_distance=1.0)


def test_evaluate_logs_rows_in_the_papers_layout(simulated):
    from wta_pruner.workbench.log_commands import evaluate_logs
    result = evaluate_logs([simulated['log']], head=simulated['head'], num_resamples=200)
    rows = {row['method']: row for row in result['rows']}
    assert [row['method'] for row in result['rows']] == [
        'greedy', 'NMS', 'merging', 'aggregation', 'greedy+EM', 'NMS+EM', 'merging+EM',
        'aggregation+EM']
    counts = result['counts']
    assert counts['agents'] > 20 and counts['tracks'] >= 3
    assert counts['rescored'] == counts['agents'] and counts['not_rescored'] == 0
    assert result['notices'] == []
    for row in result['rows']:
        assert row['agents'] == counts['agents'] and row['tracks'] == counts['tracks']
        for key in evaluation.COLUMN_KEYS:
            assert row[key]['low'] <= row[key]['mean'] <= row[key]['high'], (row['method'], key)
        assert 0.0 <= row['miss']['mean'] <= 1.0 and 0.0 <= row['mass_within']['mean'] <= 1.0
        assert row['brier_min_fde']['mean'] >= row['min_fde']['mean']
    # On these over-segmented scenes merging lowers the final error of greedy top-5.
    assert rows['merging']['min_fde']['mean'] < rows['greedy']['min_fde']['mean']
    # An untrained head is the identity: the +EM rows are the rows without it (the head
    # computes in float32, so weight-dependent values agree to float32 rounding).
    for label in ('greedy', 'NMS', 'merging'):
        for key in evaluation.COLUMN_KEYS:
            for stat in ('mean', 'low', 'high'):
                assert rows[label + '+EM'][key][stat] == pytest.approx(
                    rows[label][key][stat], rel=1e-6, abs=1e-9), (label, key, stat)
    assert result['settings']['miss_rate'] == 'argoverse'
    assert result['settings']['nms_distance_m'] == 1.0


def test_identity_head_keeps_exactly_the_same_modes(collected):
    rows = collected.rows
    for label in ('greedy', 'NMS'):
        before, groups, rescored = rows[label].arrays()
        after, groups_after, _ = rows[label + '+EM'].arrays()
        assert rescored.all()
        np.testing.assert_array_equal(groups, groups_after)
        for key in ('min_ade', 'min_fde', 'miss', 'nll_top1'):
            np.testing.assert_array_equal(after[key], before[key])
    # The EM rows differ from one another: greedy and NMS keep different modes.
    greedy, _, _ = rows['greedy'].arrays()
    merging, _, _ = rows['merging'].arrays()
    assert not np.array_equal(greedy['min_fde'], merging['min_fde'])


def test_a_head_that_does_not_fit_is_reported_not_fatal(simulated):
    from wta_pruner.workbench.log_commands import evaluate_logs
    result = evaluate_logs([simulated['log']], head=simulated['wrong_head'], num_resamples=50)
    counts = result['counts']
    assert counts['rescored'] == 0 and counts['not_rescored'] == counts['agents'] > 0
    assert [row['method'] for row in result['rows']] == ['greedy', 'NMS', 'merging',
                                                         'aggregation']
    assert any(f'does not fit {counts["agents"]} agent forecasts' in notice
               and 'K=32' in notice for notice in result['notices'])
    assert any('no +EM rows' in notice for notice in result['notices'])


def test_miss_rate_choice_changes_only_the_miss_column(simulated):
    from wta_pruner.workbench.log_commands import evaluate_logs
    results = {name: evaluate_logs([simulated['log']], miss_rate=name, num_resamples=20)
               for name in evaluation.MISS_RATES}
    greedy = {name: result['rows'][0] for name, result in results.items()}
    assert greedy['waymo']['min_fde'] == greedy['argoverse']['min_fde']
    misses = {name: row['miss']['mean'] for name, row in greedy.items()}
    assert len(set(misses.values())) > 1, misses
    assert results['waymo']['settings']['miss_rate_definition'].startswith('waymo')


def test_evaluate_command_prints_writes_json_figures_and_direct(simulated, capsys):
    from wta_pruner.cli.evaluate import add_evaluate_command
    parser = argparse.ArgumentParser()
    add_evaluate_command(parser.add_subparsers(dest='command'))
    out_json = simulated['root'] / 'out' / 'evaluation.json'
    figures = simulated['root'] / 'figures'
    args = parser.parse_args(['evaluate', simulated['log'], '--em-head', simulated['head'],
                              '--direct', simulated['log'], '--modes', '4', '--bootstrap', '100',
                              '--json', str(out_json), '--figures', str(figures)])
    result = args.func(args)
    text = capsys.readouterr().out
    assert 'brier-minFDE_4' in text and 'NLL top-4 median' in text
    assert 'miss rate: argoverse' in text and 'NMS threshold 1 m' in text
    assert 'merge seeding nms' in text
    assert (f'{result["counts"]["agents"]} agent forecasts scored on '
            f'{result["counts"]["tracks"]} tracks') in text
    assert 'direct-64' in text and 'not M=4' in text
    greedy = result['rows'][0]
    assert f'{greedy["min_fde"]["mean"]:.3f} [{greedy["min_fde"]["low"]:.2f}, ' in text
    saved = json.loads(out_json.read_text())
    assert [row['method'] for row in saved['rows']][-1] == 'direct-64'
    assert saved['settings']['num_modes'] == 4 and saved['settings']['em_head']
    assert saved['rows'][0]['nll_median'] == pytest.approx(greedy['nll_median'])
    for name in ('minfde_cdf.png', 'weight_by_rank.png', 'example_agent.png'):
        assert (figures / name).stat().st_size > 5000
    # A miss-rate name that does not exist is refused by the parser.
    with pytest.raises(SystemExit):
        parser.parse_args(['evaluate', simulated['log'], '--miss-rate', 'ade'])


def test_invalid_settings_and_logs_without_forecasts(simulated):
    from wta_pruner.workbench.log_commands import evaluate_logs
    from wta_pruner.tooling.log_data import FORECAST_TYPE, TRACK_TYPE
    from wta_pruner.tooling.mcap_log import LogWriter
    with pytest.raises(ValueError, match='unknown miss rate'):
        evaluate_logs([simulated['log']], miss_rate='minfde')
    with pytest.raises(ValueError, match='M .* >= 1'):
        evaluate_logs([simulated['log']], num_modes=0)
    empty = str(simulated['root'] / 'empty.mcap')
    with LogWriter(empty) as writer:
        writer.channel('/tracks', TRACK_TYPE)
        writer.channel('/forecasts', FORECAST_TYPE)
    with pytest.raises(ValueError, match='no agent forecasts with a ground-truth future'):
        evaluate_logs([empty])


def test_overlapping_intervals_and_few_tracks_are_named():
    from wta_pruner.workbench.scoring import overlapping_rows, seed_spread, spread
    rows = [{'method': 'a', 'brier_min_fde': {'mean': 1.0, 'low': 0.9, 'high': 1.1}},
            {'method': 'b', 'brier_min_fde': {'mean': 1.15, 'low': 1.05, 'high': 1.25}},
            {'method': 'c', 'brier_min_fde': {'mean': 2.0, 'low': 1.9, 'high': 2.1}},
            {'method': 'd', 'brier_min_fde': {'mean': 1.3, 'low': 1.25, 'high': 1.4}}]
    assert overlapping_rows(rows, 'brier_min_fde') == [('a', 'b'), ('b', 'd')]
    assert spread([1.0, 3.0, float('nan'), 2.0]) == {'mean': 2.0, 'min': 1.0, 'max': 3.0}
    by_seed = {seed: {scene: {'rows': [{'method': 'm', 'brier_min_fde': {
        'mean': value, 'low': value - 0.1, 'high': value + 0.3}}]}
        for scene, value in (('x', 1.0 + seed), ('y', 2.0 + 2 * seed))} for seed in (0, 1)}
    table = seed_spread(by_seed)
    assert table['m']['x'] == pytest.approx({'mean': 1.5, 'min': 1.0, 'max': 2.0,
                                             'ci_half_width': 0.2})
    assert table['m']['average']['mean'] == pytest.approx(2.25)  # (1.5 + 3) / 2 per seed
    assert (table['m']['average']['min'], table['m']['average']['max']) == (1.5, 3.0)


def test_expected_calibration_error_on_cases_of_known_calibration():
    from wta_pruner.workbench.evaluation import (calibration_counts, ece_ci,
                                                 expected_calibration_error, reliability)
    # Two kept modes ending at x = 0 and x = 10; the truth ends at one of them.
    modes = np.zeros((10, 2, 1, 2))
    modes[:, 1, 0, 0] = 10.0
    truth = np.zeros((10, 1, 2))
    truth[7:, 0, 0] = 10.0  # the first mode is right 7 times in 10
    valid = np.ones((10, 1), bool)
    calibrated = calibration_counts(modes, np.tile([0.7, 0.3], (10, 1)), truth, valid)
    assert expected_calibration_error(calibrated) == pytest.approx(0.0, abs=1e-12)
    table = reliability(calibrated)
    assert table['count'][7] == 10 and table['count'][3] == 10
    assert table['hit_rate'][7] == pytest.approx(0.7) and table['hit_rate'][3] == (
        pytest.approx(0.3))
    # Overconfident: 0.9 / 0.1 for a 0.7 / 0.3 world: |0.7 - 0.9| on both bins.
    overconfident = calibration_counts(modes, np.tile([0.9, 0.1], (10, 1)), truth, valid)
    assert expected_calibration_error(overconfident) == pytest.approx(0.2)
    # Weights of any scale are normalised over the kept modes first.
    scaled = calibration_counts(modes, np.tile([9.0, 1.0], (10, 1)), truth, valid)
    np.testing.assert_allclose(scaled, overconfident)
    # No valid step: nothing counted.
    assert calibration_counts(modes, np.tile([0.5, 0.5], (10, 1)), truth,
                              np.zeros((10, 1), bool)).sum() == 0.0
    value, low, high = ece_ci(overconfident, np.arange(10) // 2, num_resamples=200)
    assert value == pytest.approx(0.2) and low <= value <= high


def test_the_seed_spread_of_saved_results(tmp_path):
    from wta_pruner.workbench.experiments import seed_folder, SPREAD_METRICS, write_seed_spread
    import io

    def cell(mean):
        return {'mean': mean, 'low': mean - 0.1, 'high': mean + 0.1}

    def rows(offset):
        return [{'method': method, **{key: cell(base + offset) for key in
                                      ('brier_min_fde',) + SPREAD_METRICS}}
                for method, base in (('greedy', 1.0), ('greedy+EM', 0.5))]
    em = {seed: {'a': {'rows': rows(seed)}, 'b': {'rows': rows(2 * seed)}} for seed in (0, 1)}
    wta = {seed: {scene: {m: {'min_ade': 1.0, 'min_fde': 2.0 + seed}
                          for m in ('oracle', 'greedy', 'nms', 'merge', 'direct')}
                  for scene in ('a', 'b')} for seed in (0, 1)}
    summary = write_seed_spread(str(tmp_path), wta, em, io.StringIO())
    # Seed 0: both scenes at the base; seed 1: +1 and +2, so its scene mean is +1.5.
    assert summary['em']['greedy']['average'] == pytest.approx(
        {'mean': 1.75, 'min': 1.0, 'max': 2.5, 'ci_half_width': 0.1})
    assert summary['em_metrics']['ece']['greedy+EM']['max'] == pytest.approx(2.0)
    assert summary['wta_failure']['a']['greedy']['min_fde']['max'] == 3.0
    assert seed_folder('root', 0) == 'root' and seed_folder('root', 2).endswith('seed_2')
    assert (tmp_path / 'seed_spread.json').is_file()


def test_the_ablation_spread_over_seeds(tmp_path):
    from wta_pruner.workbench.experiments import write_seed_spread
    import io

    def average(offset):
        cells = {'brier_min_fde': 1.0 + offset, 'miss': 0.1, 'ece': 0.05 * (1 + offset),
                 'nll': 10.0}
        return {'no head': {'greedy': dict(cells)},
                'all': {'greedy+EM': {**cells, 'brier_min_fde': 0.8 + 2 * offset}}}
    ablations = {seed: {'by_scene': {}, 'average': average(0.1 * seed)} for seed in (0, 1, 2)}
    wta = {seed: {'a': {m: {'min_ade': 1.0, 'min_fde': 2.0}
                        for m in ('oracle', 'greedy', 'nms', 'merge', 'direct')}}
           for seed in ablations}
    printed = io.StringIO()
    summary = write_seed_spread(str(tmp_path), wta, {seed: {} for seed in ablations},
                                printed, ablations)
    assert summary['em'] is None
    assert summary['ablation']['all']['greedy+EM']['brier_min_fde'] == pytest.approx(
        {'mean': 1.0, 'min': 0.8, 'max': 1.2})
    assert summary['ablation']['no head']['greedy']['ece']['max'] == pytest.approx(0.06)
    assert '1.000 [0.800, 1.200]' in printed.getvalue()
    # A seed without an ablation: no spread, rather than one over fewer seeds.
    assert write_seed_spread(str(tmp_path), wta, {seed: {} for seed in ablations},
                             io.StringIO(), {**ablations, 2: {}})['ablation'] is None
    # From the files the runs saved (seed 0 in the root, the others in seed_<n>).
    from wta_pruner.cli.forecasting import seed_spread_command
    from wta_pruner.workbench.experiments import seed_folder
    for seed in ablations:
        folder = seed_folder(str(tmp_path / 'runs'), seed)
        os.makedirs(folder, exist_ok=True)
        for name, contents in (('wta_failure.json', wta[seed]),
                               ('ablation.json', ablations[seed])):
            with open(os.path.join(folder, name), 'w', encoding='utf-8') as stream:
                json.dump(contents, stream)
    saved = seed_spread_command(argparse.Namespace(out=str(tmp_path / 'runs'),
                                                   seeds=[0, 1, 2]), io.StringIO())
    assert saved['ablation'] == summary['ablation'] and saved['em'] is None
    # One seed's scene average, as ablation.json holds it.
    from wta_pruner.workbench.experiments import format_ablation
    from wta_pruner.workbench.scoring import average_ablation
    scenes = average_ablation({'a': average(0.0), 'b': average(0.2)})
    assert scenes['all']['greedy+EM']['brier_min_fde'] == pytest.approx(1.0)
    assert scenes['no head']['greedy']['ece'] == pytest.approx(0.055)
    assert '0.055' in format_ablation(scenes, 5)


# --- bad ground truth and time steps: skipped, counted, named ------------------------------

def _rewrite_log(source: str, target: str, tracks=None, forecasts=None) -> str:
    """Copy a log, passing each decoded track and forecast message through a function."""
    from wta_pruner.tooling.log_data import FORECAST_TYPE, TRACK_TYPE
    from wta_pruner.tooling.mcap_log import LogReader, LogWriter
    with LogWriter(target) as writer:
        for index, (message, msg) in enumerate(LogReader(source).decoded()):
            change = {TRACK_TYPE: tracks, FORECAST_TYPE: forecasts}.get(message.type_name)
            if change is not None:
                change(msg, index)
            writer.write(message.topic, msg, message.log_time_ns, message.publish_time_ns)
    return target


def _run_command(arguments):
    import contextlib
    import io
    from wta_pruner.cli.main import main
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(arguments)
    return code, out.getvalue(), err.getvalue()


def test_non_finite_ground_truth_is_skipped_and_counted(simulated):
    from wta_pruner.workbench.log_commands import evaluate_logs, format_evaluation

    def quarter_nan(msg, index):  # a NaN coordinate for a quarter of the tracks
        values = np.array(msg.positions, dtype=np.float32).reshape(-1, 2)
        broken = [int(agent_id.rsplit('_', 1)[-1]) % 4 == 0 for agent_id in msg.agent_ids]
        values[broken, index % 2] = np.nan
        msg.positions = values.ravel().tolist()
    log = _rewrite_log(simulated['log'], str(simulated['root'] / 'nan_tracks.mcap'),
                       tracks=quarter_nan)
    clean = evaluate_logs([simulated['log']], num_resamples=20)['counts']
    result = evaluate_logs([log], num_resamples=20)
    counts = result['counts']
    assert counts['skipped_invalid_truth'] > 0
    # Every agent read is scored or counted once; the table and the footer agree.
    assert (counts['agents'] + counts['skipped_invalid_truth'] + counts['skipped_no_truth']
            == counts['forecasts'] == clean['forecasts'])
    assert {row['agents'] for row in result['rows']} == {counts['agents']}
    text = format_evaluation(result)
    assert f'{counts["agents"]} agent forecasts scored' in text
    assert f'{counts["skipped_invalid_truth"]} with non-finite ground truth skipped' in text

    def all_inf(msg, index):
        msg.positions = [float('inf')] * len(msg.positions)
    log = _rewrite_log(simulated['log'], str(simulated['root'] / 'inf_tracks.mcap'),
                       tracks=all_inf)
    with pytest.raises(ValueError, match='no agent forecasts with a ground-truth future .* '
                       'with non-finite ground truth skipped'):
        evaluate_logs([log], num_resamples=20)
    for command, options in (('evaluate', []), ('wta-report', []),
                             ('fit-em', ['--out', str(simulated['root'] / 'no_head')])):
        code, _, err = _run_command([command, log] + options)
        assert code == 2 and len(err.strip().splitlines()) == 1, (command, err)
        assert 'non-finite ground truth' in err and 'must be finite' not in err, (command, err)


@pytest.mark.parametrize('step_s', [-0.2, 0.0])
def test_forecasts_whose_time_step_is_not_positive_are_refused_by_name(simulated, step_s):
    from wta_pruner.workbench.log_commands import evaluate_logs
    from wta_pruner.ros.conversions import duration_from_ns

    def every_other(msg, index):
        for number, agent in enumerate(msg.agents):
            if number % 2 == 0:
                agent.time_step = duration_from_ns(int(step_s * 1e9))
    log = _rewrite_log(simulated['log'], str(simulated['root'] / f'step_{step_s}.mcap'),
                       forecasts=every_other)
    counts = evaluate_logs([log], num_resamples=20)['counts']
    clean = evaluate_logs([simulated['log']], num_resamples=20)['counts']
    assert counts['skipped_reasons'] == {'invalid_time_step': counts['skipped_invalid']}
    assert counts['skipped_invalid'] + counts['forecasts'] == clean['forecasts']

    def every_one(msg, index):
        for agent in msg.agents:
            agent.time_step = duration_from_ns(int(step_s * 1e9))
    log = _rewrite_log(simulated['log'], str(simulated['root'] / f'all_step_{step_s}.mcap'),
                       forecasts=every_one)
    for command, options in (('evaluate', []), ('wta-report', []),
                             ('fit-em', ['--out', str(simulated['root'] / 'no_head')])):
        code, _, err = _run_command([command, log] + options)
        assert code == 2 and len(err.strip().splitlines()) == 1, (command, err)
        assert 'that the node would reject (invalid_time_step ' in err, (command, err)
        assert 'step_s' not in err, (command, err)


def test_a_log_without_forecasts_is_a_one_line_error_in_every_scoring_command(simulated):
    from wta_pruner.tooling.log_data import FORECAST_TYPE, TRACK_TYPE
    from wta_pruner.tooling.mcap_log import LogWriter
    empty = str(simulated['root'] / 'no_forecasts.mcap')
    with LogWriter(empty) as writer:
        writer.channel('/tracks', TRACK_TYPE)
        writer.channel('/forecasts', FORECAST_TYPE)
    for command, options in (('evaluate', []), ('wta-report', []),
                             ('fit-em', ['--out', str(simulated['root'] / 'no_head')])):
        code, out, err = _run_command([command, empty] + options)
        assert code == 2, (command, out, err)
        assert err.strip().splitlines() == [line for line in err.strip().splitlines()
                                            if line.startswith(f'wta_pruner {command}: error: ')]
        assert len(err.strip().splitlines()) == 1 and 'nan' not in out, (command, out, err)
        assert '0 forecast messages' in err, (command, err)

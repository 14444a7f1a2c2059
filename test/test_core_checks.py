"""Validation reasons, metrics on constructed cases, ground truth from tracks, simulation."""

import numpy as np
import pytest

from wta_pruner.pruner import validation
from wta_pruner.pruner.methods import select
from wta_pruner.tooling.simulation import simulate, SimulationConfig
from wta_pruner.tooling.tracks import TrackHistory
from wta_pruner.workbench.evaluation import displacement_errors, evaluate


def arrays(num_modes=2, num_steps=3, covariances=True):
    positions = np.arange(num_modes * num_steps * 2, dtype=np.float32)
    covs = np.tile(np.array([1.0, 1.0, 0.0], np.float32), num_modes * num_steps)
    return positions, covs if covariances else np.zeros(0, np.float32), np.ones(
        num_modes, np.float32)


@pytest.mark.parametrize('change, reason', [
    ({'num_modes': 0}, validation.ZERO_MODES),
    ({'num_steps': 0}, validation.ZERO_STEPS),
    ({'positions': np.zeros(5, np.float32)}, validation.POSITIONS_LENGTH),
    ({'covariances': np.ones(4, np.float32)}, validation.COVARIANCES_LENGTH),
    ({'probabilities': np.ones(3, np.float32)}, validation.PROBABILITIES_LENGTH),
    ({'positions': np.r_[np.nan, np.zeros(11)].astype(np.float32)},
     validation.NON_FINITE_POSITIONS),
    ({'positions': np.r_[np.inf, np.zeros(11)].astype(np.float32)},
     validation.NON_FINITE_POSITIONS),
    ({'covariances': np.tile(np.float32([1, 0, 0]), 6)}, validation.INVALID_COVARIANCES),
    ({'covariances': np.tile(np.float32([1, 1, 1]), 6)}, validation.INVALID_COVARIANCES),
    ({'probabilities': np.float32([0.5, -0.1])}, validation.INVALID_PROBABILITIES),
    ({'probabilities': np.float32([0.5, np.nan])}, validation.INVALID_PROBABILITIES),
])
def test_each_bad_forecast_has_its_reason(change, reason):
    positions, covariances, probabilities = arrays()
    fields = {'num_modes': 2, 'num_steps': 3, 'positions': positions,
              'covariances': covariances, 'probabilities': probabilities}
    fields.update(change)
    assert validation.check_forecast(**fields) == reason
    assert reason in validation.REASON_TEXT


def test_existence_probabilities_outside_zero_to_one_are_invalid():
    values = np.float32([0.0, 1.0, 0.5, -0.0, -7.0, 3e38, -1e-7, 1.0000001, np.nan, np.inf,
                         -np.inf])
    assert validation.valid_existence_probabilities(values).tolist() == [
        True, True, True, True, False, False, False, False, False, False, False]
    assert validation.valid_existence_probabilities(0.25) and not (
        validation.valid_existence_probabilities(-7.0))
    reason = validation.INVALID_EXISTENCE_PROBABILITY
    assert reason in validation.REJECTION_REASONS and reason in validation.REASON_TEXT


def test_valid_forecasts_pass_with_or_without_covariances_and_with_zero_weights():
    for with_covariances in (True, False):
        positions, covariances, _ = arrays(covariances=with_covariances)
        assert validation.check_forecast(2, 3, positions, covariances,
                                         np.zeros(2, np.float32)) is None


def test_metrics_on_a_constructed_case():
    # Ground truth along x at 1 m per step; mode 0 is 1 m off in y, mode 1 exact
    # but for its last step, 3 m off.
    truth = np.stack([np.arange(1, 5), np.zeros(4)], axis=-1)[None].astype(float)
    modes = np.repeat(truth[:, None], 2, axis=1).copy()
    modes[0, 0, :, 1] = 1.0
    modes[0, 1, -1, 1] = 3.0
    valid = np.ones((1, 4), dtype=bool)
    probabilities = np.array([[0.75, 0.25]])
    metrics = evaluate(modes, probabilities, truth, valid)
    assert metrics.min_ade[0] == pytest.approx(0.75)  # mode 1: (0 + 0 + 0 + 3) / 4
    assert metrics.min_fde[0] == pytest.approx(1.0)  # mode 0
    assert metrics.brier_min_fde[0] == pytest.approx(1.0 + 0.25 ** 2)
    assert not metrics.miss[0]
    # Without the last step, mode 1 is exact and ends the horizon at step 3.
    valid[0, 3] = False
    metrics = evaluate(modes, probabilities, truth, valid)
    assert metrics.min_fde[0] == pytest.approx(0.0)
    assert metrics.brier_min_fde[0] == pytest.approx(0.75 ** 2)


def test_agents_without_valid_steps_are_left_out_of_the_means():
    truth = np.zeros((2, 3, 2))
    modes = np.ones((2, 1, 3, 2)) * 3.0
    valid = np.array([[True, True, True], [False, False, False]])
    ade, fde = displacement_errors(modes, truth, valid)
    assert np.isnan(fde[1, 0]) and np.isfinite(fde[0, 0])
    means = evaluate(modes, np.ones((2, 1)), truth, valid).means()
    assert means['min_fde'] == pytest.approx(np.hypot(3, 3))
    assert means['miss_rate'] == 1.0


def test_track_history_futures_match_steps_and_mark_gaps():
    history = TrackHistory()
    for step in range(10):
        ids = ['a', 'b'] if step != 4 else ['a']
        history.add_frame(step * 100, ids, np.array([[step, 0.0], [0.0, step]])[:len(ids)])
    truth, valid = history.futures(['b', 'a', 'ghost'], 200, 100, 4)
    assert valid.tolist() == [[True, False, True, True], [True] * 4, [False] * 4]
    np.testing.assert_allclose(truth[0, [0, 2, 3], 1], [3, 5, 6])
    np.testing.assert_allclose(truth[1, :, 0], [3, 4, 5, 6])


def test_simulation_is_deterministic_and_over_segmented():
    config = SimulationConfig(seed=4, duration_s=12.0)
    first, second = simulate(config), simulate(config)
    assert len(first.forecasts) == len(second.forecasts) > 5
    for a, b in zip(first.forecasts, second.forecasts):
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.probabilities, b.probabilities)
    other = simulate(SimulationConfig(seed=5, duration_s=12.0))
    assert not np.array_equal(first.forecasts[0].positions, other.forecasts[0].positions)
    frame = first.forecasts[0]
    assert frame.positions.shape[1:] == (64, config.num_steps, 2)
    assert frame.covariances.shape[1:] == (64, config.num_steps, 3)
    np.testing.assert_allclose(frame.probabilities.sum(axis=1), 1.0, rtol=1e-5)
    # WTA-like: weights are small and flat, no mode carries much of the mass.
    all_weights = np.concatenate([f.probabilities for f in first.forecasts])
    assert all_weights.max() < 0.2


def test_simulated_ground_truth_follows_from_tracks_and_merge_beats_greedy():
    sim = simulate(SimulationConfig(seed=0))
    history = TrackHistory()
    for frame in sim.tracks:
        history.add_frame(frame.stamp_ns, frame.agent_ids, frame.positions)
    fde = {'greedy': [], 'merge': []}
    for frame in sim.forecasts:
        truth, valid = history.futures(frame.agent_ids, frame.stamp_ns, frame.step_ns,
                                       frame.positions.shape[2])
        assert valid.all()
        for method in fde:
            kept = select(frame.positions, frame.probabilities, method=method, num_modes=6)
            fde[method].append(evaluate(kept.positions, kept.probabilities, truth,
                                        valid).min_fde)
    # The failure the project exists for: top-M by weight misses likely futures.
    assert np.mean(np.concatenate(fde['merge'])) < 0.8 * np.mean(np.concatenate(fde['greedy']))


def test_batched_value_checks_agree_with_the_per_agent_check():
    rng = np.random.default_rng(7)
    positions = rng.normal(size=(6, 4, 3, 2)).astype(np.float32)
    covariances = np.tile(np.float32([1.0, 0.5, 0.2]), (6, 4, 3, 1))
    probabilities = rng.uniform(size=(6, 4)).astype(np.float32)
    positions[1, 2, 0, 1] = np.nan
    covariances[2, 0, 1, 0] = 0.0
    covariances[3, 3, 2, 2] = -1.0
    probabilities[4, 1] = np.inf
    batched = validation.valid_value_rows(positions, covariances, probabilities)
    single = [validation.check_forecast(4, 3, positions[i].ravel(), covariances[i].ravel(),
                                        probabilities[i]) is None for i in range(6)]
    assert batched.tolist() == single == [True, False, False, False, False, True]

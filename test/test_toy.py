"""
The paper's 2D toy example (its Figure 3): what each fit does, for fixed seeds.

Tolerances are stated next to each criterion, with the range measured over seeds 0-19 in
brackets; the module docstring of :mod:`wta_pruner.workbench.toy` explains the setup.
"""

import numpy as np
import pytest

from wta_pruner.workbench import toy

SEEDS = [0, 1]

# (b) GMM collapse: its K means, used as K hypotheses, leave the data at least this many
# times farther (mean squared distance to the nearest mean) than K-means' K centres.
COLLAPSE_DISTORTION_RATIO = 1.5  # [1.72, 2.61]
# (d) vs (c): WTA and K-means centres matched one to one (greedy on distance).
MATCH_SPREAD_FRACTION = 0.15  # mean matched distance / RMS spread of the data [0, 0.134]
MATCH_WEIGHT_TOLERANCE = 0.05  # largest matched weight difference [0, 0.036]
OBJECTIVE_TOLERANCE = 0.05  # relative difference of the K-means objective [0, 0.034]
LLOYD_MOVE_TOLERANCE = 0.1  # mean move of a Lloyd run started from WTA [0, 0.040]
FREQUENCY_TOLERANCE = 0.01  # WTA weight vs winner frequency [0, 0.0024]
# A true mean counts as covered when one of the chosen modes lies within this radius.
COVER_RADIUS = 1.5
# (e) one EM step.
EM_MASS_TOLERANCE = 0.01  # change of any behaviour's total weight [0.0012, 0.0061]
EM_MIN_CENTRAL_GAIN = 0.05  # relative gain of A's central mode [0.084, 0.191]
# (f) merging into three.
MERGE_MEAN_TOLERANCE = 0.3  # distance merged mean - true mean [0.009, 0.172]
MERGE_WEIGHT_TOLERANCE = 0.04  # against the true weights, sampling included [0.002, 0.027]
MERGE_FREQUENCY_TOLERANCE = 0.02  # against the sample's label frequencies [0.003, 0.015]


@pytest.fixture(scope='module', params=SEEDS)
def result(request):
    """Run the toy example once per seed for the whole module."""
    return toy.run_toy(request.param)


def owners(means):
    """Index of the nearest true mean (K,) for each mode."""
    return np.argmin(toy.squared_distances(means, toy.MEANS), axis=1)


def covered(means, weights, count=3, radius=COVER_RADIUS):
    """Return (3,) bool: has each true mean one of the ``count`` heaviest modes nearby."""
    top = np.argsort(-weights, kind='stable')[:count]
    distances = np.sqrt(toy.squared_distances(toy.MEANS, means[top]))
    return distances.min(axis=1) < radius


def greedy_match(first, second):
    """Pair the rows of two (K, 2) sets greedily by distance; return (i, j, distance)."""
    distances = np.sqrt(toy.squared_distances(first, second))
    pairs = []
    for _ in range(len(first)):
        i, j = np.unravel_index(np.argmin(distances), distances.shape)
        pairs.append((i, j, distances[i, j]))
        distances[i, :] = np.inf
        distances[:, j] = np.inf
    return pairs


def central_mode(means):
    """Index of the mode nearest the heaviest true mean (behaviour A)."""
    return int(np.argmin(np.linalg.norm(means - toy.MEANS[0], axis=1)))


def test_data_follow_the_stated_mixture_and_are_deterministic():
    first, labels = toy.sample_mixture(toy.NUM_SAMPLES, np.random.default_rng(3))
    again, labels_again = toy.sample_mixture(toy.NUM_SAMPLES, np.random.default_rng(3))
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(labels, labels_again)
    frequencies = np.bincount(labels, minlength=3) / len(labels)
    np.testing.assert_allclose(frequencies, toy.WEIGHTS, atol=0.04)
    for j in range(3):
        members = first[labels == j]
        np.testing.assert_allclose(members.mean(axis=0), toy.MEANS[j], atol=0.25)
        np.testing.assert_allclose(np.cov(members.T), toy.COVARIANCES[j], atol=0.35)


def test_run_is_deterministic_for_a_seed(result):
    again = toy.run_toy(result.seed)
    for name in ('gmm', 'kmeans', 'wta', 'wta_em', 'merged'):
        np.testing.assert_array_equal(getattr(again, name).means,
                                      getattr(result, name).means)
        np.testing.assert_array_equal(getattr(again, name).weights,
                                      getattr(result, name).weights)


def test_every_fit_has_k_modes_and_normalised_weights(result):
    for fit in (result.gmm, result.kmeans, result.wta, result.wta_em):
        assert fit.means.shape == (toy.NUM_MODES, 2)
        assert fit.weights.shape == (toy.NUM_MODES,)
        assert np.all(fit.weights >= 0.0)
        assert fit.weights.sum() == pytest.approx(1.0, abs=1e-9)
    assert result.gmm.sigmas.shape == (toy.NUM_MODES,)
    assert np.all(result.gmm.sigmas > 0.0)
    assert result.merged.means.shape == (toy.NUM_MERGED, 2)
    assert result.merged.weights.sum() == pytest.approx(1.0, abs=1e-9)


def test_gradient_descent_gmm_collapses(result):
    """Its K means crowd or go unused, so as K hypotheses they cover the data badly."""
    ratio = (toy.distortion(result.samples, result.gmm.means)
             / toy.distortion(result.samples, result.kmeans.means))
    assert ratio >= COLLAPSE_DISTORTION_RATIO


def test_wta_centres_match_kmeans(result):
    samples = result.samples
    spread = np.sqrt(((samples - samples.mean(axis=0)) ** 2).sum(axis=1).mean())
    pairs = greedy_match(result.wta.means, result.kmeans.means)
    mean_distance = np.mean([distance for _, _, distance in pairs])
    assert mean_distance <= MATCH_SPREAD_FRACTION * spread
    weight_gap = max(abs(result.wta.weights[i] - result.kmeans.weights[j])
                     for i, j, _ in pairs)
    assert weight_gap <= MATCH_WEIGHT_TOLERANCE
    objective = toy.distortion(samples, result.wta.means)
    assert objective == pytest.approx(toy.distortion(samples, result.kmeans.means),
                                      rel=OBJECTIVE_TOLERANCE)


def test_wta_is_a_kmeans_fixed_point_with_winner_frequencies(result):
    samples = result.samples
    polished = toy.fit_kmeans(samples, result.wta.means)
    moves = np.linalg.norm(polished.means - result.wta.means, axis=1)
    assert moves.mean() <= LLOYD_MOVE_TOLERANCE
    winners = np.argmin(toy.squared_distances(samples, result.wta.means), axis=1)
    frequencies = np.bincount(winners, minlength=toy.NUM_MODES) / len(samples)
    np.testing.assert_allclose(result.wta.weights, frequencies, atol=FREQUENCY_TOLERANCE)


def test_wta_top3_miss_the_heaviest_behaviour(result):
    """A is over-segmented: each of its modes weighs less than B's halves and C's mode."""
    cover = covered(result.wta.means, result.wta.weights)
    assert not cover.all()
    assert not cover[0]
    assert np.bincount(owners(result.wta.means), minlength=3)[0] >= 4


def test_one_em_step_moves_mass_to_the_central_mode_within_each_behaviour(result):
    """
    Shared responsibilities move mass from A's ring to its centre, not across behaviours.

    The EM top three are not asserted to cover all three behaviours: the lift is too small
    for that in most seeds (see the module docstring); they never cover fewer than WTA's.
    """
    before, after = result.wta.weights, result.wta_em.weights
    assert after.sum() == pytest.approx(1.0, abs=1e-9)
    own = owners(result.wta.means)
    for j in range(3):
        assert abs(after[own == j].sum() - before[own == j].sum()) <= EM_MASS_TOLERANCE
    centre = central_mode(result.wta.means)
    assert after[centre] >= (1.0 + EM_MIN_CENTRAL_GAIN) * before[centre]
    ring = (own == 0) & (np.arange(toy.NUM_MODES) != centre)
    assert after[ring].sum() < before[ring].sum()
    assert np.argmax(np.where(own == 0, after, -1.0)) == centre
    assert (covered(result.wta.means, after).sum()
            >= covered(result.wta.means, before).sum())


def test_merging_recovers_the_true_components(result):
    merged = result.merged
    nearest = np.argmin(toy.squared_distances(toy.MEANS, merged.means), axis=1)
    assert sorted(nearest) == [0, 1, 2]
    errors = np.linalg.norm(merged.means[nearest] - toy.MEANS, axis=1)
    assert np.all(errors <= MERGE_MEAN_TOLERANCE)
    np.testing.assert_allclose(merged.weights[nearest], toy.WEIGHTS,
                               atol=MERGE_WEIGHT_TOLERANCE)
    frequencies = np.bincount(result.labels, minlength=3) / len(result.labels)
    np.testing.assert_allclose(merged.weights[nearest], frequencies,
                               atol=MERGE_FREQUENCY_TOLERANCE)
    assert covered(merged.means, merged.weights).all()


def test_em_weights_are_computed_in_log_space():
    samples = np.array([[0.0, 0.0], [0.1, 0.0], [100.0, 0.0]])
    means = np.array([[0.0, 0.0], [1.0, 0.0], [99.0, 0.0]])
    weights = np.array([0.5, 0.3, 0.2])
    # A tiny sigma underflows every Gaussian density; in log space the responsibilities
    # become the hard winner assignment instead of NaN.
    hard = toy.em_weights(samples, means, weights, sigma=1e-3)
    np.testing.assert_allclose(hard, [2.0 / 3.0, 0.0, 1.0 / 3.0], atol=1e-12)
    # A huge sigma makes every density equal: the weights are the prior again.
    flat = toy.em_weights(samples, means, weights, sigma=1e6)
    np.testing.assert_allclose(flat, weights, atol=1e-6)


def test_merge_modes_averages_members_by_weight():
    means = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [10.0, 2.0], [0.0, 20.0]])
    weights = np.array([0.35, 0.1, 0.2, 0.15, 0.2])
    merged = toy.merge_modes(means, weights, num_merged=3, radius=3.0)
    np.testing.assert_allclose(merged.weights, [0.45, 0.35, 0.2])
    np.testing.assert_allclose(merged.means,
                               [[0.1 / 0.45, 0.0], [10.0, 0.3 / 0.35], [0.0, 20.0]])


def test_plot_toy_writes_a_png(result, tmp_path):
    path = tmp_path / 'toy.png'
    toy.plot_toy(result, path)
    data = path.read_bytes()
    assert data.startswith(b'\x89PNG\r\n\x1a\n')
    assert len(data) > 10000

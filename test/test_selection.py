"""Selection core: exact answers on constructed cases and properties over random ones."""

import numpy as np
import pytest

from wta_pruner.pruner.methods import select
from wta_pruner.pruner.selection import (covariance_matrices, greedy_indices, merge_modes,
                                         nms_indices)
from wta_pruner.pruner.weights import normalize_probabilities
from wta_pruner.tooling.bench.reference import reference_select
from wta_pruner.tooling.bench.settings import MERGE_ITERATIONS, NMS_DISTANCE_M, NUM_KEPT


def straight_modes(finals, num_steps=4):
    """(1, K, T, 2) straight lines from the origin to each final point."""
    finals = np.asarray(finals, dtype=np.float64)
    fractions = np.arange(1, num_steps + 1) / num_steps
    return (fractions[None, :, None] * finals[:, None, :])[None]


def reference_nms(finals, probabilities, num_modes, threshold):
    """Per-agent NMS written plainly, as MTR's batch_nms behaves for one agent."""
    order = sorted(range(len(probabilities)), key=lambda k: (-probabilities[k], k))
    picked, suppressed = [], set()
    for _ in range(num_modes):
        free = [k for k in order if k not in picked and k not in suppressed]
        choice = free[0] if free else [k for k in order if k not in picked][0]
        picked.append(choice)
        for k in order:
            if np.hypot(*(np.asarray(finals[k]) - finals[choice])) < threshold:
                suppressed.add(k)
    return picked


def random_batch(rng, num_agents=7, num_input=64, num_steps=6, spread=6.0):
    positions = np.cumsum(rng.normal(0, spread / num_steps, (num_agents, num_input,
                                                             num_steps, 2)), axis=2)
    probabilities = rng.dirichlet(np.ones(num_input), num_agents)
    sigmas = rng.uniform(0.2, 2.0, (num_agents, num_input, num_steps, 2))
    rho = rng.uniform(-0.8, 0.8, (num_agents, num_input, num_steps, 1))
    return positions, probabilities, np.concatenate([sigmas, rho], axis=-1)


def test_greedy_keeps_top_weights_in_order_ties_to_lower_index():
    probabilities = np.array([[0.1, 0.4, 0.2, 0.4, 0.05]])
    assert greedy_indices(probabilities, 3).tolist() == [[1, 3, 2]]


def test_nms_suppresses_strictly_closer_and_keeps_the_threshold_distance():
    # Final points on a line: 0 m, 1 m (close to 0), exactly 2 m, 10 m.
    positions = straight_modes([[10, 0], [11, 0], [12, 0], [20, 0]])
    probabilities = np.array([[0.4, 0.3, 0.2, 0.1]])
    assert nms_indices(positions, probabilities, 3, 2.0).tolist() == [[0, 2, 3]]


def test_nms_fills_from_suppressed_modes_in_score_order():
    # Three modes near each other and one far: after the two picks nothing is left
    # unsuppressed, so the third pick is the best suppressed mode.
    positions = straight_modes([[10, 0], [10.5, 0], [10, 0.5], [30, 0]])
    probabilities = np.array([[0.4, 0.1, 0.3, 0.2]])
    assert nms_indices(positions, probabilities, 3, 2.5).tolist() == [[0, 3, 2]]


def test_merge_recovers_two_behaviours_with_their_mass():
    # Two groups of final points: around (10, 0) and around (0, 10).
    finals = [[10, 0], [10.4, 0], [9.8, 0.2], [0, 10], [0.2, 10.2]]
    probabilities = np.array([[0.1, 0.1, 0.2, 0.3, 0.3]])
    result = select(straight_modes(finals), probabilities, method='merge', num_modes=2,
                    nms_distance=2.0)
    np.testing.assert_allclose(result.probabilities, [[0.6, 0.4]])
    expected_first = (0.3 * np.array([0, 10]) + 0.3 * np.array([0.2, 10.2])) / 0.6
    np.testing.assert_allclose(result.positions[0, 0, -1], expected_first, atol=1e-6)
    expected_second = (0.1 * np.array([10, 0]) + 0.1 * np.array([10.4, 0])
                       + 0.2 * np.array([9.8, 0.2])) / 0.4
    np.testing.assert_allclose(result.positions[0, 1, -1], expected_second, atol=1e-6)
    assert result.assignment.tolist() == [[1, 1, 1, 0, 0]]


def test_merge_covariance_is_moment_matched():
    # Two equally weighted modes 2 m apart in x with unit isotropic covariance:
    # the merged x variance is 1 + 1 (spread), y stays 1, correlation 0.
    positions = np.zeros((1, 3, 1, 2))
    positions[0, 0, 0] = [-1, 0]
    positions[0, 1, 0] = [1, 0]
    positions[0, 2, 0] = [50, 0]
    covariances = np.zeros((1, 3, 1, 3))
    covariances[..., 0] = 1.0
    covariances[..., 1] = 1.0
    probabilities = np.array([[0.4, 0.4, 0.2]])
    result = select(positions, probabilities, covariances, method='merge', num_modes=2,
                    nms_distance=5.0)
    merged = result.covariances[0, 0, 0]
    np.testing.assert_allclose(merged, [np.sqrt(2.0), 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(result.covariances[0, 1, 0], [1.0, 1.0, 0.0])


def test_merge_refills_an_empty_cluster():
    # Every mode has the same final point: one centre takes all on assignment and
    # the others must be refilled from it, so M clusters with mass come out.
    positions = np.ones((1, 5, 3, 2))
    probabilities = np.array([[0.2, 0.2, 0.2, 0.2, 0.2]])
    result = select(positions, probabilities, method='merge', num_modes=3)
    assert result.positions.shape == (1, 3, 3, 2)
    assert np.all(result.probabilities > 0)
    assert sorted(np.bincount(result.assignment[0], minlength=3).tolist()) == [1, 1, 3]


def test_zero_probabilities_are_uniform():
    np.testing.assert_allclose(normalize_probabilities(np.zeros((2, 4))), 0.25)
    result = select(straight_modes([[1, 0], [5, 0], [9, 0]]), np.zeros((1, 3)),
                    method='greedy', num_modes=2)
    np.testing.assert_allclose(result.probabilities, [[0.5, 0.5]])
    assert result.source_indices.tolist() == [[0, 1]]


def test_agents_with_few_modes_pass_through_sorted_and_renormalised():
    positions = straight_modes([[1, 0], [2, 0], [3, 0]])
    probabilities = np.array([[1.0, 3.0, 2.0]])
    for method in ('greedy', 'nms', 'merge'):
        result = select(positions, probabilities, method=method, num_modes=5)
        assert result.source_indices.tolist() == [[1, 2, 0]]
        np.testing.assert_allclose(result.probabilities, [[0.5, 1 / 3, 1 / 6]])
        np.testing.assert_allclose(result.positions, positions[:, [1, 2, 0]])


@pytest.mark.parametrize('method', ['greedy', 'nms', 'merge'])
def test_random_cases_give_m_sorted_modes_summing_to_one(method):
    rng = np.random.default_rng(3)
    for _ in range(5):
        positions, probabilities, covariances = random_batch(rng)
        result = select(positions, probabilities, covariances, method=method, num_modes=6)
        assert result.positions.shape == (7, 6, 6, 2)
        assert result.covariances.shape == (7, 6, 6, 3)
        np.testing.assert_allclose(result.probabilities.sum(axis=1), 1.0)
        assert np.all(np.diff(result.probabilities, axis=1) <= 1e-12)
        assert np.all(result.covariances[..., :2] >= 0)
        assert np.all(np.abs(result.covariances[..., 2]) <= 1)
        if method != 'merge':
            for row in result.source_indices:
                assert len(set(row.tolist())) == 6
            # The kept modes are exactly the input modes named by source_indices.
            np.testing.assert_array_equal(
                result.positions, np.take_along_axis(
                    positions, result.source_indices[:, :, None, None], axis=1))


def test_nms_equals_the_per_agent_reference_on_random_cases():
    rng = np.random.default_rng(11)
    for threshold in (0.5, 2.5, 6.0):
        positions, probabilities, _ = random_batch(rng, num_agents=20)
        # Coarse weights give ties, which both must break towards the lower index.
        probabilities = np.round(probabilities * 50) / 50
        got = nms_indices(positions, probabilities, 6, threshold)
        for agent in range(20):
            expected = reference_nms(positions[agent, :, -1], probabilities[agent], 6,
                                     threshold)
            assert got[agent].tolist() == expected


def test_merge_with_k_equal_m_is_the_identity():
    rng = np.random.default_rng(5)
    positions, probabilities, covariances = random_batch(rng, num_input=6)
    seeds = np.tile(np.arange(6), (7, 1))
    centres, mass, merged, assignment, _ = merge_modes(positions, probabilities,
                                                       covariances, seeds, 10)
    np.testing.assert_allclose(centres, positions)
    np.testing.assert_allclose(mass, probabilities)
    np.testing.assert_allclose(merged, covariances, atol=1e-9)
    assert assignment.tolist() == seeds.tolist()


def test_merge_keeps_total_mass_and_centres_are_weighted_means():
    rng = np.random.default_rng(8)
    positions, probabilities, _ = random_batch(rng)
    result = select(positions, probabilities, method='merge', num_modes=5)
    weights = normalize_probabilities(probabilities)
    for agent in range(positions.shape[0]):
        for cluster in range(5):
            members = result.assignment[agent] == cluster
            assert members.any()
            w = weights[agent, members]
            np.testing.assert_allclose(result.probabilities[agent, cluster], w.sum(),
                                       rtol=1e-9)
            expected = (w[:, None, None] * positions[agent, members]).sum(0) / w.sum()
            np.testing.assert_allclose(result.positions[agent, cluster], expected,
                                       atol=1e-9)


def test_merge_assignment_is_a_fixed_point_when_converged():
    rng = np.random.default_rng(9)
    positions, probabilities, _ = random_batch(rng)
    result = select(positions, probabilities, method='merge', num_modes=5,
                    merge_max_iterations=200)
    assert result.iterations < 200
    finals = positions[:, :, -1, :]
    centre_finals = result.positions[:, :, -1, :]
    distances = np.linalg.norm(finals[:, :, None] - centre_finals[:, None], axis=-1)
    np.testing.assert_array_equal(distances.argmin(axis=2), result.assignment)


def test_covariance_matrices_round_trip():
    params = np.array([[1.5, 0.5, -0.3], [0.2, 2.0, 0.9]])
    xx, yy, xy = covariance_matrices(params)
    np.testing.assert_allclose([xx[0], yy[0], xy[0]], [2.25, 0.25, -0.3 * 1.5 * 0.5])


@pytest.mark.parametrize('bad, message', [
    ({'method': 'top'}, 'unknown selection method'),
    ({'num_modes': 0}, 'num_modes'),
    ({'probabilities': -np.ones((1, 3))}, 'non-negative'),
])
def test_invalid_arguments_raise_clear_errors(bad, message):
    arguments = {'positions': straight_modes([[1, 0], [2, 0], [3, 0]]),
                 'probabilities': np.ones((1, 3)), 'method': 'nms', 'num_modes': 2}
    arguments.update(bad)
    with pytest.raises(ValueError, match=message):
        select(**arguments)


def test_selection_is_the_same_for_any_layout_and_numeric_type_of_weights():
    rng = np.random.default_rng(21)
    positions, probabilities, covariances = random_batch(rng, num_agents=6)
    counts = rng.integers(0, 5, probabilities.shape)  # small integers: exact in every type
    for method in ('greedy', 'nms', 'merge'):
        for num_modes in (3, probabilities.shape[1] + 1):  # pruned, and passed through
            expected = select(positions, counts.astype(np.float64), covariances,
                              method=method, num_modes=num_modes)
            for weights in (np.asfortranarray(counts.astype(np.float64)), counts.T.copy().T,
                            counts.astype(np.uint8), counts.astype(np.int64),
                            counts.astype(np.float16)):
                got = select(positions, weights, covariances, method=method,
                             num_modes=num_modes)
                np.testing.assert_array_equal(got.source_indices, expected.source_indices)
                np.testing.assert_allclose(got.probabilities, expected.probabilities)
    flags = counts > 2
    expected = select(positions, flags.astype(np.float64), covariances, method='nms',
                      num_modes=3)
    got = select(positions, flags, covariances, method='nms', num_modes=3)
    np.testing.assert_array_equal(got.source_indices, expected.source_indices)


def test_merged_covariances_have_one_dtype_however_early_the_merge_stops():
    rng = np.random.default_rng(22)
    positions, probabilities, covariances = random_batch(rng, num_agents=3)
    for dtype in (np.float32, np.float64):
        full, stopped = (select(positions.astype(dtype), probabilities, covariances.astype(dtype),
                                method='merge', num_modes=4, should_stop=stop)
                         for stop in (None, lambda: True))
        assert stopped.iterations == 0 and full.iterations > 0
        assert stopped.covariances.dtype == full.covariances.dtype == dtype


@pytest.mark.parametrize('method', ['greedy', 'nms', 'merge'])
def test_no_agents_give_an_empty_selection(method):
    result = select(np.zeros((0, 8, 3, 2)), np.zeros((0, 8)), np.ones((0, 8, 3, 3)),
                    method=method, num_modes=3)
    assert result.positions.shape == (0, 3, 3, 2) and result.probabilities.shape == (0, 3)
    assert result.covariances.shape == (0, 3, 3, 3)


def test_merge_of_huge_float32_sigmas_is_the_float64_merge():
    # Squares of sigma 2e20 overflow float32: the moments are taken in float64, and the
    # merged sigma (which fits float32) comes back finite and equal to the wide merge.
    rng = np.random.default_rng(23)
    positions, probabilities, covariances = random_batch(rng, num_agents=3, num_input=12)
    covariances[..., :2] = rng.uniform(1e20, 2e20, covariances[..., :2].shape)
    narrow = select(positions.astype(np.float32), probabilities,
                    covariances.astype(np.float32), method='merge', num_modes=3)
    wide = select(positions.astype(np.float32).astype(np.float64), probabilities,
                  covariances.astype(np.float32).astype(np.float64), method='merge',
                  num_modes=3)
    assert np.isfinite(narrow.covariances).all()
    np.testing.assert_array_equal(narrow.assignment, wide.assignment)
    np.testing.assert_allclose(narrow.covariances, wide.covariances, rtol=1e-5)
    assert narrow.covariances[..., :2].min() > 1e20


def test_merge_beyond_float32_range_gives_float64_covariances():
    # sigma_x 3e38 on every mode plus a spread of 3e38 m: the merged sigma_x, 3.7e38,
    # is past float32's largest (3.4e38), so every agent's covariances come in float64.
    positions = np.zeros((2, 3, 1, 2), dtype=np.float32)
    positions[0, 1, 0, 0] = 3e38
    positions[0, 2, 0, 0] = -3e38
    covariances = np.full((2, 3, 1, 3), 0.5, dtype=np.float32)
    covariances[0, :, :, 0] = 3e38
    covariances[..., 2] = 0.0
    result = select(positions, np.array([[0.5, 0.25, 0.25]] * 2), covariances,
                    method='merge', num_modes=1)
    assert result.covariances.dtype == np.float64
    np.testing.assert_allclose(result.covariances[0, 0, 0, 0],
                               np.sqrt(np.float64(3e38) ** 2 * 1.5), rtol=1e-6)
    np.testing.assert_allclose(result.covariances[1, 0, 0], [0.5, 0.5, 0.0])


@pytest.mark.parametrize('seed', range(4))
def test_merge_equals_the_per_agent_reference_on_random_cases(seed):
    # The compiled K-means against a plain per-agent numpy version of the same algorithm
    # (the bench's reference), with stacked modes (empty clusters to refill), zero
    # weights and ties in the mix; float32 and float64.
    rng = np.random.default_rng(40 + seed)
    positions, probabilities, covariances = random_batch(rng, num_agents=9, num_steps=5)
    positions[1, 10:30] = positions[1, 0]  # twenty copies of one path
    probabilities[2, ::2] = 0.0
    probabilities[3] = 1.0 / 64  # all tied
    positions[4] *= 0.01  # everything within the NMS distance
    for dtype in (np.float64, np.float32):
        result = select(positions.astype(dtype), probabilities, covariances.astype(dtype),
                        method='merge', num_modes=NUM_KEPT, nms_distance=NMS_DISTANCE_M,
                        merge_max_iterations=MERGE_ITERATIONS)
        expected = reference_select(positions.astype(dtype), probabilities,
                                    covariances.astype(dtype), 'merge')
        tolerance = 1e-9 if dtype == np.float64 else 2e-5
        np.testing.assert_allclose(result.positions, expected[0], rtol=tolerance,
                                   atol=tolerance)
        np.testing.assert_allclose(result.probabilities, expected[1], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(result.covariances, expected[2], rtol=tolerance,
                                   atol=tolerance)


def test_merge_keeps_huge_float64_sigmas_beside_float32_positions():
    # Covariances wider than the positions are read wide: sigma 1e100 is not float32.
    positions = np.zeros((1, 3, 2, 2), dtype=np.float32)
    positions[0, 2] = 50.0
    covariances = np.full((1, 3, 2, 3), 1e100)
    covariances[..., 2] = 0.0
    result = select(positions, np.array([[0.5, 0.3, 0.2]]), covariances, method='merge',
                    num_modes=2, nms_distance=5.0)
    assert result.covariances.dtype == np.float64
    np.testing.assert_allclose(result.covariances[0, :, :, :2], 1e100, rtol=1e-12)
    assert result.positions.dtype == np.float32


def test_a_merge_stopped_before_it_began_keeps_wide_covariances_too():
    positions = np.zeros((1, 3, 2, 2), dtype=np.float32)
    positions[0, 2] = 50.0
    covariances = np.full((1, 3, 2, 3), 1e100)
    covariances[..., 2] = 0.0
    for stop in (None, lambda: True):
        result = select(positions, np.array([[0.5, 0.3, 0.2]]), covariances, method='merge',
                        num_modes=2, nms_distance=5.0, should_stop=stop)
        assert result.covariances.dtype == np.float64
        np.testing.assert_allclose(result.covariances[..., :2], 1e100, rtol=1e-12)


def test_merge_of_longdouble_positions():
    rng = np.random.default_rng(24)
    positions, probabilities, covariances = random_batch(rng, num_agents=2, num_input=10)
    wide = select(positions.astype(np.longdouble), probabilities, covariances,
                  method='merge', num_modes=3)
    expected = select(positions, probabilities, covariances, method='merge', num_modes=3)
    assert wide.positions.dtype == np.longdouble
    np.testing.assert_allclose(wide.positions.astype(np.float64), expected.positions,
                               rtol=1e-12)


def _random_case(rng, trial):
    num_agents, num_input = int(rng.integers(0, 8)), int(rng.integers(1, 24))
    num_clusters, num_steps = int(rng.integers(1, 7)), int(rng.integers(1, 4))
    positions = rng.normal(size=(num_agents, num_input, num_steps, 2)) * rng.choice(
        [1.0, 10.0, 1e6])
    if trial % 3 == 0:  # stacked modes: empty clusters, refilled
        positions[:, 1::2] = positions[:, :1]
    if trial % 5 == 0:  # ties
        positions = np.round(positions)
    if trial % 11 == 0 and num_agents:
        positions[0, 0, -1, 0] = np.nan
    weights = rng.random((num_agents, num_input)) * (rng.random((num_agents, num_input))
                                                     > 0.2)
    weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
    covariances = np.abs(rng.normal(size=(num_agents, num_input, num_steps, 3)))
    covariances[..., 2] = np.tanh(covariances[..., 2])
    dtype = (np.float32, np.float64)[trial % 2]
    return (positions.astype(dtype), weights, covariances.astype(dtype),
            rng.integers(0, num_input, size=(num_agents, num_clusters)))


@pytest.mark.parametrize('kernels', ['numpy', 'compiled'])
@pytest.mark.parametrize('split', [False, True], ids=['merge', 'aggregate'])
def test_the_passes_equal_a_plain_loop_reference(kernels, split):
    # Both kernels against plain loops (test/clustering_reference.py): the same
    # assignments, final-point centres and iteration counts bit for bit (ordered sums),
    # the whole-path moments to rounding. Aggregation's K-means (split) averages
    # plainly: weights of one.
    from clustering_reference import kmeans, moments
    from wta_pruner.pruner.selection import merge_passes
    passes = merge_passes(kernels)
    rng = np.random.default_rng(21)
    for trial in range(120):
        positions, weights, covariances, seeds = _random_case(rng, trial)
        if split:
            weights = np.ones_like(weights)
        num_agents, num_input, num_steps = positions.shape[:3]
        num_clusters = seeds.shape[1]
        final_x = positions[:, :, -1, 0].astype(np.float64)
        final_y = positions[:, :, -1, 1].astype(np.float64)
        rows = np.arange(num_agents)[:, None]
        centres = np.stack([final_x[rows, seeds], final_y[rows, seeds]], -1).reshape(
            num_agents, num_clusters, 2)
        assignment = np.zeros((num_agents, num_input), dtype=np.int64)
        active = np.ones(num_agents, dtype=bool)
        iterations = 0
        while iterations < 6:
            changed = passes.kmeans_step(final_x, final_y, weights, centres, assignment,
                                         active, iterations == 0, split)
            if iterations > 0 and changed == 0:
                break
            iterations += 1
        expected_iterations = 0
        for agent in range(num_agents):
            ref_centres, ref_assignment, ref_iterations = kmeans(
                final_x[agent].tolist(), final_y[agent].tolist(), weights[agent].tolist(),
                centres_of_seeds(final_x[agent], final_y[agent], seeds[agent]), 6, split)
            expected_iterations = max(expected_iterations, ref_iterations)
            assert assignment[agent].tolist() == ref_assignment, trial
            assert np.array_equal(centres[agent], np.array(ref_centres), equal_nan=True), trial
        assert iterations == max(expected_iterations, 1), trial
        if num_input < num_clusters or np.isnan(positions).any() or not num_agents:
            continue
        out = [np.empty((num_agents, num_clusters, num_steps, 2)),
               np.empty((num_agents, num_clusters)),
               np.empty((num_agents, num_clusters, num_steps, 3))]
        masses_of = rng.random(weights.shape)
        passes.merged_moments(positions, covariances, weights, assignment, *out, masses_of)
        for agent in range(num_agents):
            expected = moments(positions[agent].astype(np.float64).tolist(),
                               covariances[agent].astype(np.float64).tolist(),
                               weights[agent].tolist(), assignment[agent].tolist(),
                               num_clusters)
            for m, (path, cov) in enumerate(expected):
                scale = max(1.0, np.abs(path).max())
                np.testing.assert_allclose(out[0][agent, m], path, rtol=1e-12,
                                           atol=1e-12 * scale, err_msg=str(trial))
                np.testing.assert_allclose(out[2][agent, m], cov, rtol=1e-9,
                                           atol=1e-9 * scale, err_msg=str(trial))
                assert out[1][agent, m] == pytest.approx(
                    masses_of[agent][assignment[agent] == m].sum(), rel=1e-12)


def centres_of_seeds(final_x, final_y, seeds):
    return [(float(final_x[k]), float(final_y[k])) for k in seeds]


@pytest.mark.parametrize('kernels', ['numpy', 'compiled'])
def test_coverage_seeds_equal_a_plain_loop_reference(kernels):
    # Masses are integers (units of 2^-52), so a tie is exact whatever the order of the
    # sums: the kernels and the plain loop pick the same seeds, ties to the lower index,
    # and fall back to the most probable unpicked mode once everything is covered.
    from clustering_reference import coverage_seeds
    from wta_pruner.pruner.selection import merge_passes
    seeds_of = merge_passes(kernels).coverage_seeds
    rng = np.random.default_rng(5)
    for trial in range(150):
        num_agents, num_input = int(rng.integers(1, 6)), int(rng.integers(1, 30))
        num_modes = int(rng.integers(1, num_input + 1))
        finals = rng.normal(size=(2, num_agents, num_input)) * rng.choice([0.5, 3.0, 20.0])
        if trial % 3 == 0:
            finals = np.round(finals)  # stacked and tied final points
        weights = rng.random((num_agents, num_input))
        if trial % 4 == 0:
            weights = rng.integers(0, 4, (num_agents, num_input)) / 64.0  # exact ties
        weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
        threshold = (rng.uniform(0.0, 5.0, num_agents) if trial % 2
                     else float(rng.uniform(0.0, 5.0)))
        picks = seeds_of(finals[0], finals[1], weights, num_modes, threshold)
        for agent in range(num_agents):
            limit = threshold[agent] if trial % 2 else threshold
            assert picks[agent].tolist() == coverage_seeds(
                finals[0, agent].tolist(), finals[1, agent].tolist(),
                weights[agent].tolist(), num_modes, limit), trial
            assert len(set(picks[agent].tolist())) == num_modes


def test_aggregate_seeds_by_covered_mass_and_averages_plainly():
    # Three modes near (10, 0) of 0.2 each, two near (20, 0) of 0.3 and 0.1. Seeds: mode
    # 0 covers 0.6 (the first of three equal), then mode 3 covers 0.4 (tied with mode 4:
    # the lower index). Aggregation's centres are plain means (merging's would weigh
    # mode 3 three times mode 4); its weights the members' mass.
    positions = straight_modes([[10, 0], [10, 1], [10, -1], [20, 0], [22, 0]])
    probabilities = np.array([[0.2, 0.2, 0.2, 0.3, 0.1]])
    result = select(positions, probabilities, None, method='aggregate', num_modes=2,
                    nms_distance=2.5)
    assert result.source_indices.tolist() == [[0, 3]]
    assert result.assignment.tolist() == [[0, 0, 0, 1, 1]]
    np.testing.assert_allclose(result.probabilities, [[0.6, 0.4]])
    np.testing.assert_allclose(result.positions[0, :, -1], [[10, 0], [21, 0]])
    merged = select(positions, probabilities, None, method='merge', num_modes=2,
                    nms_distance=2.5)
    np.testing.assert_allclose(merged.positions[0, :, -1], [[10, 0], [20.5, 0]])


def test_aggregate_refills_an_empty_cluster_by_splitting_the_largest():
    # Four modes on one final point: every mode is nearest the first centre (ties to the
    # lower), the second is empty and takes the first half of the first's members.
    positions = straight_modes([[5, 5]] * 4)
    probabilities = np.array([[0.1, 0.2, 0.3, 0.4]])
    result = select(positions, probabilities, None, method='aggregate', num_modes=2)
    # Seeds: mode 0 covers everything, then the most probable unpicked mode, 3. After
    # sorting by mass, cluster {2, 3} (0.7) comes first.
    assert sorted(result.source_indices[0].tolist()) == [0, 3]
    assert result.assignment.tolist() == [[1, 1, 0, 0]]
    np.testing.assert_allclose(result.probabilities, [[0.7, 0.3]])


@pytest.mark.parametrize('kernels', ['numpy', 'compiled'])
def test_aggregate_equals_the_plain_loop_reference_end_to_end(kernels):
    from clustering_reference import coverage_seeds, kmeans, moments
    rng = np.random.default_rng(8)
    positions, probabilities, covariances = random_batch(rng, num_agents=5, num_input=20,
                                                         num_steps=4)
    positions[1, 5:12] = positions[1, 0]  # stacked: a split refill
    result = select(positions, probabilities, covariances, method='aggregate',
                    num_modes=4, nms_distance=2.0, merge_max_iterations=8,
                    merge_kernels=kernels)
    for agent in range(5):
        weights = probabilities[agent] / probabilities[agent].sum()
        x, y = positions[agent, :, -1, 0].tolist(), positions[agent, :, -1, 1].tolist()
        seeds = coverage_seeds(x, y, weights.tolist(), 4, 2.0)
        _, assignment, _ = kmeans(x, y, [1.0] * 20, [(x[k], y[k]) for k in seeds], 8, True)
        expected = moments(positions[agent].tolist(), covariances[agent].tolist(),
                           [1.0] * 20, assignment, 4)
        mass = np.array([weights[np.array(assignment) == m].sum() for m in range(4)])
        order = np.argsort(-mass, kind='stable')
        np.testing.assert_allclose(result.probabilities[agent], mass[order] / mass.sum(),
                                   rtol=1e-12)
        np.testing.assert_allclose(result.positions[agent],
                                   [expected[m][0] for m in order], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(result.covariances[agent],
                                   [expected[m][1] for m in order], rtol=1e-9, atol=1e-12)
        assert result.source_indices[agent].tolist() == [seeds[m] for m in order]


def test_merge_kernels_are_a_choice_not_a_switch():
    # Compiled passes give what numpy's give (the assignments exactly), and choosing
    # them in one call leaves the next call's default alone: no process-global state.
    rng = np.random.default_rng(9)
    positions, probabilities, covariances = random_batch(rng, num_agents=6, num_input=30)
    for method in ('merge', 'aggregate'):
        numpy_result = select(positions, probabilities, covariances, method=method,
                              num_modes=5)
        compiled = select(positions, probabilities, covariances, method=method,
                          num_modes=5, merge_kernels='compiled')
        np.testing.assert_array_equal(numpy_result.assignment, compiled.assignment)
        np.testing.assert_allclose(numpy_result.covariances, compiled.covariances,
                                   rtol=1e-12, atol=1e-12)
        again = select(positions, probabilities, covariances, method=method, num_modes=5)
        assert again.positions.tobytes() == numpy_result.positions.tobytes()
        assert again.covariances.tobytes() == numpy_result.covariances.tobytes()
    with pytest.raises(ValueError, match='numpy, compiled'):
        select(positions, probabilities, covariances, method='merge', num_modes=5,
               merge_kernels='fast')


def test_aggregate_at_distance_zero_seeds_the_top_m():
    # A mode covers itself at any threshold: at 0 m the seeds are the M heaviest modes,
    # as merging's greedy seeding (evaluate --merge-seeding greedy) makes them.
    rng = np.random.default_rng(12)
    positions, probabilities, covariances = random_batch(rng, num_agents=4, num_input=16)
    for kernels in ('numpy', 'compiled'):
        result = select(positions, probabilities, covariances, method='aggregate',
                        num_modes=4, nms_distance=0.0, merge_kernels=kernels,
                        should_stop=lambda: True)
        np.testing.assert_array_equal(result.source_indices,
                                      greedy_indices(probabilities, 4))


DIGEST = """
import hashlib, sys
import numpy as np
from wta_pruner.pruner.methods import select
from wta_pruner.tooling.synthetic import synthetic_forecasts
positions, probabilities, covariances, _, _ = synthetic_forecasts(
    np.random.default_rng(4), 64, num_modes=64, num_steps=80)
digest = hashlib.sha256()
for method in ('merge', 'aggregate'):
    result = select(positions, probabilities, covariances, method=method, num_modes=6)
    for array in (result.positions, result.probabilities, result.covariances):
        digest.update(np.ascontiguousarray(array).tobytes())
print(digest.hexdigest())
"""


def test_merging_gives_the_same_bytes_on_one_blas_thread_or_two():
    # No BLAS reduction anywhere: the order of every sum is the same whatever the threads.
    import os
    import subprocess
    import sys
    digests = set()
    for threads in ('1', '2'):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        run = subprocess.run([sys.executable, '-c', DIGEST], capture_output=True, text=True,
                             env=env, timeout=120)
        assert run.returncode == 0, run.stderr
        digests.add(run.stdout.strip())
    assert len(digests) == 1

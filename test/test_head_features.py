"""The EM head's message-only features and its compiled forward pass, against direct sums."""

import numpy as np
import pytest
import torch

from wta_pruner.pruner.em_head import head_features, HeadConfig, rescore
from wta_pruner.pruner.feature_layout import group_columns, group_widths, GROUPS
from wta_pruner.pruner.head_features import mode_features, sample_steps
from wta_pruner.pruner.weights import log_weights, normalize_probabilities
from wta_pruner.workbench.head_model import ProbabilityHead

RADII = (0.5, 1.0, 2.0, 4.0)


def direct_features(positions, probabilities, current, headings, radii, scale, step_s,
                    covariances=None, agent_types=None):
    """Compute the features one mode at a time, in float64, as head_features documents them."""
    num_agents, num_modes, num_steps = positions.shape[:3]
    rows = []
    for n in range(num_agents):
        total = probabilities[n].sum()
        weights = probabilities[n] / total if total > 0 else np.full(num_modes, 1 / num_modes)
        ranks = np.empty(num_modes, int)
        ranks[np.lexsort((np.arange(num_modes), -weights))] = np.arange(num_modes)
        c, s = np.cos(headings[n]), np.sin(headings[n])

        def local(offset):
            return np.array([c * offset[0] + s * offset[1], -s * offset[0] + c * offset[1]])
        logs = np.maximum(np.log(np.maximum(weights, 1e-300)), -69.0)
        finals = np.array([local(positions[n, k, -1] - current[n]) for k in range(num_modes)])
        firsts = np.array([local(positions[n, k, 0] - current[n]) for k in range(num_modes)])
        velocity = (weights[:, None] * firsts).sum(0)
        speed = np.hypot(*velocity)
        kind = agent_types[n] if agent_types is not None and 0 <= agent_types[n] < 4 else 0
        agent_rows = []
        for k in range(num_modes):
            row = []
            for step in sample_steps(num_steps):
                row += list(local(positions[n, k, step] - current[n]) / scale)
            row += [0.0, 0.0] * (6 - len(sample_steps(num_steps)))
            row += [logs[k] - logs.mean(), ranks[k] / num_modes]
            squared = ((finals - finals[k]) ** 2).sum(1)
            heavier = ranks < ranks[k]
            for radius in radii:
                kernel = np.clip(1 - squared / radius ** 2, 0, None) ** 2
                row.append((num_modes * weights * kernel).sum())
            for radius in radii:
                kernel = np.clip(1 - squared / radius ** 2, 0, None) ** 2
                row.append((num_modes * weights * kernel)[heavier].sum())
            distance = np.sqrt(squared[heavier].min()) if heavier.any() else None
            row.append(1.0 if distance is None else distance / (distance + scale))
            if covariances is None:
                row += [0.0, 0.0, 0.0]
            else:
                # sigma = sqrt(sigma_x sigma_y), as a product of roots: no overflow.
                final = np.sqrt(covariances[n, k, -1, 0]) * np.sqrt(covariances[n, k, -1, 1])
                first = np.sqrt(covariances[n, k, 0, 0]) * np.sqrt(covariances[n, k, 0, 1])
                row += [1.0, np.log(final / scale), np.log(final / first)]
            end = local(positions[n, k, -1] - positions[n, k, -2]) if num_steps > 1 \
                else firsts[k]
            end_speed = np.hypot(*end)
            row += [np.log1p(speed / step_s),
                    velocity[1] / speed if speed > 0 else 0.0,
                    velocity[0] / speed if speed > 0 else 1.0,
                    np.log1p(np.hypot(*firsts[k]) / step_s), np.log1p(end_speed / step_s),
                    end[1] / end_speed if end_speed > 0 else 0.0,
                    end[0] / end_speed if end_speed > 0 else 1.0]
            row += [1.0 if kind == t else 0.0 for t in range(4)]
            agent_rows.append(row)
        rows.append(agent_rows)
    return np.array(rows)


def random_case(rng, count=4, modes=8, steps=7, covariances=True):
    positions = np.cumsum(rng.normal(0, 1, (count, modes, steps, 2)), axis=2)
    probabilities = rng.dirichlet(np.ones(modes), count)
    current = rng.normal(size=(count, 2))
    headings = rng.uniform(-3, 3, count)
    sigmas = rng.uniform(0.1, 2.0, (count, modes, steps, 2))
    rho = rng.uniform(-0.9, 0.9, (count, modes, steps, 1))
    covs = np.concatenate([sigmas, rho], axis=-1) if covariances else None
    return positions, probabilities, current, headings, covs, rng.integers(0, 6, count)


@pytest.mark.parametrize('seed', range(6))
def test_features_match_a_direct_computation_over_random_cases(seed):
    rng = np.random.default_rng(seed)
    modes, steps = int(rng.integers(1, 20)), int(rng.integers(1, 13))
    positions, probabilities, current, headings, covs, types = random_case(
        rng, modes=modes, steps=steps, covariances=seed % 2 == 0)
    if modes > 3:
        probabilities[0, 3] = probabilities[0, 1]  # a tie: the lower index ranks first
        probabilities[1] = 0.0  # all-zero weights: uniform
        positions[2, 2] = positions[2, 0]  # two modes with the same path
    scale, step_s = float(rng.uniform(0.5, 5.0)), float(rng.uniform(0.05, 0.5))
    got = mode_features(positions, probabilities, current, headings, RADII, scale, step_s,
                        covs, types)
    expected = direct_features(positions, probabilities, current, headings, RADII, scale,
                               step_s, covs, types)
    assert got.dtype == np.float32 and got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=2e-5, atol=2e-5)


def test_set_features_on_a_constructed_case():
    # Three modes: 0 the heaviest at x=0, 1 on top of it, 2 alone 10 m away.
    positions = np.zeros((1, 3, 2, 2))
    positions[0, :, :, 0] = [[0.0, 0.0], [0.0, 0.0], [0.0, 10.0]]
    probabilities = np.array([[0.5, 0.3, 0.2]])
    features = mode_features(positions, probabilities, np.zeros((1, 2)), np.zeros(1),
                             (1.0,), 1.0, 0.1)
    columns = dict(zip(GROUPS, np.cumsum([0] + list(group_widths(1).values()))))
    density, heavier, nearest = columns['density'], columns['set'], columns['set'] + 1
    # Weights in units of a uniform mode's (1/3): 1.5, 0.9, 0.6.
    np.testing.assert_allclose(features[0, :, density], [2.4, 2.4, 0.6], rtol=1e-6)
    np.testing.assert_allclose(features[0, :, heavier], [0.0, 1.5, 0.0], rtol=1e-6)
    # The duplicate's nearest heavier mode is at 0 m; the lone mode's 10 m away.
    np.testing.assert_allclose(features[0, :, nearest], [1.0, 0.0, 10 / 11], rtol=1e-6)
    # The one-hot type column: no type is UNKNOWN.
    types = columns['agent_type']
    np.testing.assert_array_equal(features[0, :, types:types + 4], [[1, 0, 0, 0]] * 3)


def test_feature_groups_select_their_columns_and_a_head_sees_only_them():
    rng = np.random.default_rng(3)
    positions, probabilities, current, headings, covs, types = random_case(rng)
    full = HeadConfig(num_modes=8, num_steps=7)
    assert full.num_features == sum(group_widths(len(full.density_radii_m)).values())
    everything = head_features(positions, probabilities, current, headings, full, covs, types)
    some = HeadConfig(num_modes=8, num_steps=7, feature_groups=('weight', 'trajectory'))
    assert some.feature_groups == ('trajectory', 'weight')  # layout order
    assert some.num_features == 14
    np.testing.assert_array_equal(
        head_features(positions, probabilities, current, headings, some, covs, types),
        everything[:, :, group_columns(('trajectory', 'weight'), 4)])
    assert ProbabilityHead(some).mlp[0].in_features == 14
    with pytest.raises(ValueError, match='feature_groups'):
        HeadConfig(feature_groups=('trajectory', 'speed'))
    with pytest.raises(ValueError, match='feature_groups'):
        HeadConfig(feature_groups=())


def test_map_coordinates_keep_their_precision():
    rng = np.random.default_rng(5)
    positions, probabilities, current, headings, covs, types = random_case(rng)
    offset = np.array([4.0e5, 5.0e6])  # a UTM northing
    near = mode_features(positions, probabilities, current, headings, RADII, 2.0, 0.1, covs)
    far = mode_features((positions + offset).astype(np.float64), probabilities,
                        current + offset, headings, RADII, 2.0, 0.1, covs)
    np.testing.assert_allclose(far, near, atol=1e-4)


def test_compiled_rescoring_is_the_torch_module_to_float32_precision():
    rng = np.random.default_rng(11)
    positions, probabilities, current, headings, covs, types = random_case(
        rng, count=16, modes=64, steps=12)
    probabilities[0, :5] = 0.0  # zero weights stay zero: log -inf
    config = HeadConfig(num_modes=64, num_steps=12)
    head = ProbabilityHead(config)
    torch.manual_seed(2)
    for parameter in head.parameters():
        torch.nn.init.normal_(parameter, std=0.3)
    head.eval()
    got = rescore(head.to_head(), positions.astype(np.float32), probabilities, current,
                  headings, covs.astype(np.float32), types)
    features = head_features(positions.astype(np.float32), probabilities, current, headings,
                             config, covs.astype(np.float32), types)
    with torch.no_grad():
        expected = torch.softmax(head(torch.from_numpy(features), torch.from_numpy(
            log_weights(probabilities).astype(np.float32))), dim=1).double().numpy()
    assert not np.allclose(got, probabilities, atol=1e-3)  # the head does something
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=1e-12)
    assert np.all(got[0, :5] == 0.0)


def test_a_served_head_is_a_snapshot_and_to_head_follows_every_change():
    # What rescoring serves is numpy arrays copied from the module: an optimizer step, a
    # load_state_dict or a write through .data or numpy shows in the next to_head (with
    # a subset of the feature groups too), never in a head taken before.
    rng = np.random.default_rng(12)
    positions, probabilities, current, headings, covs, types = random_case(
        rng, count=4, modes=16, steps=12)
    for groups in (GROUPS, ('trajectory', 'set', 'motion')):
        config = HeadConfig(num_modes=16, num_steps=12, feature_groups=groups)
        head = ProbabilityHead(config)
        head.eval()

        def torch_weights():
            features = head_features(positions, probabilities, current, headings, config,
                                     covs, types)
            with torch.no_grad():
                logits = head(torch.from_numpy(features),
                              torch.from_numpy(log_weights(probabilities).astype(np.float32)))
            return torch.softmax(logits, dim=1).double().numpy()

        def ours(served=None):
            return rescore(served or head.to_head(), positions, probabilities, current,
                           headings, covs, types)
        snapshot = head.to_head()
        np.testing.assert_allclose(ours(), normalize_probabilities(probabilities), rtol=1e-5)
        optimizer = torch.optim.SGD(head.parameters(), lr=0.5)
        for parameter in head.parameters():
            parameter.grad = torch.full_like(parameter, -0.1)
        optimizer.step()
        stepped = ours()
        assert not np.allclose(stepped, normalize_probabilities(probabilities), atol=1e-3)
        np.testing.assert_allclose(stepped, torch_weights(), rtol=1e-4, atol=1e-7)
        other = ProbabilityHead(config)
        torch.manual_seed(3)
        for parameter in other.parameters():
            torch.nn.init.normal_(parameter, std=0.3)
        head.load_state_dict(other.state_dict())
        loaded = ours()
        assert not np.allclose(loaded, stepped, atol=1e-3)
        np.testing.assert_allclose(loaded, torch_weights(), rtol=1e-4, atol=1e-7)
        # Changes torch's version counter does not see: through .data, through numpy.
        head.mlp[0].weight.data.mul_(2.0)
        doubled = ours()
        assert not np.allclose(doubled, loaded, atol=1e-3)
        np.testing.assert_allclose(doubled, torch_weights(), rtol=1e-4, atol=1e-7)
        head.mlp[2].bias.detach().numpy()[:] += 1.0  # a constant: the weights stay
        head.mlp[2].weight.detach().numpy()[:] *= -1.0
        np.testing.assert_allclose(ours(), torch_weights(), rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(ours(snapshot), normalize_probabilities(probabilities),
                                   rtol=1e-5)
        with pytest.raises(ValueError, match='read-only'):
            snapshot.weights['mlp.2.weight'][0, 0] = 1.0
        with pytest.raises(ValueError, match='read-only'):
            snapshot.serving[0][0, 0] = 1.0


def test_extreme_float64_sigmas_give_finite_uncertainty_features():
    # sigma_x sigma_y of 1e400 or 1e-400 is beyond float64: the logarithm is taken apart.
    rng = np.random.default_rng(14)
    positions, probabilities, current, headings, covs, types = random_case(
        rng, count=2, modes=6, steps=4)
    covs[0, ..., :2] = 1e200
    covs[1, ..., :2] = 1e-200
    got = mode_features(positions, probabilities, current, headings, RADII, 2.0, 0.1, covs,
                        types)
    expected = direct_features(positions, probabilities, current, headings, RADII, 2.0, 0.1,
                               covs, types)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, expected, rtol=2e-5, atol=2e-5)


def test_huge_float32_sigmas_give_finite_uncertainty_features():
    # sigma_x sigma_y = 6e40 overflows float32; the kernel must take the product wide.
    rng = np.random.default_rng(13)
    positions, probabilities, current, headings, covs, types = random_case(
        rng, count=2, modes=8, steps=5)
    covs[..., :2] = 2e20
    covs[1, :, -1, :2] = 3e38  # near float32's largest
    got = mode_features(positions.astype(np.float32), probabilities, current, headings,
                        RADII, 2.0, 0.1, covs.astype(np.float32), types)
    expected = direct_features(positions, probabilities, current, headings, RADII, 2.0, 0.1,
                               covs.astype(np.float32).astype(np.float64), types)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, expected, rtol=2e-5, atol=2e-5)

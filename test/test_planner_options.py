"""Per-class NMS and merge distances, and the probability floor, as planners set them."""

import numpy as np
import pytest

from wta_pruner.pruner.methods import select
from wta_pruner.pruner.pipeline import AgentBatch, prune, PruningConfig
from wta_pruner.tooling.synthetic import synthetic_forecasts


def mixed_batch(types, num_modes=16, num_steps=6, seed=0):
    positions, probabilities, covariances, current, headings = synthetic_forecasts(
        np.random.default_rng(seed), len(types), num_modes=num_modes, num_steps=num_steps)
    batch = AgentBatch(
        agent_ids=[f'a{i}' for i in range(len(types))], num_modes=[num_modes] * len(types),
        num_steps=[num_steps] * len(types), step_s=np.full(len(types), 0.1),
        poses=np.column_stack([current, np.zeros((len(types), 4)), np.ones(len(types))]),
        positions=[p.ravel() for p in positions], covariances=[c.ravel() for c in covariances],
        probabilities=list(probabilities), agent_types=list(types))
    return batch, positions, probabilities, covariances


@pytest.mark.parametrize('method', ['nms', 'merge'])
def test_per_class_distances_on_a_mixed_message_equal_per_agent_calls(method):
    types = [0, 1, 2, 3, 1, 2, 7, 3]  # 7 is not a known type: unknown's distance
    distances = {0: 4.0, 1: 2.5, 2: 1.0, 3: 2.0}
    batch, positions, probabilities, covariances = mixed_batch(types)
    config = PruningConfig(selection=method, num_modes=4, nms_distance_m=3.0,
                           class_nms_distance_m=(4.0, 2.5, 1.0, 2.0))
    result = prune(batch, config)
    assert result.selection.endswith('per class)')
    for index, agent_type in enumerate(types):
        expected = select(positions[index:index + 1], probabilities[index:index + 1],
                          covariances[index:index + 1], method=method, num_modes=4,
                          nms_distance=distances.get(agent_type, 4.0))
        kept_positions, kept_probabilities, kept_covariances, _ = result.kept[index]
        np.testing.assert_allclose(kept_positions, expected.positions[0], rtol=1e-6)
        np.testing.assert_allclose(kept_probabilities, expected.probabilities[0], rtol=1e-6)
        np.testing.assert_allclose(kept_covariances, expected.covariances[0], rtol=1e-5)
    # The distances matter on this message: one distance for all gives other picks.
    uniform = prune(batch, PruningConfig(selection=method, num_modes=4, nms_distance_m=3.0))
    assert any(not np.array_equal(uniform.kept[i][0], result.kept[i][0])
               for i in range(len(types)))
    # Negative entries fall back to nms_distance_m: no per-class distances at all.
    same = prune(batch, PruningConfig(selection=method, num_modes=4, nms_distance_m=3.0,
                                      class_nms_distance_m=(-1.0, -1.0, 3.0, -1.0)))
    assert not same.selection.endswith('per class)')
    np.testing.assert_array_equal(same.kept[2][1], uniform.kept[2][1])


def floor_batch(weights):
    weights = np.asarray(weights, dtype=np.float32)
    num_modes = weights.shape[1]
    positions = np.zeros((len(weights), num_modes, 2, 2), np.float32)
    positions[:, :, :, 0] = 10.0 * np.arange(num_modes)[None, :, None]  # all far apart
    return AgentBatch(
        agent_ids=[f'a{i}' for i in range(len(weights))], num_modes=[num_modes] * len(weights),
        num_steps=[2] * len(weights), step_s=np.full(len(weights), 0.1),
        poses=np.tile([0, 0, 0, 0, 0, 0, 1.0], (len(weights), 1)),
        positions=[p.ravel() for p in positions],
        covariances=[np.zeros(0, np.float32)] * len(weights), probabilities=list(weights))


def test_the_probability_floor_drops_modes_never_the_top_one_and_renormalises():
    batch = floor_batch([[0.5, 0.3, 0.15, 0.05, 0.0],
                         [0.2, 0.2, 0.2, 0.2, 0.2],
                         [0.6, 0.1, 0.1, 0.1, 0.1]])
    result = prune(batch, PruningConfig(selection='greedy', num_modes=4,
                                        min_probability=0.1))
    # Agent 0: kept 0.5, 0.3, 0.15, 0.05 (sum 1) -> 0.05 < 0.1 goes, the rest renormalised.
    np.testing.assert_allclose(result.kept[0][1], np.array([0.5, 0.3, 0.15]) / 0.95,
                               rtol=1e-6)
    assert result.kept[0][0].shape == (3, 2, 2)
    np.testing.assert_array_equal(result.kept[0][3], [0, 1, 2])
    # Agent 1: four kept of 0.25 each, all >= 0.1: nothing goes.
    np.testing.assert_allclose(result.kept[1][1], 0.25, rtol=1e-6)
    # Agent 2: 0.6 and three 0.1 of 0.9 (0.111 each) stay.
    assert len(result.kept[2][1]) == 4
    assert result.modes_below_floor == 1
    # Everything under the floor: the most probable mode alone.
    strict = prune(batch, PruningConfig(selection='greedy', num_modes=4, min_probability=0.9))
    for index in range(3):
        np.testing.assert_allclose(strict.kept[index][1], [1.0])
    np.testing.assert_array_equal(strict.kept[0][0][0], batch.positions[0].reshape(5, 2, 2)[0])
    assert strict.modes_below_floor == 9
    off = prune(batch, PruningConfig(selection='greedy', num_modes=4))
    assert all(len(off.kept[i][1]) == 4 for i in range(3)) and off.modes_below_floor == 0


def test_the_floor_shows_in_the_output_message_num_modes(ros_context):
    from rclpy.parameter import Parameter
    from node_helpers import CapturedNode
    from wta_pruner.ros.conversions import float32_values
    from wta_pruner.tooling.simulated_log import forecast_message
    node = CapturedNode(ros_context, selection='merge', num_modes=6, min_probability=0.2)
    try:
        output = node.prune(forecast_message(4, 8, seed=3))
        for agent in output.agents:
            probabilities = float32_values(agent.probabilities)
            assert agent.num_modes == len(probabilities) <= 6
            assert len(agent.offsets) == agent.num_modes * agent.num_steps * 2
            assert probabilities.sum() == pytest.approx(1.0, abs=1e-5)
            assert probabilities[0] >= probabilities[-1]
            assert agent.num_modes == 1 or probabilities.min() >= 0.2 * (1 - 1e-6)
        assert int(node.diagnostics()['modes_below_probability_floor']) > 0
        (refused,) = node.node.set_parameters([Parameter('min_probability', value=1.5)])
        assert not refused.successful
    finally:
        node.node.destroy_node()

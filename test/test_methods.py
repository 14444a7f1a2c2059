"""The method registry is the only list of methods: a registered toy method is everywhere."""

from node_helpers import CapturedNode
import numpy as np
import pytest
from rclpy.parameter import Parameter

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.budget import CostModel, plan_selection, requested_method
from wta_pruner.pruner.outcomes import parse_selection
from wta_pruner.pruner.pipeline import AgentBatch, prune, PruningConfig
from wta_pruner.pruner.selection import keep_modes
from wta_pruner.tooling.synthetic import synthetic_forecasts


def first_modes(positions, probabilities, covariances, num_modes, settings, should_stop=None):
    """Keep the first M modes by index, then sort them by weight: a toy method."""
    kept = np.tile(np.arange(num_modes), (probabilities.shape[0], 1))
    order = np.argsort(-np.take_along_axis(probabilities, kept, axis=1), axis=1,
                       kind='stable')
    return keep_modes('first', positions, probabilities, covariances,
                      np.take_along_axis(kept, order, axis=1))


@pytest.fixture
def toy_method():
    method = registry.register(registry.Method(
        name='first', label='first-M', description='the first M modes by index',
        run=first_modes, cost_stages=('first',), rank=0.5,
        details=lambda settings, iterations: ['by index']))
    yield method
    registry.unregister('first')


def test_a_registered_method_runs_through_select_and_the_pipeline(toy_method):
    positions, probabilities, covariances, current, headings = synthetic_forecasts(
        np.random.default_rng(0), 3, num_modes=8, num_steps=4)
    kept = registry.select(positions, probabilities, covariances, method='first', num_modes=3)
    assert set(kept.source_indices[0]) == {0, 1, 2}
    assert 'first' in registry.names() and 'first' in registry.selections()
    # The pure-array pipeline, no ROS: the method, its details, its cost stage measured.
    batch = AgentBatch(
        agent_ids=['a', 'b', 'c'], num_modes=[8] * 3, num_steps=[4] * 3,
        step_s=np.full(3, 0.1), poses=np.tile([0, 0, 0, 0, 0, 0, 1.0], (3, 1)),
        positions=[p.ravel() for p in positions.astype(np.float32)],
        covariances=[c.ravel() for c in covariances.astype(np.float32)],
        probabilities=list(probabilities.astype(np.float32)))
    from wta_pruner.pruner.pipeline import Timing
    timing = Timing()
    result = prune(batch, PruningConfig(selection='first', num_modes=3), timing=timing)
    assert result.selection == 'first(by index)' and result.agents_out == 3
    assert parse_selection(result.selection) == ('', [('first', ['by index'])])
    assert timing.costs.measurements('first', (8, 4, True, 3)) == 1
    np.testing.assert_allclose(result.kept[0][1], kept.probabilities[0], rtol=1e-6)


def test_the_budget_chain_and_auto_follow_the_ranks(toy_method):
    assert registry.preference() == ('merge', 'nms', 'first', 'greedy')
    assert requested_method('first') == 'first'
    costs = CostModel()
    costs.observe('first', 'shape', 1, 0.002)
    assert costs.method_cost('first', 'shape', 1) == 0.002
    # NMS does not fit, the toy does: it is the fallback before greedy.
    cost = {'merge': 0.010, 'nms': 0.005, 'first': 0.002, 'greedy': 0.001}
    plan = plan_selection('nms', 0.003, cost.get)
    assert (plan.method, plan.fallback) == ('first', True)


def test_the_node_accepts_and_describes_a_registered_method(toy_method, ros_context):
    node = CapturedNode(ros_context)
    try:
        assert 'first (the first M modes by index)' in node.node.describe_parameter(
            'selection').description
        (result,) = node.node.set_parameters([Parameter('selection', value='first')])
        assert result.successful
        from wta_pruner.tooling.simulated_log import forecast_message
        output = node.prune(forecast_message(2, 5, seed=1))
        assert output.selection == 'first(by index)'
        assert node.diagnostics()['applied_first'] == '1'
        (refused,) = node.node.set_parameters([Parameter('selection', value='second')])
        assert not refused.successful
        assert 'greedy, nms, merge, aggregate, first, auto' in refused.reason
    finally:
        node.node.destroy_node()


def test_auto_kernels_follow_the_head_given_at_start_and_no_later_one(ros_context,
                                                                      tmp_path):
    # The default, auto: compiled for a node started with a head (numba is loaded for
    # the head anyway), numpy without one; a head set or cleared later changes nothing.
    from wta_pruner.pruner.em_head import EmHead, HeadConfig, save_head
    save_head(EmHead.identity(HeadConfig(num_modes=64, num_steps=12, step_s=0.1)),
              str(tmp_path / 'head'))
    started = {}
    for name, head in (('with', str(tmp_path / 'head')), ('without', '')):
        node = CapturedNode(ros_context, em_head_path=head, selection='merge')
        try:
            values = {kv.key: kv.value for kv in node.node._node_values()}
            assert values['merge_kernels_parameter'] == 'auto'
            started[name] = values['merge_kernels']
            assert f"merge_kernels='{started[name]}'" in node.node._describe()
            swapped = '' if head else str(tmp_path / 'head')
            assert all(r.successful for r in node.node.set_parameters(
                [Parameter('em_head_path', value=swapped)]))
            assert node.node.config.merge_kernels == started[name]
        finally:
            node.node.destroy_node()
    assert started == {'with': 'compiled', 'without': 'numpy'}


def test_the_command_line_and_the_evaluation_rows_list_a_registered_method(
        toy_method, tmp_path):
    from wta_pruner.workbench.log_commands import evaluate_logs
    from wta_pruner.cli.main import build_parser
    from wta_pruner.tooling.simulated_log import write_simulated_log
    from wta_pruner.tooling.simulation import SimulationConfig
    args = build_parser().parse_args(['evaluate', 'x.mcap', '--methods', 'first', 'nms'])
    assert args.methods == ['first', 'nms']
    with pytest.raises(SystemExit):
        build_parser().parse_args(['evaluate', 'x.mcap', '--methods', 'second'])
    log = str(tmp_path / 'sim.mcap')
    write_simulated_log(log, SimulationConfig(seed=1, duration_s=8.0))
    rows = [row['method'] for row in evaluate_logs([log], num_resamples=10)['rows']]
    assert rows == ['greedy', 'NMS', 'merging', 'aggregation', 'first-M']


def test_aggregate_is_a_method_auto_never_picks_and_merge_never_falls_to():
    # Registered as every method is, but outside the chain: auto requests merge, and a
    # merge that does not fit falls to NMS, never to another method's clustering.
    assert 'aggregate' in registry.selections() and 'aggregate' not in registry.preference()
    assert requested_method('auto') == 'merge'
    assert registry.fallbacks('aggregate') == ('aggregate', 'nms', 'greedy')
    assert registry.fallbacks('merge') == ('merge', 'nms', 'greedy')
    cost = {'merge': 0.010, 'aggregate': 0.002, 'nms': 0.005, 'greedy': 0.001}
    assert plan_selection('merge', 0.006, cost.get).method == 'nms'
    assert plan_selection('aggregate', 0.003, cost.get).method == 'aggregate'
    plan = plan_selection('aggregate', 0.0015, cost.get)
    assert (plan.method, plan.fallback) == ('greedy', True)


def test_aggregate_under_a_budget_stops_between_iterations_like_merge():
    positions, probabilities, covariances, _, _ = synthetic_forecasts(
        np.random.default_rng(3), 4, num_modes=16, num_steps=5)
    asked = []

    def stop_after_two():
        asked.append(1)
        return len(asked) > 2
    result = registry.select(positions, probabilities, covariances, method='aggregate',
                             num_modes=3, should_stop=stop_after_two)
    assert result.iterations == 2 and result.stopped and result.assignment is not None
    seeds = registry.select(positions, probabilities, covariances, method='aggregate',
                            num_modes=3, should_stop=lambda: True)
    assert seeds.iterations == 0 and seeds.assignment is None
    np.testing.assert_allclose(seeds.probabilities.sum(axis=1), 1.0)


def test_the_node_merges_with_the_kernels_it_was_started_with(ros_context):
    # merge_kernels is read at start: in the start-up line and /diagnostics, and set
    # only there (nothing else, an EM head included, switches it).
    from wta_pruner.tooling.simulated_log import forecast_message
    node = CapturedNode(ros_context, merge_kernels='compiled', selection='aggregate')
    try:
        assert "merge_kernels='compiled'" in node.node._describe()
        assert {kv.key: kv.value for kv in node.node._node_values()}['merge_kernels'] == (
            'compiled')
        assert node.prune(forecast_message(3, 8, seed=2)).selection.startswith('aggregate(')
        (refused,) = node.node.set_parameters([Parameter('merge_kernels', value='numpy')])
        assert not refused.successful
        assert node.node.config.merge_kernels == 'compiled'
    finally:
        node.node.destroy_node()

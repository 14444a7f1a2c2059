"""The latency budget: anytime merge, cost model, fallback chain, node and bench."""

import json
import subprocess

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message

from wta_pruner.pruner.budget import (AUTO, CostModel, MergeMonitor, Plan, plan_selection,
                                      STAGE_GREEDY, STAGE_MERGE_ITERATION, STAGE_MERGE_TAIL,
                                      STAGE_NMS)
from wta_pruner.pruner.methods import select
from wta_pruner.pruner.outcomes import parse_selection
from wta_pruner.pruner.pipeline import PruningConfig, selection_shape, Timing
from wta_pruner.pruner.selection import merge_modes, nms_indices
from wta_pruner.pruner.weights import normalize_probabilities
from wta_pruner.ros.conversions import float32_values, forecast_frame_to_msg
from wta_pruner.ros.interfaces import DEFAULT_OUTPUT_TOPIC
from wta_pruner.ros.node import WtaPrunerNode
from wta_pruner.ros.pruning import prune_forecast_array
from wta_pruner.tooling.simulated_log import forecast_message
from wta_pruner.tooling.simulation import simulate, SimulationConfig
from wta_pruner_msgs.msg import ForecastArray

DIAGNOSTIC_KEYS = ('budget_fallbacks', 'budget_overruns', 'budget_merges_stopped',
                   'processing_time_ms_p50', 'processing_time_ms_p90', 'processing_time_ms_p99',
                   'processing_time_ms_recent_max', 'applied_greedy', 'applied_nms',
                   'applied_merge')


class FakeClock:
    """A clock that moves ``step_s`` every time it is read: each reading costs time."""

    def __init__(self, step_s: float) -> None:
        self.now = 0.0
        self.step_s = step_s

    def __call__(self) -> float:
        self.now += self.step_s
        return self.now


class StopAfter:
    """A should_stop that lets ``iterations`` iterations run, then says stop."""

    def __init__(self, iterations: int) -> None:
        self.calls = 0
        self.iterations = iterations

    def __call__(self) -> bool:
        self.calls += 1
        return self.calls > self.iterations


def random_batch(rng, num_agents=9, num_input=64, num_steps=8):
    positions = np.cumsum(rng.normal(0, 1.0, (num_agents, num_input, num_steps, 2)), axis=2)
    probabilities = rng.dirichlet(np.ones(num_input), num_agents)
    sigmas = rng.uniform(0.2, 2.0, (num_agents, num_input, num_steps, 2))
    rho = rng.uniform(-0.8, 0.8, (num_agents, num_input, num_steps, 1))
    return positions, probabilities, np.concatenate([sigmas, rho], axis=-1)


def assert_valid_modes(positions, probabilities, covariances, num_modes):
    assert positions.shape[1] == probabilities.shape[1] == num_modes
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, atol=1e-9)
    assert np.all(np.diff(probabilities, axis=1) <= 1e-12)
    assert np.all(np.isfinite(positions))
    assert np.all(covariances[..., :2] > 0) and np.all(np.abs(covariances[..., 2]) <= 1)


@pytest.mark.parametrize('stop_after', [0, 1, 2])
def test_anytime_merge_stopped_early_gives_valid_m_mode_sets(stop_after):
    positions, probabilities, covariances = random_batch(np.random.default_rng(stop_after))
    weights = normalize_probabilities(probabilities)
    seeds = nms_indices(positions, weights, 5, 2.5)
    centres, mass, merged, assignment, iterations = merge_modes(
        positions, weights, covariances, seeds, 50, StopAfter(stop_after))
    assert iterations == stop_after
    if stop_after == 0:  # no assignment yet: the seeds as they are
        assert assignment is None
        rows = np.arange(len(seeds))[:, None]
        np.testing.assert_array_equal(centres, positions[rows, seeds])
        np.testing.assert_array_equal(mass, weights[rows, seeds])
        np.testing.assert_array_equal(merged, covariances[rows, seeds])
    else:  # the weighted means of the current assignment
        for agent in range(len(seeds)):
            for cluster in range(5):
                members = assignment[agent] == cluster
                assert members.any()
                w = weights[agent, members]
                assert mass[agent, cluster] == pytest.approx(w.sum())
                np.testing.assert_allclose(
                    centres[agent, cluster],
                    (w[:, None, None] * positions[agent, members]).sum(0) / w.sum(), atol=1e-9)
    result = select(positions, probabilities, covariances, method='merge', num_modes=5,
                    merge_max_iterations=50, should_stop=StopAfter(stop_after))
    assert result.stopped and result.iterations == stop_after
    assert_valid_modes(result.positions, result.probabilities, result.covariances, 5)


def test_anytime_merge_never_stopped_equals_the_full_merge():
    positions, probabilities, covariances = random_batch(np.random.default_rng(7))
    full = select(positions, probabilities, covariances, method='merge', num_modes=5)
    checked = select(positions, probabilities, covariances, method='merge', num_modes=5,
                     should_stop=lambda: False)
    assert not checked.stopped and checked.iterations == full.iterations > 2
    for name in ('positions', 'probabilities', 'covariances', 'assignment'):
        np.testing.assert_array_equal(getattr(checked, name), getattr(full, name))


def test_cost_model_learns_from_measurements():
    costs = CostModel(window=4, quantile=0.5)
    shape = (64, 12, True, 6)
    assert costs.predict(STAGE_NMS, shape, 16) is None
    for seconds in (0.010, 0.012, 0.011, 0.030):
        costs.observe(STAGE_NMS, shape, 16, seconds)
    assert costs.predict(STAGE_NMS, shape, 16) == pytest.approx(0.011)
    assert costs.predict(STAGE_NMS, shape, 24) == pytest.approx(0.011 * 24 / 16)  # same bucket
    assert costs.predict(STAGE_NMS, shape, 4) == pytest.approx(0.011)  # from a larger batch
    assert costs.predict(STAGE_NMS, shape, 64) == pytest.approx(0.011 * 4)  # scaled up
    assert costs.predict(STAGE_NMS, (64, 80, True, 6), 16) is None  # another shape
    for _ in range(4):  # the machine got slower: the window forgets the old costs
        costs.observe(STAGE_NMS, shape, 16, 0.050)
    assert costs.predict(STAGE_NMS, shape, 16) == pytest.approx(0.050)
    assert costs.method_cost('merge', shape, 16) is None  # iterations never measured
    costs.observe(STAGE_MERGE_ITERATION, shape, 16, 0.002)
    costs.observe(STAGE_MERGE_TAIL, shape, 16, 0.003)
    assert costs.method_cost('merge', shape, 16) == pytest.approx(0.055)


def test_merge_monitor_stops_before_the_deadline_and_splits_the_measured_cost():
    clock = FakeClock(0.001)
    monitor = MergeMonitor(clock, deadline_s=0.010, iteration_s=0.002, reserve_s=0.003)
    answers = [monitor() for _ in range(7)]
    assert answers == [False] * 5 + [True] * 2  # stops once now > 0.010 - 0.002 - 0.003
    costs = CostModel()
    monitor.observe(costs, 'shape', 4, started_s=0.0, finished_s=0.009)
    assert costs.predict(STAGE_NMS, 'shape', 4) == pytest.approx(0.001)
    assert costs.predict(STAGE_MERGE_ITERATION, 'shape', 4) == pytest.approx(0.001)
    assert costs.predict(STAGE_MERGE_TAIL, 'shape', 4) == pytest.approx(0.002)
    assert MergeMonitor(clock)() is False  # no deadline: only records


def test_auto_picks_the_best_method_that_fits():
    costs = {'merge': 0.020, 'nms': 0.010, 'greedy': 0.001}
    for selection in (AUTO, 'merge'):
        assert plan_selection(selection, None, costs.get) == Plan('merge')
        assert plan_selection(selection, 0.030, costs.get) == Plan('merge')
        assert plan_selection(selection, 0.015, costs.get) == Plan('nms', fallback=True)
        assert plan_selection(selection, 0.005, costs.get) == Plan('greedy', fallback=True)
        assert plan_selection(selection, 0.0005, costs.get) == Plan('greedy', True, True)
    assert plan_selection('nms', 0.030, costs.get) == Plan('nms')
    assert plan_selection('greedy', 0.0005, costs.get) == Plan('greedy', overrun=True)
    # Never measured: tried while time is left, so that it gets measured.
    assert plan_selection(AUTO, 0.001, lambda method: None) == Plan('merge')
    assert plan_selection(AUTO, -0.001, lambda method: None) == Plan('greedy', True, True)
    with pytest.raises(ValueError, match='greedy, nms, merge, aggregate, auto'):
        plan_selection('best', 1.0, costs.get)


def seeded_costs(shape, count, nms_s, iteration_s, tail_s, greedy_s):
    costs = CostModel()
    for stage, seconds in ((STAGE_NMS, nms_s), (STAGE_MERGE_ITERATION, iteration_s),
                           (STAGE_MERGE_TAIL, tail_s), (STAGE_GREEDY, greedy_s)):
        costs.observe(stage, shape, count, seconds)
    return costs


def prune_with_budget(msg, selection, budget_s, costs, clock):
    timing = Timing(clock, costs, clock() + budget_s)
    return prune_forecast_array(msg, PruningConfig(selection=selection), timing=timing)


def assert_valid_output(output, source, num_modes=6):
    assert [a.agent_id for a in output.agents] == [a.agent_id for a in source.agents]
    for agent in output.agents:
        probabilities = float32_values(agent.probabilities)
        assert agent.num_modes == num_modes and probabilities.size == num_modes
        assert probabilities.sum() == pytest.approx(1.0, abs=1e-5)
        assert len(agent.covariances) == num_modes * agent.num_steps * 3


def test_generous_budget_merges_fully_and_tight_ones_fall_back_in_order():
    msg = forecast_message(16, 12, seed=0)
    unbudgeted = prune_forecast_array(msg, PruningConfig())
    assert unbudgeted.output.selection == 'merge(10 it)'
    shape = selection_shape(64, 12, True, 6)
    expected = [(1.0, 'merge(10 it)'), (0.030, 'merge(10 it)'), (0.015, 'nms(2.5 m, fallback)'),
                (0.005, 'greedy(fallback)'), (0.0005, 'greedy(overrun)')]
    for selection in ('merge', AUTO):
        for budget_s, text in expected:
            costs = seeded_costs(shape, 16, 0.010, 0.005, 0.005, 0.001)
            result = prune_with_budget(msg, selection, budget_s, costs, FakeClock(1e-6))
            assert result.output.selection == text, (selection, budget_s)
            assert_valid_output(result.output, msg)
            assert result.fallback == ('fallback' in text or 'overrun' in text)
            if text.startswith('merge'):
                assert result.output == unbudgeted.output
    costs = seeded_costs(shape, 16, 0.010, 0.005, 0.005, 0.001)
    assert prune_with_budget(msg, 'nms', 0.030, costs, FakeClock(1e-6)).output.selection == \
        'nms(2.5 m)'


def test_merge_that_runs_out_of_time_stops_between_iterations():
    msg = forecast_message(16, 12, seed=0)
    shape = selection_shape(64, 12, True, 6)
    costs = seeded_costs(shape, 16, 0.001, 0.001, 0.001, 0.0001)
    # Every clock reading costs 1 ms: the merge gets a few iterations of its 10.
    result = prune_with_budget(msg, 'merge', 0.008, costs, FakeClock(0.001))
    _, [(method, details)] = parse_selection(result.output.selection)
    iterations = int(details[0].split()[0])
    assert method == 'merge' and details[1:] == ['budget'] and 1 <= iterations < 10
    assert result.stopped and not result.fallback
    assert_valid_output(result.output, msg)
    # What it learnt: seeds, iterations and tail of this shape, and the output stage.
    assert costs.measurements(STAGE_MERGE_ITERATION, shape) == 1 + iterations


def test_selection_strings_parse():
    assert parse_selection('merge(4 it)') == ('', [('merge', ['4 it'])])
    assert parse_selection('em+nms(2.5 m, fallback)') == ('em+', [('nms', ['2.5 m',
                                                                           'fallback'])])
    assert parse_selection('greedy') == ('', [('greedy', [])])
    assert parse_selection('em(partial: 3 not rescored)+merge(2 it, budget); greedy(overrun)') \
        == ('em(partial: 3 not rescored)+', [('merge', ['2 it', 'budget']),
                                             ('greedy', ['overrun'])])
    with pytest.raises(ValueError):
        parse_selection('top5')


def test_budget_smaller_than_greedy_still_publishes_and_counts_overruns(ros, ros_context):
    # Each clock reading costs 10 ms, so no message can meet a 1 ms budget.
    ros.add_node(WtaPrunerNode(context=ros_context, clock=FakeClock(0.010), parameter_overrides=[
        Parameter('latency_budget_ms', value=1.0), Parameter('selection', value=AUTO),
        Parameter('diagnostics_period_s', value=0.1)]))
    outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
    diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
    publisher = ros.pruner_input_publisher()
    ros.wait_for_publishers()
    msg = forecast_frame_to_msg(simulate(SimulationConfig(seed=2, duration_s=10.0))
                                .forecasts[3], 'map')
    for count in (1, 2):
        publisher.publish(msg)
        ros.wait_for(lambda: len(outputs) >= count, what='an output')
    assert [o.selection for o in outputs] == ['greedy(overrun)'] * 2
    assert_valid_output(outputs[-1], msg)

    def reported():
        values = ros.diagnostic_values(diagnostics)
        return values.get('budget_overruns') == '2' and values
    ros.wait_for(reported, what='the overruns on diagnostics')
    values = reported()
    assert values['budget_fallbacks'] == '2' and values['applied_greedy'] == '2'
    assert any(s.level == s.WARN for d in diagnostics for s in d.status)


def test_real_node_with_a_budget_and_auto_answers_every_input(ros, installed_executable):
    command = [installed_executable('wta_pruner_node'), '--ros-args', '-p', 'selection:=auto',
               '-p', 'latency_budget_ms:=25.0', '-p', 'diagnostics_period_s:=0.2']
    node = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        outputs = ros.collect(ForecastArray, DEFAULT_OUTPUT_TOPIC)
        diagnostics = ros.collect(DiagnosticArray, '/diagnostics')
        publisher = ros.pruner_input_publisher(what='the node')
        ros.wait_for_publishers()
        inputs = []
        for seed in range(8):
            msg = forecast_message(64 if seed % 2 else 8, 80 if seed % 3 else 12, seed,
                                   stamp_ns=(seed + 1) * 1_000_000)
            # Round-tripped, so that header equality below compares like with like.
            msg = deserialize_message(serialize_message(msg), ForecastArray)
            inputs.append(msg)
            publisher.publish(msg)
            ros.wait_for(lambda: len(outputs) >= len(inputs), what='an output')

        def reported():
            values = ros.diagnostic_values(diagnostics)
            return values.get('messages_published') == str(len(inputs)) and values
        ros.wait_for(reported, what='diagnostics of every message')
        values = reported()
    finally:
        node.terminate()
        log_text, _ = node.communicate(timeout=10)
    assert len(outputs) == len(inputs), log_text
    for source, output in zip(inputs, outputs):
        assert output.header == source.header
        _, entries = parse_selection(output.selection)
        assert len(entries) == 1 and entries[0][0] in ('greedy', 'nms', 'merge')
        assert_valid_output(output, source)
    for key in DIAGNOSTIC_KEYS:
        assert key in values, key
    applied = sum(int(values[f'applied_{m}']) for m in ('greedy', 'nms', 'merge'))
    assert applied == len(inputs)
    assert float(values['processing_time_ms_p50']) <= float(values['processing_time_ms_p99'])


def test_bench_quick_runs_and_writes_json(tmp_path, installed_executable, ros_domain):
    out = tmp_path / 'bench.json'
    result = subprocess.run([installed_executable('wta_pruner'), 'bench', '--quick', '--out',
                             str(out)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(out.read_text())
    assert {row['kernel'] for row in report['kernels']} == {
        'greedy', 'nms', 'merge', 'merge/compiled', 'aggregate', 'aggregate/compiled', 'em'}
    assert all(row['same_result'] for row in report['kernels'])
    assert {row['variant'] for row in report['node']} >= {'greedy', 'nms', 'merge'}
    assert report['pipeline']['runs'][0]['sent'] > 0
    assert 'drops' in report['pipeline']['runs'][0]
    assert report['machine']['nproc'] >= 1
    assert 'kernels: ' in result.stdout and 'pipeline: ' in result.stdout

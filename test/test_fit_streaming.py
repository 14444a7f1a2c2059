"""fit-em from shards: chunked reading changes no figure, a window bounds what training holds."""

import dataclasses
import os

import numpy as np
import pytest

from wta_pruner.pruner.em_head import EmHead, HeadConfig, weight_shapes
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench import em_fit, fleet
from wta_pruner.workbench.em_fit import (candidate_row, fit_calibration, fit_head, head_data,
                                         HeadData, selected_nll, selection_scores,
                                         split_by_track)
from wta_pruner.workbench.log_truth import logs_with_truth
from wta_pruner.workbench.training_columns import (BLOCK_ROWS, ColumnStore, epoch_windows,
                                                   WORKING_FACTOR)

METHODS = ['greedy', 'nms']
SLOW = pytest.mark.slow  # training
SIM = SimulationConfig(seed=4, duration_s=8.0)


@pytest.fixture(scope='module')
def shards(tmp_path_factory):
    """Three simulated logs reduced to shards in this process, and the same in memory."""
    root = tmp_path_factory.mktemp('streaming')
    paths = []
    for seed in (4, 5, 6):
        paths.append(str(root / f'sim_{seed}.mcap'))
        write_simulated_log(paths[-1], dataclasses.replace(SIM, seed=seed))
    rows, fleet.SHARD_ROWS = fleet.SHARD_ROWS, 16  # a log's forecasts in several files
    try:
        with fleet.head_shards_of_logs(paths, folder=str(root / 'shards')) as (sharded, _):
            direct, _ = head_data(logs_with_truth(paths))
            yield sharded, direct, root
    finally:
        fleet.SHARD_ROWS = rows


def _limited(sharded, rows):
    """Return the same shards, read ``rows`` forecasts at a time."""
    return fleet.ShardedHeadData(sharded.shards, sharded.key,
                                 rows * WORKING_FACTOR * sharded.row_bytes)


def _assert_same_data(a: HeadData, b: HeadData):
    for field in dataclasses.fields(HeadData):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), field.name
        else:
            assert x == y, field.name


def test_epoch_windows_visit_every_row_once_a_window_at_a_time():
    for num_rows, window_rows, block_rows in [(1000, 5000, 64), (1000, 1000, 64),
                                              (1000, 300, 64), (1001, 10, 64), (7, 3, 2)]:
        rng = np.random.default_rng(num_rows + window_rows)
        for _ in range(3):  # consecutive epochs from one generator
            seen = []
            for ranges, order in epoch_windows(rng, num_rows, window_rows, block_rows):
                rows = np.concatenate([np.arange(a, b) for a, b in ranges])
                assert sorted(order) == list(range(len(rows)))
                assert len(rows) <= max(window_rows, block_rows)
                seen.append(rows[order])
            assert np.array_equal(np.sort(np.concatenate(seen)), np.arange(num_rows))
    # A set that fits one window is one permutation of every row, as training drew it
    # before windows: the same generator state gives the same order.
    ranges, order = next(epoch_windows(np.random.default_rng(3), 50, 50))
    assert ranges == [(0, 50)] and np.array_equal(order, np.random.default_rng(3).permutation(50))
    # Several windows: the blocks are mixed, not read in their stored order.
    first = next(epoch_windows(np.random.default_rng(0), 10_000, 1024, 64))[0]
    assert [start for start, _ in first] != sorted(start for start, _ in first)


def test_a_column_store_in_files_reads_back_what_memory_holds(tmp_path):
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(n, 4, 3)).astype(np.float32) for n in (5, 1, 9)]
    stores = [ColumnStore(), ColumnStore(str(tmp_path / 'columns'))]
    for store in stores:
        for part in parts:
            store.append('x', part)
            store.append('y', part[:, :, 0].astype(np.float64))
    for ranges in ([(0, 15)], [(3, 7), (0, 2), (14, 15)], [(6, 6)]):
        x, y = (np.concatenate([np.concatenate(parts)[a:b] for a, b in ranges]),
                np.concatenate([np.concatenate(parts)[a:b, :, 0] for a, b in ranges]))
        for store in stores:
            assert np.array_equal(store.read('x', ranges), x)
            assert store.read('y', ranges).dtype == np.float64
            assert np.array_equal(store.read('y', ranges), y)
    assert len(stores[1]) == 15 and stores[1].row_bytes() == 4 * 3 * 4 + 4 * 8
    with pytest.raises(ValueError, match='column x'):
        stores[1].append('x', parts[0].astype(np.float64))


def test_sharded_data_read_in_chunks_is_the_data_read_whole(shards):
    sharded, direct, root = shards
    files = sorted(os.listdir(root / 'shards'))
    assert len(files) == len(sharded.shards) > 3 and '0000000_0_0001.npz' in files
    assert max(shard.count for shard in sharded.shards) == 16
    _assert_same_data(sharded.load(), direct)
    limited = _limited(sharded, 37)
    assert limited.chunk_rows == 37 and len(direct) > 3 * 37
    assert limited.digest() == direct.digest()
    chunks = list(limited.chunks())
    assert [start for start, _ in chunks] == list(range(0, len(direct), 37))
    for start, chunk in chunks:
        _assert_same_data(chunk, direct.subset(np.arange(start, start + len(chunk))))
    # The split by track picks the same rows of either.
    for (a, b) in zip(split_by_track(limited, 0.3, 1), split_by_track(direct, 0.3, 1)):
        assert a.digest() == b.digest() and np.array_equal(a.groups, b.groups)
        _assert_same_data(a.load(), b)
        assert isinstance(a.in_memory(), fleet.ShardedHeadData)
    assert isinstance(sharded.in_memory(), HeadData)  # the default limit holds it
    with pytest.raises(ValueError, match='increasing'):
        limited.subset(np.array([40, 3]))
    mask = np.zeros(len(direct), dtype=bool)
    mask[[1, 2, 40]] = True  # a mask selects as HeadData.subset does
    _assert_same_data(limited.subset(mask).load(), direct.subset(mask))
    with pytest.raises(TypeError, match='an array over the whole set'):
        selected_nll(limited, direct.probabilities[:-1], 5, 2.5, 1.0)


def test_every_validation_figure_is_the_same_read_in_chunks(shards):
    sharded, direct, _ = shards
    _, val = split_by_track(direct, 0.4, 0)
    _, val_chunked = split_by_track(_limited(sharded, 23), 0.4, 0)
    rng = np.random.default_rng(1)
    weights = rng.dirichlet(np.ones(val.probabilities.shape[1]), size=len(val))
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    head = EmHead(config, {name: rng.normal(scale=0.3, size=shape).astype(np.float32)
                           for name, shape in weight_shapes(config).items()})
    assert not np.allclose(val.rescored(head), val.probabilities)
    for given in (None, weights, head):
        baseline, baseline_chunked = {}, {}
        for name in ('first', 'second'):  # the second row gets the guard's bounds
            row = candidate_row(name, val, given, METHODS, 5, 2.5, 1.0, baseline)
            assert row == candidate_row(name, val_chunked, given, METHODS, 5, 2.5, 1.0,
                                        baseline_chunked)
        assert 'bound' in row
        assert selected_nll(val, val.probabilities if given is None else given, 5, 2.5,
                            1.0) == selected_nll(val_chunked, given, 5, 2.5, 1.0)
        assert selection_scores(val, given, METHODS, 5, 2.5) == selection_scores(
            val_chunked, given, METHODS, 5, 2.5)
        # A calibration over chunks is the one over the whole set.
        baseline_figures = {k: dict(row[k]) for k in ('brier_min_fde', 'min_fde', 'nll', 'ece')}
        assert fit_calibration(val, given, METHODS, 5, 2.5, baseline_figures, sigma_m=1.0,
                               baseline_columns=baseline) == fit_calibration(
            val_chunked, given, METHODS, 5, 2.5, baseline_figures, sigma_m=1.0,
            baseline_columns=baseline_chunked)


def _fit(train, val, tmp_path=None):
    config = HeadConfig(num_modes=64, num_steps=SIM.num_steps, step_s=SIM.forecast_step_s)
    head, report = fit_head(train, val, config, temperatures=(3.0,), epochs=3,
                            targets=('posterior', 'clustered'), methods=METHODS,
                            nms_distance=2.5, progress=None,
                            scratch=None if tmp_path is None else str(tmp_path))
    return head, report


def _same_head(a, b):
    assert a.config.data_hash == b.config.data_hash
    assert a.config.position_scale == b.config.position_scale
    assert a.weights.keys() == b.weights.keys()
    assert all(np.array_equal(a.weights[k], b.weights[k]) for k in a.weights)
    assert a.config.training['candidates'] == b.config.training['candidates']


@SLOW
def test_a_set_within_its_limit_trains_the_head_of_memory(shards):
    sharded, direct, _ = shards
    head, _ = _fit(*split_by_track(direct, 0.3, 0))
    from_shards, _ = _fit(*split_by_track(sharded, 0.3, 0))
    _same_head(head, from_shards)


@SLOW
def test_a_set_beyond_its_limit_streams_reproducibly(shards, tmp_path, monkeypatch):
    sharded, direct, _ = shards
    limited = _limited(sharded, 9)
    train, val = split_by_track(limited, 0.3, 0)
    assert len(train) > 5 * 9 and len(val) > 9
    windows = []

    def counted(rng, num_rows, window_rows, block_rows=BLOCK_ROWS):
        visits = list(epoch_windows(rng, num_rows, window_rows, 8))
        windows.append(len(visits))
        return iter(visits)
    monkeypatch.setattr(em_fit, 'epoch_windows', counted)
    # Every epoch's held-out score, per candidate: the training itself, not only the
    # head it returns (the identity's epoch 0 when no epoch beats it, as here).
    traces, train_one = [], em_fit._train_one_seeded

    def traced(config, batches, validation, score, *args, **kwargs):
        trace = []
        traces.append(trace)

        def scored(log_weights):
            trace.append(score(log_weights))
            return trace[-1]
        return train_one(config, batches, validation, scored, *args, **kwargs)
    monkeypatch.setattr(em_fit, '_train_one_seeded', traced)
    head, report = _fit(train, val, tmp_path)
    assert min(windows) >= 2  # every epoch read its rows a window of blocks at a time
    first, traces[:] = list(traces), []
    again, _ = _fit(*split_by_track(_limited(sharded, 9), 0.3, 0), tmp_path)
    _same_head(head, again)
    assert traces == first  # the same training, epoch by epoch, bit for bit
    assert any(len(set(trace)) > 1 for trace in first)  # and training moved the scores
    assert list(tmp_path.iterdir()) == []  # the training columns' files are gone
    # The same data: the same hash and scale as in memory; a trained head, scored on the
    # same validation figures (the identity's row is the in-memory one's, bit for bit).
    whole, whole_report = _fit(*split_by_track(direct, 0.3, 0))
    assert head.config.data_hash == whole.config.data_hash
    assert head.config.position_scale == pytest.approx(whole.config.position_scale, rel=1e-15)
    assert head.config.training['candidates'][0] == whole.config.training['candidates'][0]
    rows = head.config.training['candidates']
    # Every candidate trained its epochs; on a set this small none beats the identity on
    # its own held-out target, so each is the identity's epoch 0 (as in memory).
    assert len(rows) == 3 and all(entry['epochs'] == 3 for entry in report.by_candidate.values())
    assert [entry['best_epoch'] for entry in report.by_candidate.values()] == [
        entry['best_epoch'] for entry in whole_report.by_candidate.values()]
    assert all(np.isfinite(entry['val_nll']) for entry in report.by_candidate.values())
    assert (head.config.training['train_forecasts'],
            head.config.training['val_forecasts']) == (len(train), len(val))

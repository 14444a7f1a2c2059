"""The guard measured as a test: constructed pools whose heads' effects are known."""

import numpy as np

from wta_pruner.workbench.guard_power import classify, measure, Pool, refusals

DEFAULT = 'tracks, gain, 20 tracks'
CAPPED = 'tracks, gain, 20 tracks, NLL capped'


def constructed_pool(num_tracks=80, per_track=25, seed=0):
    """No head, a head 10 % better everywhere, one 10 % worse, one better but a tail."""
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(num_tracks), per_track)
    size = len(groups)
    track_level = rng.uniform(0.5, 2.0, num_tracks)[groups]  # tracks differ, forecasts less
    base = {'brier_min_fde': track_level * rng.uniform(0.9, 1.1, size),
            'min_fde': track_level * rng.uniform(0.9, 1.1, size),
            'nll': 100.0 * track_level * rng.uniform(0.9, 1.1, size)}
    tail = {metric: 0.9 * column for metric, column in base.items()}
    tail['nll'] = tail['nll'].copy()
    tail['nll'][::50] += 1e5  # 2 % of the forecasts far worse in NLL alone
    heads = {'no head': base,
             'better': {metric: 0.9 * column for metric, column in base.items()},
             'worse': {metric: 1.1 * column for metric, column in base.items()},
             'tail': tail}
    return Pool(groups=groups, columns={name: {'greedy': columns}
                                        for name, columns in heads.items()})


def test_the_guard_keeps_the_better_head_refuses_the_worse_and_the_cap_sees_a_tail():
    pool = constructed_pool()
    rows = np.arange(len(pool))
    assert refusals(pool, 'better', 'greedy', rows, 0.005, DEFAULT) == []
    assert set(refusals(pool, 'worse', 'greedy', rows, 0.005, DEFAULT)) == {
        'brier_min_fde', 'min_fde', 'nll'}
    # The tail refuses on the mean NLL; capped at the no-head set's 99th percentile,
    # what remains is the 10 % gain everywhere else.
    assert refusals(pool, 'tail', 'greedy', rows, 0.005, DEFAULT) == ['nll']
    assert refusals(pool, 'tail', 'greedy', rows, 0.005, CAPPED) == []
    assert refusals(pool, 'worse', 'greedy', rows, 0.005, CAPPED) != []


def test_measure_reports_power_and_false_acceptance_by_true_effect():
    pool = constructed_pool(num_tracks=120)
    result = measure(pool, sizes=(500,), runs=20, held_out=1000, tolerance=0.005,
                     tests=[DEFAULT, CAPPED])
    heads = result['heads']
    assert heads['better']['greedy']['class'] == 'helps'
    assert heads['worse']['greedy']['class'] == 'hurts'
    assert heads['tail']['greedy']['class'] == 'hurts'  # its true mean NLL is worse
    for test in (DEFAULT, CAPPED):
        assert heads['better']['greedy']['rates'][test][500]['rate'] == 1.0
        assert heads['worse']['greedy']['rates'][test][500]['rate'] == 0.0
    # The cap keeps a head whose mean NLL is truly worse: the cost of its power.
    assert heads['tail']['greedy']['rates'][DEFAULT][500]['rate'] == 0.0
    assert heads['tail']['greedy']['rates'][CAPPED][500]['rate'] > 0.5
    assert classify({'brier_min_fde': -0.1, 'min_fde': 0.0, 'nll': 0.001}, 0.005) == 'neutral'

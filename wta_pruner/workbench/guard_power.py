"""
The EM head's guard measured as a test: how often it keeps heads that help or hurt.

On simulated forecasts the truth is known, so the guard (:func:`~.em_fit.worse_bounds`,
:func:`~.em_fit.passes_guard`) can be measured as a statistical test is: a large pool
of forecasts is scored once per head (no head, heads trained on other data, and heads
built to hurt: shuffled or inverted weights, those mixed into a few forecasts, a
trade-off of brier against minFDE), a part of at least 20,000 forecasts is held out to
measure each head's true effect (its change of the mean brier-minFDE_M, minFDE_M and
top-M NLL against no head), and each run draws a validation set of a given size by
whole tracks from the rest and applies the guard to it. The acceptance rate of a head
that truly helps is the guard's power; of one truly worse than the guard's tolerance in
any figure, its false acceptance. Every figure is per forecast, so a draw is an index
into the pool's columns: nothing is scored twice.
"""

from dataclasses import dataclass
import math
from typing import Callable, Optional

import numpy as np

from wta_pruner.workbench.em import GUARD_VARIANTS as VARIANTS
from wta_pruner.workbench.em_fit import (guard_slack, GUARDED_METRICS, kept_outcomes,
                                         worse_bounds)

# The guard's promise: a head truly worse than no head by more than the tolerance in any
# guarded figure is a head it must refuse (false acceptance when kept).
Z_95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple:
    """Return the Wilson score interval (low, high) of a binomial rate."""
    if trials == 0:
        return float('nan'), float('nan')
    rate = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (rate + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(rate * (1 - rate) / trials + z * z / (4 * trials * trials)) \
        / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def shuffled(rng: np.random.Generator) -> Callable:
    """Return a head that gives every forecast's weights to its modes in a random order."""
    def weights(chunk):
        order = np.argsort(rng.random(chunk.probabilities.shape), axis=1)
        return np.take_along_axis(chunk.probabilities, order, axis=1)
    return weights


def inverted(chunk) -> np.ndarray:
    """Weights in the reverse order of the forecast's own: p' proportional to 1 / p."""
    p = np.maximum(np.asarray(chunk.probabilities, dtype=np.float64), 1e-12)
    q = 1.0 / p
    return q / q.sum(axis=1, keepdims=True)


def mixed(bad: Callable, fraction: float, rng: np.random.Generator,
          good: Optional[Callable] = None) -> Callable:
    """Return a head that applies ``bad`` to a random ``fraction`` of forecasts, else ``good``."""
    def weights(chunk):
        chosen = rng.random(len(chunk)) < fraction
        base = chunk.probabilities if good is None else good(chunk)
        return np.where(chosen[:, None], bad(chunk), base)
    return weights


def head_weights(head) -> Callable:
    """Return a trained head (:class:`~wta_pruner.pruner.em_head.EmHead`) as a weight map."""
    return lambda chunk: chunk.rescored(head)


def boosted_closest(factor: float, num_modes: int) -> Callable:
    """
    Return an oracle head: the top-``num_modes`` mode closest to the truth gets ``factor``.

    The kept set of greedy stays as it was (a kept mode only gains weight); the kept
    probability of the closest mode rises, so brier-minFDE falls with minFDE unchanged.
    Mixed with inverted weights on a few forecasts it is the trade-off: brier better,
    minFDE worse.
    """
    def weights(chunk):
        p = np.asarray(chunk.probabilities, dtype=np.float64)
        top = np.argsort(-p, axis=1, kind='stable')[:, :num_modes]
        finals = np.take_along_axis(chunk.positions[:, :, -1, :], top[:, :, None], axis=1)
        distance = np.linalg.norm(finals - chunk.truth[:, None, -1, :], axis=2)
        closest = np.take_along_axis(top, np.argmin(distance, axis=1)[:, None], axis=1)
        out = p.copy()
        np.put_along_axis(out, closest, np.take_along_axis(p, closest, axis=1) * factor,
                          axis=1)
        return out / out.sum(axis=1, keepdims=True)
    return weights


@dataclass
class Pool:
    """Per-forecast figures of every head over a pool: columns[head][method][metric]."""

    groups: np.ndarray  # (N,) track ids, unique over the pool's logs
    columns: dict

    def __len__(self) -> int:
        """Count the forecasts."""
        return len(self.groups)


def score_pool(chunks, heads: dict, methods, num_modes: int, nms_distance: float,
               sigma_m: float = 1.0) -> Pool:
    """
    Score each head's kept sets per forecast of every chunk (:class:`~.em_fit.HeadData`).

    ``heads`` {name: None (no head) or a map chunk -> weights (N, K)}; ``chunks`` yields
    (label, HeadData), the label prefixing the chunk's track ids.
    """
    groups, parts = [], {name: {m: {k: [] for k in GUARDED_METRICS} for m in methods}
                         for name in heads}
    for label, chunk in chunks:
        groups.append(np.array([f'{label}/{g}' for g in chunk.groups]))
        for name, weights in heads.items():
            scored = kept_outcomes(chunk, None if weights is None else weights(chunk),
                                   methods, num_modes, nms_distance, sigma_m)
            for method in methods:
                for metric in GUARDED_METRICS:
                    parts[name][method][metric].append(scored[method][metric])
    return Pool(np.concatenate(groups), {
        name: {m: {k: np.concatenate(v) for k, v in by.items()} for m, by in ms.items()}
        for name, ms in parts.items()})


def split_tracks(groups: np.ndarray, held_out: int, rng: np.random.Generator) -> tuple:
    """Return (held-out rows, other rows): whole tracks, at least ``held_out`` held out."""
    tracks, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    order = rng.permutation(len(tracks))
    enough = int(np.searchsorted(np.cumsum(counts[order]), held_out)) + 1
    is_held = np.zeros(len(tracks), bool)
    is_held[order[:enough]] = True
    return np.flatnonzero(is_held[inverse]), np.flatnonzero(~is_held[inverse])


def draw_tracks(groups: np.ndarray, rows: np.ndarray, size: int,
                rng: np.random.Generator) -> np.ndarray:
    """Draw whole tracks of ``rows`` at random until at least ``size`` forecasts: rows."""
    tracks, inverse, counts = np.unique(groups[rows], return_inverse=True, return_counts=True)
    order = rng.permutation(len(tracks))
    enough = int(np.searchsorted(np.cumsum(counts[order]), size)) + 1
    chosen = np.zeros(len(tracks), bool)
    chosen[order[:enough]] = True
    return rows[chosen[inverse]]


def true_effect(pool: Pool, head: str, rows: np.ndarray) -> dict:
    """Return {method: {metric: relative change of the mean}} of ``head`` on ``rows``."""
    effect = {}
    for method, columns in pool.columns[head].items():
        base = pool.columns['no head'][method]
        effect[method] = {}
        for metric in GUARDED_METRICS:
            before = float(np.nanmean(base[metric][rows]))
            after = float(np.nanmean(columns[metric][rows]))
            effect[method][metric] = (after - before) / max(
                abs(before), 1.0 if metric == 'nll' else 1e-12)
    return effect


def classify(effect: dict, tolerance: float, gain: float = 0.05) -> str:
    """
    Name what a head truly does to one method's kept set (relative changes per metric).

    'hurts' when any guarded figure is worse than ``tolerance``; 'helps' when
    brier-minFDE is at least ``gain`` better and minFDE and NLL are not worse; else
    'neutral' (within the tolerance, or a gain below ``gain``).
    """
    if any(effect[m] > tolerance for m in GUARDED_METRICS):
        return 'hurts'
    if effect['brier_min_fde'] <= -gain and effect['min_fde'] <= 0 and effect['nll'] <= 0:
        return 'helps'
    return 'neutral'


def refusals(pool: Pool, head: str, method: str, rows: np.ndarray, tolerance: float,
             variant: str) -> list:
    """
    Return the guarded figures on which the guard ``variant`` refuses ``head`` ([]: kept).

    A variant of :data:`VARIANTS` is (test, gain required, fewest tracks) and, for the
    capped one, the quantile of the no-head set's per-forecast NLL on these ``rows`` at
    which both sides' NLL is capped before the bound and the tolerance are taken.
    """
    test, gain, min_tracks, nll_quantile = (VARIANTS[variant] + (None,))[:4]
    base = {k: v[rows] for k, v in pool.columns['no head'][method].items()}
    columns = {k: v[rows] for k, v in pool.columns[head][method].items()}
    if nll_quantile is not None:
        cap = float(np.nanquantile(base['nll'], nll_quantile))
        base['nll'] = np.minimum(base['nll'], cap)
        columns['nll'] = np.minimum(columns['nll'], cap)
    bounds = worse_bounds(columns, base, pool.groups[rows], test=test, min_tracks=min_tracks)
    failed = [m for m in GUARDED_METRICS
              if not bounds[m] <= guard_slack(m, float(np.nanmean(base[m])), tolerance)]
    if gain and not bounds['brier_min_fde'] < 0 and 'brier_min_fde' not in failed:
        failed.append('gain')
    return failed


def measure(pool: Pool, sizes, runs: int, held_out: int, tolerance: float, seed: int = 0,
            tests=None, progress=None) -> dict:
    """
    Measure every head's acceptance rate per method, validation size and guard test.

    Returns {'held_out': forecasts, 'rest': forecasts, 'heads': {head: {method:
    {'effect': {metric: relative change}, 'class': ..., 'rates': {test: {size:
    {'accepted', 'runs', 'rate', 'low', 'high', 'forecasts', 'tracks'}}}}}}}.
    """
    tests = list(tests or VARIANTS)
    rng = np.random.default_rng(seed)
    held, rest = split_tracks(pool.groups, held_out, rng)
    heads = [name for name in pool.columns if name != 'no head']
    methods = list(pool.columns['no head'])
    result = {'held_out': int(len(held)), 'rest': int(len(rest)),
              'held_out_tracks': int(len(np.unique(pool.groups[held]))), 'heads': {}}
    for head in heads:
        effect = true_effect(pool, head, held)
        result['heads'][head] = {m: {'effect': effect[m],
                                     'class': classify(effect[m], tolerance),
                                     'rates': {t: {} for t in tests}} for m in methods}
    for size in sizes:
        counts = {(h, m, t): 0 for h in heads for m in methods for t in tests}
        refused = {key: {} for key in counts}
        forecasts, tracks = [], []
        for _ in range(runs):
            rows = draw_tracks(pool.groups, rest, size, rng)
            forecasts.append(len(rows))
            tracks.append(len(np.unique(pool.groups[rows])))
            for head in heads:
                for method in methods:
                    for test in tests:
                        failed = refusals(pool, head, method, rows, tolerance, test)
                        counts[head, method, test] += not failed
                        for metric in failed:
                            refused[head, method, test][metric] = refused[
                                head, method, test].get(metric, 0) + 1
        for (head, method, test), accepted in counts.items():
            low, high = wilson_interval(accepted, runs)
            result['heads'][head][method]['rates'][test][size] = {
                'accepted': accepted, 'runs': runs, 'rate': accepted / runs, 'low': low,
                'high': high, 'forecasts': float(np.mean(forecasts)),
                'refused_on': refused[head, method, test],
                'tracks': float(np.mean(tracks))}
        if progress is not None:
            progress.write(f'guard-power: {size} forecasts, {runs} runs done\n')
    return result


def format_power(result: dict, sizes, tests) -> str:
    """Lay out the rates: a row per (head, method), the true effect, then each test's rates."""
    from wta_pruner.tooling.tables import format_table
    header = ['head', 'method', 'class', 'true brier', 'true minFDE', 'true NLL']
    header += [f'{test} @{size}' for test in tests for size in sizes]
    lines = []
    for head, by_method in result['heads'].items():
        for method, cell in by_method.items():
            effect = cell['effect']
            line = [head, method, cell['class']] + [
                f'{100 * effect[m]:+.1f} %' for m in GUARDED_METRICS]
            for test in tests:
                for size in sizes:
                    rate = cell['rates'][test][size]
                    line.append(f'{100 * rate["rate"]:.1f} [{100 * rate["low"]:.1f}, '
                                f'{100 * rate["high"]:.1f}]')
            lines.append(line)
    return format_table(header, lines)


def pool_heads(trained: dict, num_modes: int, seed: int = 0) -> dict:
    """
    Return the heads the guard is measured on: {name: None or weights of a chunk}.

    No head; each head of ``trained`` {name: EmHead} and the best of them applied to
    half the forecasts (a smaller gain); an oracle that raises the kept probability of
    the kept mode closest to the truth (brier better, the set unchanged for greedy);
    heads that hurt: shuffled and inverted weights, inverted weights in 1-10 % of the
    forecasts (slightly worse), and the oracle with inverted weights in a few forecasts
    (the trade-off: brier better, minFDE worse). Their true effects are measured, not
    assumed (:func:`measure`).
    """
    heads = {'no head': None}
    for name, head in trained.items():
        heads[f'trained: {name}'] = head_weights(head)
    rng = np.random.default_rng(seed)
    if trained:
        best = head_weights(next(iter(trained.values())))
        heads['trained, in half the forecasts'] = mixed(best, 0.5, rng)
    oracle = boosted_closest(4.0, num_modes)
    heads['oracle: closest kept x4'] = oracle
    heads['shuffled'] = shuffled(rng)
    heads['inverted'] = inverted
    for fraction in (0.01, 0.03, 0.1):
        heads[f'inverted in {100 * fraction:g} %'] = mixed(inverted, fraction, rng)
    for fraction in (0.03, 0.1):
        heads[f'oracle, inverted in {100 * fraction:g} %'] = mixed(
            inverted, fraction, rng, good=oracle)
    return heads


def guard_power(train_logs, pool_logs, methods, num_modes: int, nms_distance: float,
                sizes=(200, 800, 3000), runs: int = 200, held_out: int = 20000,
                tolerance: Optional[float] = None, seed: int = 0, tests=None,
                epochs: int = 25, progress=None) -> dict:
    """
    Train heads on ``train_logs``, score the pool of ``pool_logs`` once, measure the guard.

    The heads are :func:`pool_heads` of the clustered and posterior targets at
    temperatures 3 and 30, trained for ``methods`` as ``fit-em`` trains them (80/20
    split by track, early stopping on their own target). Returns :func:`measure`'s
    result with the settings.
    """
    from wta_pruner.pruner.em_head import HeadConfig
    from wta_pruner.workbench.em import DEFAULT_TOLERANCE
    from wta_pruner.workbench.em_fit import fit_head, head_data, split_by_track
    from wta_pruner.workbench.log_truth import logs_with_truth
    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    data, _ = head_data(logs_with_truth(list(train_logs)))
    train, val = split_by_track(data, 0.2, seed)
    num_steps = data.shape[1]
    config = HeadConfig(num_modes=data.shape[0], num_steps=num_steps, step_s=data.step_s)
    _, report = fit_head(train, val, config, temperatures=(3.0, 30.0), epochs=epochs,
                         seed=seed, selection_modes=num_modes, nms_distance=nms_distance,
                         methods=list(methods), targets=('clustered', 'posterior'),
                         objective='brier_min_fde', calibrate=False, progress=progress)
    trained = dict(sorted(report.heads.items(), key=lambda item: item[0] != report.chosen))
    heads = pool_heads(trained, num_modes, seed)

    def chunks():
        for index, log in enumerate(pool_logs):
            chunk, _ = head_data(logs_with_truth([log]))
            if progress is not None:
                progress.write(f'guard-power: scoring {log} ({len(chunk)} forecasts)\n')
            yield str(index), chunk
    pool = score_pool(chunks(), heads, methods, num_modes, nms_distance)
    result = measure(pool, sizes, runs, held_out, tolerance, seed, tests, progress)
    result['settings'] = {'methods': list(methods), 'num_modes': num_modes,
                          'nms_distance_m': nms_distance, 'sizes': list(sizes), 'runs': runs,
                          'tolerance': tolerance, 'pool_forecasts': len(pool),
                          'train_forecasts': len(train), 'val_forecasts': len(val),
                          'chosen_first': report.chosen}
    return result

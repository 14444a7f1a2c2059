"""
Scoring selections on forecasts with ground truth: the rows of the paper's tables.

:func:`score_batches` reduces every agent's K modes to M with every registered
selection method (and, with an EM head, again after rescoring), scores each against the
ground truth (:mod:`wta_pruner.workbench.evaluation`) and keeps the per-agent columns,
counts and figure data; :func:`summarise` turns them into rows with bootstrap CIs over
tracks. The input is any iterable of :class:`~wta_pruner.workbench.evaluation.TruthBatch`
(logs read by :mod:`wta_pruner.tooling.log_data`). No ROS.

Choices made here:

- An agent forecast with no valid future step is left out (the reader counts it).
- Speed (Waymo scaling) and heading (Waymo frame): :func:`agent_speeds` and
  :func:`truth_headings`.
- Merge seeding ``nms`` seeds merging with the NMS picks at the NMS threshold (as the
  merge method does); ``greedy`` with the top-M modes (NMS at 0 m).
- EM rows cover the agents the head could rescore; a head that does not fit a batch's
  K or T leaves those agents out of the EM rows and the count is reported. Their kept
  modes' probabilities are calibrated as the node calibrates them (the head's
  temperature for the method, :func:`~wta_pruner.pruner.em_head.calibrate_kept`).
"""

from dataclasses import dataclass, field, replace
from typing import Iterable, Optional

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.methods import select
from wta_pruner.pruner.weights import normalize_probabilities
from wta_pruner.workbench.evaluation import (agent_metrics, CALIBRATION_BINS, calibration_counts,
                                             check_miss_rate, COLUMN_KEYS, describe_counts, ece_ci,
                                             evaluate, MISS_RATE_DEFINITIONS, reliability,
                                             table_row, truth_headings, TruthBatch,
                                             wta_diagnostics)

MERGE_SEEDINGS = ('nms', 'greedy')
FEW_TRACKS = 30  # fewer tracks than this: a note that the intervals cannot say much
EM_SUFFIX = '+EM'
RANKS_SHOWN = 10


@dataclass
class _Row:
    """Per-agent columns of one table row, gathered batch by batch."""

    columns: dict = field(default_factory=lambda: {key: [] for key in COLUMN_KEYS})
    groups: list = field(default_factory=list)
    rescored: list = field(default_factory=list)  # for base rows: agent rescored by the head
    calibration: list = field(default_factory=list)  # (N, B, 3) counts per batch

    def add(self, metrics: dict, groups, rescored=None) -> None:
        """Append one batch."""
        for key in COLUMN_KEYS:
            self.columns[key].append(metrics[key])
        self.calibration.append(metrics['calibration'])
        self.groups.append(np.asarray(groups))
        if rescored is not None:
            self.rescored.append(np.asarray(rescored, dtype=bool))

    def arrays(self) -> tuple:
        """Return ({key: (N,)}, groups (N,), rescored (N,) or None)."""
        columns = {key: np.concatenate(parts) if parts else np.zeros(0)
                   for key, parts in self.columns.items()}
        groups = np.concatenate(self.groups) if self.groups else np.zeros(0, dtype=str)
        rescored = np.concatenate(self.rescored) if self.rescored else None
        return columns, groups, rescored


@dataclass
class Collected:
    """Everything :func:`collect_logs` read: per-row per-agent columns, counts, figure data."""

    settings: dict
    rows: dict  # label -> _Row, in table order
    counts: dict
    notices: list
    rank_weights: dict  # 'before' / 'after' -> [sum over agents (R,), count]
    example: Optional[dict] = None
    # Why the EM head did not fit some agent forecasts: {the head's reason: forecasts}.
    head_problems: dict = field(default_factory=dict)


def em_row_notices(head_problems: dict, counts: dict) -> list:
    """
    Say what the +EM rows cover: the forecasts the head does not fit, and why.

    ``counts`` has ``agents``, ``rescored`` and ``not_rescored``; every reader of logs
    (in turn, or log by log on the engine) words it with this one function.
    """
    notices = [f'EM head does not fit {number} agent forecasts ({problem}); they are left '
               f'out of the +EM rows' for problem, number in head_problems.items()]
    if counts['rescored'] == 0:
        notices.append('EM head could rescore no agent: no +EM rows')
    elif counts['not_rescored']:
        notices.append(f'+EM rows cover {counts["rescored"]} of {counts["agents"]} agents')
    return notices


def check_settings(num_modes, nms_distance, miss_rate, sigma_m, merge_max_iterations,
                   merge_seeding) -> None:
    """Raise ValueError naming the first setting that is not valid."""
    check_miss_rate(miss_rate)
    if int(num_modes) != num_modes or num_modes < 1:
        raise ValueError(f'M (--modes) must be an integer >= 1, got {num_modes}')
    if not nms_distance >= 0.0:
        raise ValueError(f'the NMS threshold must be >= 0 m, got {nms_distance}')
    if not sigma_m > 0.0:
        raise ValueError(f'sigma must be > 0 m, got {sigma_m}')
    if int(merge_max_iterations) != merge_max_iterations or merge_max_iterations < 1:
        raise ValueError(f'merge iterations must be an integer >= 1, got {merge_max_iterations}')
    if merge_seeding not in MERGE_SEEDINGS:
        raise ValueError(f'unknown merge seeding {merge_seeding!r}; expected one of '
                         f'{", ".join(MERGE_SEEDINGS)}')


def _sorted_top(weights: np.ndarray) -> np.ndarray:
    top = -np.sort(-weights, axis=1)[:, :RANKS_SHOWN]
    return np.pad(top, ((0, 0), (0, RANKS_SHOWN - top.shape[1])))


def _add_rank_weights(store: list, weights: np.ndarray) -> None:
    store[0] = store[0] + _sorted_top(weights).sum(axis=0)
    store[1] += weights.shape[0]


def _context(batch, miss_rate: str, sigma_m: float) -> dict:
    """Return one batch's metric settings: the Waymo miss rate needs speeds, headings."""
    return {'miss_rate': miss_rate, 'sigma_m': sigma_m, 'step_s': batch.step_ns * 1e-9,
            'speeds': batch.speeds(),
            'headings': truth_headings(batch.current, batch.truth, batch.valid,
                                       batch.headings)}


def _metrics(selection, truth, valid, context: dict) -> dict:
    metrics = agent_metrics(selection.positions, selection.probabilities,
                            selection.covariances, truth, valid, **context)
    metrics['calibration'] = calibration_counts(selection.positions, selection.probabilities,
                                                truth, valid)
    return metrics


def _example_candidate(example: Optional[dict], score: np.ndarray, positions, weights,
                       rescored_weights, truth, valid, current, groups, stamp_ns,
                       headings) -> dict:
    """Keep the agent with the highest ``score`` seen so far, for the example figure."""
    best = int(np.argmax(score))
    if example is not None and not score[best] > example['score']:
        return example
    return {'score': float(score[best]), 'track': str(groups[best]), 'stamp_ns': int(stamp_ns),
            'positions': positions[best], 'weights': weights[best],
            'rescored': None if rescored_weights is None else rescored_weights[best],
            'truth': truth[best][valid[best]], 'current': current[best],
            'heading': float(headings[best])}


def score_batches(batches: Iterable[TruthBatch], counts: dict, head=None,
                  direct_batches: Optional[Iterable[TruthBatch]] = None,
                  direct_counts: Optional[dict] = None, num_modes: int = 5,
                  nms_distance: float = 1.0, miss_rate: str = 'argoverse',
                  sigma_m: float = 1.0, merge_max_iterations: int = 10,
                  merge_seeding: str = 'nms', methods=None, source: str = 'the input'
                  ) -> Collected:
    """
    Score every selection method per agent on batches with ground truth.

    ``batches`` and ``direct_batches`` (a model trained for M modes, scored as it is)
    are iterables of :class:`~wta_pruner.workbench.evaluation.TruthBatch`; ``counts``
    and ``direct_counts`` are the dicts their reader fills (``messages``,
    ``forecasts``, ``skipped_no_truth``). ``head``: None or a loaded
    :class:`~wta_pruner.pruner.em_head.EmHead`: every method again after
    rescoring. ``methods``: names of registered methods, all of them by default.
    ``source`` names the input in errors. ValueError for invalid settings or no
    forecast with ground truth.
    """
    check_settings(num_modes, nms_distance, miss_rate, sigma_m, merge_max_iterations,
                   merge_seeding)
    num_modes = int(num_modes)
    methods = registry.methods() if methods is None else tuple(map(registry.get, methods))
    rows = {method.label: _Row() for method in methods}
    if head is not None:
        rows.update({method.label + EM_SUFFIX: _Row() for method in methods})
    counts.update(agents=0, tracks=0, rescored=0, not_rescored=0)
    notices = []
    head_problems = {}
    rank_weights = {'before': [np.zeros(RANKS_SHOWN), 0], 'after': [np.zeros(RANKS_SHOWN), 0]}
    example = None
    groups_seen = set()
    seed_distance = nms_distance if merge_seeding == 'nms' else 0.0
    greedy = registry.get(registry.GREEDY).label
    merging = registry.get(registry.MERGE).label
    for batch in batches:
        positions, weights, covariances = batch.positions, batch.probabilities, batch.covariances
        current, headings, truth, valid = batch.current, batch.headings, batch.truth, batch.valid
        groups = batch.groups
        counts['agents'] += len(groups)
        groups_seen.update(groups.tolist())
        context = _context(batch, miss_rate, sigma_m)
        rescored_weights = None
        if head is not None:
            from wta_pruner.pruner.em_head import HeadError, rescore
            try:
                rescored_weights = rescore(head, positions, weights, current, headings,
                                           covariances, batch.agent_types)
            except HeadError as error:
                counts['not_rescored'] += len(groups)
                head_problems[str(error)] = head_problems.get(str(error), 0) + len(groups)
            else:
                counts['rescored'] += len(groups)
        rescored_flags = np.full(len(groups), rescored_weights is not None)
        normalised = normalize_probabilities(weights)
        _add_rank_weights(rank_weights['before'], normalised)
        if rescored_weights is not None:
            _add_rank_weights(rank_weights['after'], rescored_weights)
        min_fde = {}
        for method in methods:
            label = method.label
            distance = seed_distance if method.seeded else nms_distance
            for suffix, these in (('', weights), (EM_SUFFIX, rescored_weights)):
                if these is None:
                    continue
                kept = select(positions, these, covariances, method=method.name,
                              num_modes=num_modes, nms_distance=distance,
                              merge_max_iterations=merge_max_iterations)
                if suffix:  # as the node publishes them: after the head's calibration
                    from wta_pruner.pruner.em_head import calibrate_kept
                    kept = replace(kept, probabilities=calibrate_kept(
                        head.config, method.name, kept.probabilities))
                metrics = _metrics(kept, truth, valid, context)
                rows[label + suffix].add(metrics, groups,
                                         rescored_flags if not suffix else None)
                min_fde[label + suffix] = metrics['min_fde']
        # The example figure's agent: where the head (or merging) helps greedy most.
        better = greedy + EM_SUFFIX if rescored_weights is not None else merging
        if greedy in min_fde and better in min_fde:
            score = min_fde[greedy] - min_fde[better]
            if rescored_weights is not None:
                score = score + 1e-3 * np.abs(rescored_weights - normalised).sum(axis=1)
            example = _example_candidate(example, score, positions, normalised,
                                         rescored_weights, truth, valid, current, groups,
                                         batch.stamp_ns, headings)
    if counts['agents'] == 0:
        raise ValueError(f'no agent forecasts with a ground-truth future in '
                         f'{source} ({describe_counts(counts)})')
    counts['tracks'] = len(groups_seen)
    if head is not None:
        notices += em_row_notices(head_problems, counts)
        if counts['rescored'] == 0:
            for method in methods:
                rows.pop(method.label + EM_SUFFIX)
    if direct_batches is not None:
        _score_direct(direct_batches, direct_counts if direct_counts is not None else {},
                      num_modes, miss_rate, sigma_m, rows, counts, notices)
    settings = {
        'em_head': None if head is None else '<in memory>', 'num_modes': num_modes,
        'nms_distance_m': float(nms_distance), 'merge_seeding': merge_seeding,
        'merge_seed_distance_m': float(seed_distance),
        'merge_max_iterations': int(merge_max_iterations), 'miss_rate': miss_rate,
        'miss_rate_definition': MISS_RATE_DEFINITIONS[miss_rate], 'sigma_m': float(sigma_m)}
    return Collected(settings=settings, rows=rows, counts=counts, notices=notices,
                     rank_weights=rank_weights, example=example, head_problems=head_problems)


def _score_direct(batches, direct_counts: dict, num_modes, miss_rate, sigma_m, rows, counts,
                  notices) -> None:
    """Score the direct-M model's batches: every mode as it is, sorted, renormalised."""
    row = _Row()
    modes_seen = set()
    groups_seen = set()
    for batch in batches:
        num_input = batch.positions.shape[1]
        modes_seen.add(num_input)
        groups_seen.update(batch.groups.tolist())
        kept = select(batch.positions, batch.probabilities, batch.covariances,
                      method=registry.GREEDY, num_modes=num_input)
        row.add(_metrics(kept, batch.truth, batch.valid, _context(batch, miss_rate, sigma_m)),
                batch.groups)
    if not row.groups:
        raise ValueError('no agent forecasts with a ground-truth future in the direct-M '
                         'input')
    if modes_seen != {num_modes}:
        notices.append(f'--direct logs have {"/".join(map(str, sorted(modes_seen)))} modes, '
                       f'not M={num_modes}; scored as they are')
    rows['direct-' + '/'.join(map(str, sorted(modes_seen)))] = row
    counts['direct_agents'] = sum(len(g) for g in row.groups)
    counts['direct_tracks'] = len(groups_seen)
    counts['direct_skipped_no_truth'] = direct_counts.get('skipped_no_truth', 0)


def summarise(collected: Collected, num_resamples: int = 1000, seed: int = 0,
              level: float = 0.95) -> dict:
    """Return the JSON-ready result: settings, counts, notices and the table rows."""
    rows = []
    for label, row in collected.rows.items():
        columns, groups, _ = row.arrays()
        rows.append(table_row(columns, groups, label, num_resamples, seed, level))
        counts = np.concatenate(row.calibration) if row.calibration else np.zeros(
            (0, CALIBRATION_BINS, 3))
        ece, low, high = ece_ci(counts, groups, num_resamples, seed, level)
        rows[-1]['ece'] = {'mean': ece, 'low': low, 'high': high}
        rows[-1]['reliability'] = reliability(counts)
    add_changes(rows)
    settings = dict(collected.settings)
    settings.update({'bootstrap_resamples': int(num_resamples), 'bootstrap_seed': int(seed),
                     'ci_level': float(level), 'ci_unit': 'track'})
    # What the data cannot support, apart from what went wrong (notices).
    caveats = []
    tracks = collected.counts.get('tracks', 0)
    if tracks < FEW_TRACKS:
        caveats.append(f'only {tracks} tracks: the intervals are wide, and a difference '
                       'between rows says little')
    pairs = overlapping_rows(rows, 'brier_min_fde')
    if pairs:
        caveats.append(f'brier-minFDE intervals overlap for {len(pairs)} pair(s) of rows, '
                       'which these data cannot rank (intervals per row, not paired): '
                       + ', '.join(f'{a} ~ {b}' for a, b in pairs))
    return {'settings': settings, 'counts': dict(collected.counts),
            'notices': list(collected.notices), 'caveats': caveats, 'rows': rows}


# What a +EM row's ``change`` covers: every column of the table, and the median NLL.
CHANGE_KEYS = COLUMN_KEYS + ('ece', 'nll_median')


def add_changes(rows: list) -> None:
    """
    Give each +EM row a ``change`` against the row of its method without the head.

    {key: {'absolute': after - before, 'relative': (after - before) / |before| or None
    when before is 0 or not finite}} for every key of :data:`CHANGE_KEYS`.
    """
    by_name = {row['method']: row for row in rows}
    for row in rows:
        base = by_name.get(row['method'][:-len(EM_SUFFIX)]) if row['method'].endswith(
            EM_SUFFIX) else None
        if base is None:
            continue
        change = {}
        for key in CHANGE_KEYS:
            before, after = (r[key]['mean'] if isinstance(r[key], dict) else r[key]
                             for r in (base, row))
            difference = after - before
            relative = (difference / abs(before) if np.isfinite(before) and before != 0
                        else None)
            change[key] = {'absolute': difference, 'relative': relative}
        row['change'] = change


def overlapping_rows(rows: list, key: str) -> list:
    """Return the pairs of row names whose confidence intervals of ``key`` overlap."""
    spans = [(row['method'], row[key]['low'], row[key]['high']) for row in rows
             if key in row and np.isfinite(row[key]['low'])]
    return [(a, b) for index, (a, low_a, high_a) in enumerate(spans)
            for b, low_b, high_b in spans[index + 1:]
            if low_a <= high_b and low_b <= high_a]


def _mean(values) -> float:
    values = np.concatenate(values) if values else np.zeros(0)
    return float(np.mean(values)) if values.size else float('nan')


def wta_report_columns(batches: Iterable[TruthBatch], num_modes: int = 5,
                       nms_distance: float = 1.0) -> dict:
    """Return the per-agent columns :func:`wta_report` averages, of these batches."""
    rows = {name: {'min_ade': [], 'min_fde': [], 'brier_min_fde': [], 'miss': []}
            for name in ('oracle',) + registry.names()}
    redundant, mass = [], []
    agents = 0
    for batch in batches:
        positions, weights = batch.positions, batch.probabilities
        truth, valid = batch.truth, batch.valid
        agents += len(batch.agent_ids)
        results = {'oracle': (positions, normalize_probabilities(weights))}
        for method in registry.names():
            kept = select(positions, weights, method=method, num_modes=num_modes,
                          nms_distance=nms_distance)
            results[method] = (kept.positions, kept.probabilities)
        for name, (modes, probabilities) in results.items():
            metrics = evaluate(modes, probabilities, truth, valid)
            for metric in rows[name]:
                rows[name][metric].append(getattr(metrics, metric))
        diagnostics = wta_diagnostics(positions, weights, truth, valid)
        redundant.append(diagnostics['redundant_modes'])
        mass.append(diagnostics['mass_near_truth'])

    def joined(parts):
        return np.concatenate(parts) if parts else np.zeros(0)
    return {'agents': agents, 'redundant': joined(redundant), 'mass': joined(mass),
            'rows': {name: {metric: joined(parts) for metric, parts in values.items()}
                     for name, values in rows.items()}}


def wta_report_from_columns(parts: list, num_modes: int, nms_distance: float,
                            counts: Optional[dict] = None, source: str = 'the input') -> dict:
    """Return the :func:`wta_report` of the columns of several inputs, in their order."""
    if sum(part['agents'] for part in parts) == 0:
        raise ValueError(f'no agent forecasts with a ground-truth future in {source}'
                         + (f' ({describe_counts(counts)})' if counts is not None else ''))
    report = {'agents': sum(part['agents'] for part in parts), 'modes_kept': num_modes,
              'nms_distance_m': nms_distance,
              'redundant_modes_within_1m': _mean([part['redundant'] for part in parts]),
              'weight_mass_within_2m_of_truth': _mean([part['mass'] for part in parts])}
    for name in ('oracle',) + registry.names():
        report[name] = {('miss_rate' if k == 'miss' else k): _mean(
            [part['rows'][name][k] for part in parts])
            for k in ('min_ade', 'min_fde', 'brier_min_fde', 'miss')}
    return report


def spread(values) -> dict:
    """Return the mean, min and max of values over seeds, NaN-free."""
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if not values.size:
        return {'mean': float('nan'), 'min': float('nan'), 'max': float('nan')}
    return {'mean': float(values.mean()), 'min': float(values.min()),
            'max': float(values.max())}


def seed_spread(results_by_seed: dict, key: str = 'brier_min_fde') -> dict:
    """
    Spread over seeds of evaluation results {seed: {scene: summarise() result}}.

    Returns {method: {scene or 'average': {mean, min, max, ci_half_width}}}: the mean,
    min and max over seeds of each seed's mean (for 'average', of each seed's mean over
    scenes), beside the mean half-width of the per-seed bootstrap CI.
    """
    first = next(iter(results_by_seed.values()))
    scenes = list(first)
    methods = [row['method'] for row in first[scenes[0]]['rows']]
    table = {}
    for method in methods:
        cells, averages, widths = {}, [], []
        for scene in scenes:
            rows = [next(r for r in result[scene]['rows'] if r['method'] == method)[key]
                    for result in results_by_seed.values()]
            cells[scene] = spread([r['mean'] for r in rows])
            cells[scene]['ci_half_width'] = float(np.mean([(r['high'] - r['low']) / 2
                                                           for r in rows]))
            widths.append(cells[scene]['ci_half_width'])
        for result in results_by_seed.values():
            averages.append(np.mean([next(r for r in result[scene]['rows']
                                          if r['method'] == method)[key]['mean']
                                     for scene in scenes]))
        cells['average'] = spread(averages)
        cells['average']['ci_half_width'] = float(np.mean(widths))
        table[method] = cells
    return table


def average_ablation(by_scene: dict) -> dict:
    """Average one seed's ablation over scenes: {label: {method: {metric: mean}}}."""
    first = next(iter(by_scene.values()))
    return {label: {method: {metric: float(np.nanmean([
        scene[label][method][metric] for scene in by_scene.values()]))
        for metric in cells} for method, cells in rows.items()}
        for label, rows in first.items()}


def ablation_spread(averages_by_seed: dict) -> dict:
    """
    Spread over seeds of the ablation's scene averages {seed: {label: {method: {metric}}}}.

    Returns {label: {method: {metric: {mean, min, max}}}} for the labels, methods and
    metrics every seed has.
    """
    seeds = list(averages_by_seed.values())
    return {label: {method: {metric: spread([seed[label][method][metric] for seed in seeds])
                             for metric in cells
                             if all(metric in seed[label][method] for seed in seeds)}
                    for method, cells in rows.items()
                    if all(method in seed.get(label, {}) for seed in seeds)}
            for label, rows in seeds[0].items() if all(label in seed for seed in seeds)}


def seed_spread_wta(reports_by_seed: dict) -> dict:
    """Spread over seeds of WTA reports {seed: {scene: wta_report()}}: per scene and method."""
    first = next(iter(reports_by_seed.values()))
    methods = ('oracle',) + registry.names() + ('direct',)
    return {scene: {method: {metric: spread([reports[scene][method][metric]
                                             for reports in reports_by_seed.values()])
                             for metric in ('min_ade', 'min_fde')}
                    for method in methods if method in first[scene]}
            for scene in first}

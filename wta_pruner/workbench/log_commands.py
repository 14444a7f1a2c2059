"""
The workbench's work on logs: score the selections, fit the EM head, and their text.

:func:`evaluate_logs` scores every registered selection at M modes (and +EM, direct-M)
on logs with their own ground truth, each log read and reduced on the engine
(:mod:`wta_pruner.workbench.fleet`); :func:`fit_em_logs` fits and saves the EM head
for the methods it serves; :func:`format_evaluation` and :func:`format_validation`
are their tables. The ``evaluate`` and ``fit-em`` commands and the experiments call
them.
"""

import contextlib
import math
import os
import resource
import sys
from typing import Optional

from wta_pruner.pruner.methods import GREEDY, NMS
from wta_pruner.tooling.tables import format_candidates, format_table
from wta_pruner.workbench.em import DEFAULT_FOLDS
from wta_pruner.workbench.evaluation import describe_counts, TABLE_COLUMNS
from wta_pruner.workbench.fleet import distinct_logs, score_logs
from wta_pruner.workbench.scoring import check_settings, Collected, summarise

# Columns whose change a +EM row shows relative to its method's row (metres: %); the
# others (rates, NLL in nats, weights, ECE) show the difference.
RELATIVE_CHANGES = ('brier_min_fde', 'min_ade', 'min_fde')


def collect_logs(paths, head=None, direct_paths=None, num_modes: int = 5,
                 nms_distance: float = 1.0, miss_rate: str = 'argoverse', sigma_m: float = 1.0,
                 merge_max_iterations: int = 10, merge_seeding: str = 'nms',
                 methods=None) -> Collected:
    """
    Read the logs and score every selection per agent (:func:`score_batches`).

    Each log is read and scored alone on the active engine
    (:func:`wta_pruner.workbench.fleet.score_logs`): a log that cannot be read is skipped
    with its one-line error unless every one is.

    ``head``: None, a loaded :class:`~wta_pruner.pruner.em_head.EmHead` or a
    head folder. ValueError for invalid settings or logs without any forecast that has
    ground truth; :class:`wta_pruner.tooling.mcap_log.LogError` for unreadable logs.
    """
    paths = list(paths)
    direct_paths = list(direct_paths or [])
    if not paths:
        raise ValueError('give at least one log')
    check_settings(num_modes, nms_distance, miss_rate, sigma_m, merge_max_iterations,
                   merge_seeding)
    head_path = None
    if isinstance(head, (str, os.PathLike)):
        from wta_pruner.pruner.em_head import load_head
        head_path = os.fspath(head)
        head = load_head(head_path)
    collected, _ = score_logs(
        paths, head=head, direct_paths=direct_paths, num_modes=num_modes,
        nms_distance=nms_distance, miss_rate=miss_rate, sigma_m=sigma_m,
        merge_max_iterations=merge_max_iterations, merge_seeding=merge_seeding,
        methods=methods)
    # As read: a file named twice is one log (fleet.distinct_logs).
    collected.settings.update(logs=distinct_logs(paths)[0],
                              direct_logs=distinct_logs(direct_paths)[0],
                              em_head=head_path or collected.settings['em_head'])
    return collected


def evaluate_logs(paths, head=None, direct_paths=None, num_modes: int = 5,
                  nms_distance: float = 1.0, miss_rate: str = 'argoverse', sigma_m: float = 1.0,
                  merge_max_iterations: int = 10, merge_seeding: str = 'nms',
                  num_resamples: int = 1000, seed: int = 0, methods=None) -> dict:
    """
    Score greedy, NMS and merging (and +EM, direct-M) at M modes on logs; return the rows.

    ``head``: None, a loaded :class:`~wta_pruner.pruner.em_head.EmHead` or a head
    folder. ``direct_paths``: logs of a model trained for M modes. The result has
    ``rows`` (one dict per method: ``method``, ``agents``, ``tracks``, {mean, low, high}
    per column of :data:`wta_pruner.workbench.evaluation.COLUMN_KEYS`, ``nll_median``,
    ``nll_top1_median``), ``settings``, ``counts`` and ``notices``.
    """
    collected = collect_logs(paths, head=head, direct_paths=direct_paths, num_modes=num_modes,
                             nms_distance=nms_distance, miss_rate=miss_rate, sigma_m=sigma_m,
                             merge_max_iterations=merge_max_iterations,
                             merge_seeding=merge_seeding, methods=methods)
    return summarise(collected, num_resamples, seed)


def _number(value: float, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return '-'
    if abs(value) >= 1000.0:
        digits = min(digits, 1)
    return f'{value:.{digits}f}'


def format_cell(stats: dict) -> str:
    """Format {'mean', 'low', 'high'} as ``1.234 [1.10, 1.35]``."""
    return (f'{_number(stats["mean"], 3)} [{_number(stats["low"], 2)}, '
            f'{_number(stats["high"], 2)}]')


def format_change(change: dict, key: str) -> str:
    """Format one column's change of a +EM row: '-12.3%' or '+0.018'; '' without one."""
    if not change or key not in change:
        return ''
    cell = change[key]
    if key in RELATIVE_CHANGES and cell['relative'] is not None:
        return f'{100 * cell["relative"]:+.1f}%'
    value = cell['absolute']
    if value is None or not math.isfinite(value):
        return ''
    return f'{value:+.{1 if abs(value) >= 100 else 3}f}'


def format_evaluation(result: dict) -> str:
    """
    Format the table of :func:`evaluate_logs` with its settings underneath.

    Each +EM row shows beside every figure its change against its method's row without
    the head (:func:`format_change`), so a trade-off is visible at a glance.
    """
    settings, counts = result['settings'], result['counts']
    m = settings['num_modes']
    header = ['method', 'agents', 'tracks']
    for key, title in TABLE_COLUMNS:
        header.append(title.format(m=m))
        if key == 'nll':
            header.append(f'NLL top-{m} median')
    lines = []
    for row in result['rows']:
        line = [row['method'], str(row['agents']), str(row['tracks'])]
        change = row.get('change')

        def beside(text, key):
            extra = format_change(change, key)
            return f'{text} {extra}' if extra else text
        for key, _ in TABLE_COLUMNS:
            line.append(beside(format_cell(row[key]), key))
            if key == 'nll':
                line.append(beside(_number(row['nll_median'], 3), 'nll_median'))
        lines.append(line)
    out = [format_table(header, lines)]
    seeding = (f'NMS picks at {settings["nms_distance_m"]:g} m'
               if settings['merge_seeding'] == 'nms' else 'the top-M modes')
    level = round(100 * settings['ci_level'])
    out += [
        f'miss rate: {settings["miss_rate_definition"]}',
        f'NMS threshold {settings["nms_distance_m"]:g} m on final-point distance; merge '
        f'seeding {settings["merge_seeding"]} ({seeding}), at most '
        f'{settings["merge_max_iterations"]} iterations',
        f'NLL in nats per trajectory, from the forecast covariances (isotropic '
        f'{settings["sigma_m"]:g} m where none); mass: weight of the kept modes ending '
        f'within 2 m of the truth',
        f'{counts["agents"]} agent forecasts scored on {counts["tracks"]} tracks from '
        f'{counts["logs"]} log(s); read {describe_counts(counts)}; '
        f'[{level} % bootstrap CI over tracks, {settings["bootstrap_resamples"]} resamples, '
        f'seed {settings["bootstrap_seed"]}]',
    ]
    if settings.get('em_head'):
        out.append(f'EM head {settings["em_head"]}: rescored {counts["rescored"]} of '
                   f'{counts["agents"]} agent forecasts; beside each +EM figure its change '
                   f'against the row without the head (% for metres, else the difference)')
    if 'direct_agents' in counts:
        out.append(f'direct: {counts["direct_agents"]} agent forecasts on '
                   f'{counts["direct_tracks"]} tracks from {len(settings["direct_logs"])} '
                   f'log(s)')
    out += [f'note: {notice}' for notice in result['notices'] + result.get('caveats', [])]
    return '\n'.join(out)


DEFAULT_METHODS = (GREEDY, NMS)  # what a head is for: rescoring, then picking


def fit_em_logs(logs, out_dir: str, modes: int = 5, nms_distance: float = 1.0,
                sigma: float = 1.0, temperatures=None, val_fraction: float = 0.2,
                hidden=(64,), epochs: int = 30, seed: int = 0, out=sys.stdout,
                methods=DEFAULT_METHODS, feature_sets=('all',),
                targets=('posterior', 'clustered'), objective: str = None,
                tolerance: float = None, calibrate: bool = True,
                shards: Optional[str] = None, memory_mb: Optional[float] = None,
                folds: int = DEFAULT_FOLDS) -> dict:
    """
    Fit the head on ``logs`` for ``methods``, save it to ``out_dir``; return its record.

    ``objective`` and ``tolerance``: None for the guarded choice at the default tolerance.
    Each log is reduced to shards on the active engine (in ``shards``, default a
    temporary folder), and the fit reads the training and validation sets ``memory_mb``
    at a time (default :data:`~wta_pruner.workbench.fleet.DEFAULT_FIT_MEMORY_MB`).
    With ``folds`` > 1 the head is chosen by the guard on out-of-fold figures over every
    track (:func:`~wta_pruner.workbench.em_fit.cross_validated_table`); 1: on the
    validation split alone.
    """
    from wta_pruner.pruner.em_head import describe_objective, GUARDED, HeadConfig, save_head
    from wta_pruner.tooling.mcap_log import LogError
    from wta_pruner.workbench.em import DEFAULT_TEMPERATURES, DEFAULT_TOLERANCE
    from wta_pruner.workbench.em_fit import (cross_validated_table, fit_head,
                                             parse_feature_set, split_by_track)
    import numpy as np
    from wta_pruner.workbench.evaluation import describe_counts
    from wta_pruner.workbench import engine as engines
    from wta_pruner.workbench.fleet import DEFAULT_FIT_MEMORY_MB, head_shards_of_logs
    temperatures = DEFAULT_TEMPERATURES if temperatures is None else temperatures
    objective = GUARDED if objective is None else objective
    tolerance = DEFAULT_TOLERANCE if tolerance is None else tolerance
    memory_mb = DEFAULT_FIT_MEMORY_MB if memory_mb is None else memory_mb
    counts = {}
    with contextlib.ExitStack() as stack:
        try:  # each log reduced on the engine
            data, left_out = stack.enter_context(
                head_shards_of_logs(logs, counts, shards, memory_mb))
        except ValueError:
            named = ', '.join(logs) if len(logs) <= 3 else f'{len(logs)} logs'
            raise LogError(f'no forecasts with ground truth in {named} '
                           f'({describe_counts(counts)})') from None
        train, val = split_by_track(data, val_fraction, seed)
        training_forecasts = len(data)
        num_modes, num_steps = data.shape
        held = 'in memory' if max(len(train), len(val)) <= data.chunk_rows else \
            f'{data.chunk_rows} at a time (--memory {memory_mb:g} MB)'
        print(f'fitting the EM head on {len(train)} forecasts, validating on {len(val)} '
              f'(K={num_modes}, T={num_steps}; {left_out} of another K, T or time step '
              f'left out; read {describe_counts(counts)}; forecasts {held})', file=out)
        hidden = [hidden] if isinstance(hidden, int) else list(hidden)
        config = HeadConfig(num_modes=num_modes, num_steps=num_steps, step_s=data.step_s,
                            hidden=hidden[0], sigma_m=sigma)
        options = {'temperatures': temperatures, 'epochs': epochs,
                   'feature_sets': [parse_feature_set(f) for f in feature_sets],
                   'hidden_sizes': hidden, 'targets': targets,
                   'scratch': shards or engines.active().scratch}
        choice_table = None
        folds = min(folds, len(np.unique(data.groups)))  # a fold holds a track at least
        if folds > 1:
            print(f'choosing out of fold: the candidates trained {folds} times, each fold '
                  f'of tracks scored by the candidates trained on the others', file=out)
            choice_table = cross_validated_table(
                data, config, folds, seed, list(methods), modes, nms_distance, objective,
                tolerance, progress=sys.stderr, **options)
        head, report = fit_head(train, val, config, seed=seed, selection_modes=modes,
                                nms_distance=nms_distance, methods=list(methods),
                                objective=objective, tolerance=tolerance, calibrate=calibrate,
                                choice_table=choice_table, **options)
    save_head(head, out_dir)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f'fit-em: the fit of {training_forecasts} forecasts peaked at {peak:.0f} MiB in this '
          'process', file=sys.stderr)
    training = head.config.training
    where = (f'out of fold ({folds} folds, {len(data)} forecasts)' if folds > 1 else
             f'on validation ({len(val)} forecasts)')
    print(f'figures of the kept {modes} modes per candidate {where} (NMS '
          f'{nms_distance:g} m; brier: brier-minFDE_{modes}, NLL: top-{modes} NLL, nats; '
          f"bound: the guard's 95 % upper bound of the change against no head):", file=out)
    print(format_candidates(training['candidates'], methods, report.chosen), file=out)
    print(f'chosen ({describe_objective(training)}): {report.chosen}; '
          f'{report.seconds:.0f} s; saved {out_dir}', file=out)
    print(format_validation(training['validation']), file=out)
    print(describe_choice(training, modes, where), file=out)
    return training


def describe_choice(training: dict, modes: int, where: str = 'on validation') -> str:
    """
    Say in one sentence what the chosen head does to the kept set (``where`` it was chosen).

    The change of each guarded figure per method with its 95 % interval over tracks, from
    the candidate table; or, when no candidate qualified, that the saved head is the
    identity and which figure refused the candidate with the best brier-minFDE_M.
    """
    table, chosen = training['candidates'], training['chosen']
    methods = training['validated_for']['methods']
    if chosen == 'identity':
        if len(table) < 2:
            return 'result: no candidate was trained; the saved head is the identity'
        trained = [row for row in table[1:]
                   if not row.get('verdict', '').startswith('untrained')] or table[1:]
        best = min(trained, key=lambda row: sum(row['brier_min_fde'][m] for m in methods))
        return (f'result: no candidate qualified for {", ".join(methods)} {where}, so the '
                f'saved head is the identity (the weights as they are, before its '
                f'calibration); the best by brier-minFDE_{modes}, {best["name"]}, was '
                f'{best.get("verdict", "refused")}')
    row = next(r for r in table if r['name'] == chosen)
    parts = []
    for method in methods:
        cells = []
        for metric, title in (('brier_min_fde', f'brier-minFDE_{modes}'),
                              ('min_fde', f'minFDE_{modes}'), ('nll', f'top-{modes} NLL')):
            before, after = table[0][metric][method], row[metric][method]
            low, high = row.get('change', {}).get(metric, {}).get(method, (None, None))
            interval = '' if low is None else f' [{low:+.3g}, {high:+.3g}]'
            cells.append(f'{title} {before:.3f} -> {after:.3f} ({after - before:+.3g}'
                         f'{interval})')
        parts.append(f'{method}: ' + ', '.join(cells))
    return (f'result: {where}, the head ({chosen}) changes the kept set of '
            + '; '.join(parts) + ' (change [95 % interval over tracks])')


def format_validation(validation: dict) -> str:
    """One line per method: no head -> head -> as served, and the calibration."""
    lines = []
    for method, figures in validation.items():
        def cell(metric, spec):
            values = [figures.get(f'{metric}_{when}') for when in ('before', 'head', 'after')]
            return '/'.join('-' if v is None else f'{v:{spec}}' for v in values)
        lines.append(f'  {method}: brier {cell("brier_min_fde", ".3f")}, minFDE '
                     f'{cell("min_fde", ".3f")}, NLL {cell("nll", ".2f")}, ECE '
                     f'{cell("ece", ".3f")} (no head/head/served), calibration temperature '
                     f'{figures.get("temperature", 1.0):.3g}')
    return 'validation:\n' + '\n'.join(lines)

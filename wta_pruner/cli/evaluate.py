"""
The ``evaluate`` command: the paper's table of M-mode selections, scored on logs.

``wta_pruner evaluate LOG... [--em-head HEAD] [--direct LOG...]`` reads forecast logs
that carry their own ground truth (the ``AgentStateArray`` track topic), reduces every
agent's K modes to M by greedy top-M, NMS and merging, and, with an EM head, does the
same after rescoring the K weights with it; ``--direct`` adds a model trained for M
modes, its modes as they are. Each row gives brier-minFDE_M, minADE_M, minFDE_M, the
miss rate, the NLL of the truth under the kept modes' GMM (mean and median) and under
the top-1 mode, and the weight within the miss threshold, with 95 % bootstrap CIs over
tracks (:mod:`wta_pruner.workbench.evaluation`).

Choices this command makes:

- An agent forecast with no valid future step in the tracks is skipped (and counted).
- Track ids are per log: the same agent id in two logs is two tracks.
- Speed (Waymo scaling): the distance from the track position one forecast step
  before the forecast stamp to the forecast's current position, over that step; when
  the track has no observation then, the distance to the first valid future position
  over its time. Heading (Waymo frame): the ground-truth heading at the evaluated
  step, from the last two valid points of [current, truth...]; the forecast's
  current heading when they are less than 0.1 m apart.
- Merge seeding ``nms`` seeds merging with the NMS picks at the NMS threshold (as
  :func:`wta_pruner.pruner.selection.select` does); ``greedy`` with the top-M modes (NMS
  at 0 m).
- EM rows cover the agents the head could rescore; a head that does not fit a batch's
  K or T leaves those agents out of the EM rows and the count is reported.
"""

from dataclasses import dataclass, field
import json
import math
import os
import sys
from typing import Optional

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.methods import select
from wta_pruner.pruner.weights import normalize_probabilities
from wta_pruner.ros.log_data import logs_with_truth
from wta_pruner.workbench.evaluation import (agent_metrics, check_miss_rate, COLUMN_KEYS, COLUMNS,
                                             MISS_RATE_DEFINITIONS, MISS_RATES, table_row,
                                             truth_headings)

MERGE_SEEDINGS = ('nms', 'greedy')
EM_SUFFIX = '+EM'
RANKS_SHOWN = 10


@dataclass
class _Row:
    """Per-agent columns of one table row, gathered batch by batch."""

    columns: dict = field(default_factory=lambda: {key: [] for key in COLUMN_KEYS})
    groups: list = field(default_factory=list)
    rescored: list = field(default_factory=list)  # for base rows: agent rescored by the head

    def add(self, metrics: dict, groups, rescored=None) -> None:
        """Append one batch."""
        for key in COLUMN_KEYS:
            self.columns[key].append(metrics[key])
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


def _check_settings(paths, num_modes, nms_distance, miss_rate, sigma_m, merge_max_iterations,
                    merge_seeding) -> None:
    if not paths:
        raise ValueError('give at least one log')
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
    return agent_metrics(selection.positions, selection.probabilities, selection.covariances,
                         truth, valid, **context)


def _example_candidate(example: Optional[dict], score: np.ndarray, positions, weights,
                       rescored_weights, truth, valid, current, groups, stamp_ns) -> dict:
    """Keep the agent with the highest ``score`` seen so far, for the example figure."""
    best = int(np.argmax(score))
    if example is not None and not score[best] > example['score']:
        return example
    return {'score': float(score[best]), 'track': str(groups[best]), 'stamp_ns': int(stamp_ns),
            'positions': positions[best], 'weights': weights[best],
            'rescored': None if rescored_weights is None else rescored_weights[best],
            'truth': truth[best][valid[best]], 'current': current[best]}


def collect_logs(paths, head=None, direct_paths=None, num_modes: int = 5,
                 nms_distance: float = 1.0, miss_rate: str = 'argoverse', sigma_m: float = 1.0,
                 merge_max_iterations: int = 10, merge_seeding: str = 'nms',
                 methods=None) -> Collected:
    """
    Read the logs and score every selection per agent; see :func:`evaluate_logs`.

    ``methods``: names of registered selection methods, all of them by default.

    ValueError for invalid settings or logs without any forecast that has ground truth;
    :class:`wta_pruner.ros.mcap_log.LogError` for unreadable logs.
    """
    paths = list(paths)
    direct_paths = list(direct_paths or [])
    _check_settings(paths, num_modes, nms_distance, miss_rate, sigma_m, merge_max_iterations,
                    merge_seeding)
    num_modes = int(num_modes)
    head_path = None
    if isinstance(head, (str, os.PathLike)):
        from wta_pruner.pruner.em_head import load_head
        head_path = os.fspath(head)
        head = load_head(head_path)
    methods = registry.methods() if methods is None else tuple(map(registry.get, methods))
    rows = {method.label: _Row() for method in methods}
    if head is not None:
        rows.update({method.label + EM_SUFFIX: _Row() for method in methods})
    counts = {'logs': len(paths), 'messages': 0, 'forecasts': 0, 'skipped_no_truth': 0,
              'agents': 0, 'tracks': 0, 'rescored': 0, 'not_rescored': 0}
    notices = []
    head_problems = {}
    rank_weights = {'before': [np.zeros(RANKS_SHOWN), 0], 'after': [np.zeros(RANKS_SHOWN), 0]}
    example = None
    groups_seen = set()
    seed_distance = nms_distance if merge_seeding == 'nms' else 0.0
    greedy = registry.get(registry.GREEDY).label
    merging = registry.get(registry.MERGE).label
    for batch in logs_with_truth(paths, counts=counts):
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
                rescored_weights = rescore(head, positions, weights, current, headings)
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
                                         batch.stamp_ns)
    if counts['agents'] == 0:
        raise ValueError(f'no agent forecasts with a ground-truth future in '
                         f'{", ".join(paths)} ({counts["messages"]} forecast messages, '
                         f'{counts["forecasts"]} agent forecasts)')
    counts['tracks'] = len(groups_seen)
    if head is not None:
        for problem, number in head_problems.items():
            notices.append(f'EM head does not fit {number} agent forecasts ({problem}); '
                           f'they are left out of the +EM rows')
        if counts['rescored'] == 0:
            notices.append('EM head could rescore no agent: no +EM rows')
            for method in methods:
                rows.pop(method.label + EM_SUFFIX)
        elif counts['not_rescored']:
            notices.append(f'+EM rows cover {counts["rescored"]} of {counts["agents"]} agents')
    if direct_paths:
        _collect_direct(direct_paths, num_modes, miss_rate, sigma_m, rows, counts, notices)
    settings = {'logs': paths, 'direct_logs': direct_paths, 'em_head': head_path or (
        None if head is None else '<in memory>'), 'num_modes': num_modes,
        'nms_distance_m': float(nms_distance), 'merge_seeding': merge_seeding,
        'merge_seed_distance_m': float(seed_distance),
        'merge_max_iterations': int(merge_max_iterations), 'miss_rate': miss_rate,
        'miss_rate_definition': MISS_RATE_DEFINITIONS[miss_rate], 'sigma_m': float(sigma_m)}
    return Collected(settings=settings, rows=rows, counts=counts, notices=notices,
                     rank_weights=rank_weights, example=example)


def _collect_direct(paths, num_modes, miss_rate, sigma_m, rows, counts, notices) -> None:
    """Score the direct-M model's logs: every mode as it is, sorted, renormalised."""
    row = _Row()
    direct_counts = {'messages': 0, 'forecasts': 0, 'skipped_no_truth': 0}
    modes_seen = set()
    groups_seen = set()
    for batch in logs_with_truth(paths, counts=direct_counts, prefix='direct'):
        num_input = batch.positions.shape[1]
        modes_seen.add(num_input)
        groups_seen.update(batch.groups.tolist())
        kept = select(batch.positions, batch.probabilities, batch.covariances,
                      method=registry.GREEDY, num_modes=num_input)
        row.add(_metrics(kept, batch.truth, batch.valid, _context(batch, miss_rate, sigma_m)),
                batch.groups)
    if not row.groups:
        raise ValueError(f'no agent forecasts with a ground-truth future in the --direct logs '
                         f'{", ".join(paths)}')
    if modes_seen != {num_modes}:
        notices.append(f'--direct logs have {"/".join(map(str, sorted(modes_seen)))} modes, '
                       f'not M={num_modes}; scored as they are')
    rows['direct-' + '/'.join(map(str, sorted(modes_seen)))] = row
    counts['direct_agents'] = sum(len(g) for g in row.groups)
    counts['direct_tracks'] = len(groups_seen)
    counts['direct_skipped_no_truth'] = direct_counts['skipped_no_truth']


def summarise(collected: Collected, num_resamples: int = 1000, seed: int = 0,
              level: float = 0.95) -> dict:
    """Return the JSON-ready result: settings, counts, notices and the table rows."""
    rows = []
    for label, row in collected.rows.items():
        columns, groups, _ = row.arrays()
        rows.append(table_row(columns, groups, label, num_resamples, seed, level))
    settings = dict(collected.settings)
    settings.update({'bootstrap_resamples': int(num_resamples), 'bootstrap_seed': int(seed),
                     'ci_level': float(level), 'ci_unit': 'track'})
    return {'settings': settings, 'counts': dict(collected.counts),
            'notices': list(collected.notices), 'rows': rows}


def evaluate_logs(paths, head=None, direct_paths=None, num_modes: int = 5,
                  nms_distance: float = 1.0, miss_rate: str = 'argoverse', sigma_m: float = 1.0,
                  merge_max_iterations: int = 10, merge_seeding: str = 'nms',
                  num_resamples: int = 1000, seed: int = 0, methods=None) -> dict:
    """
    Score greedy, NMS and merging (and +EM, direct-M) at M modes on logs; return the rows.

    ``head``: None, a loaded :class:`~wta_pruner.pruner.em_head.ProbabilityHead` or a head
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


def format_evaluation(result: dict) -> str:
    """Format the table of :func:`evaluate_logs` with its settings underneath."""
    settings, counts = result['settings'], result['counts']
    m = settings['num_modes']
    header = ['method', 'agents', 'tracks']
    for key, title in COLUMNS:
        header.append(title.format(m=m))
        if key == 'nll':
            header.append(f'NLL top-{m} median')
    lines = []
    for row in result['rows']:
        line = [row['method'], str(row['agents']), str(row['tracks'])]
        for key, _ in COLUMNS:
            line.append(format_cell(row[key]))
            if key == 'nll':
                line.append(_number(row['nll_median'], 3))
        lines.append(line)
    widths = [max(len(text) for text in column) for column in zip(header, *lines)]

    def join(cells):
        return '  '.join(c.ljust(w) if i == 0 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths)))
    out = [join(header), '  '.join('-' * w for w in widths)] + [join(line) for line in lines]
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
        f'{counts["agents"]} agent forecasts on {counts["tracks"]} tracks from '
        f'{counts["logs"]} log(s), {counts["messages"]} messages; '
        f'{counts["skipped_no_truth"]} forecasts without a ground-truth future skipped'
        + (f', {counts["skipped_invalid"]} invalid ones (the node would reject them)'
           if counts.get('skipped_invalid') else '') + '; '
        f'[{level} % bootstrap CI over tracks, {settings["bootstrap_resamples"]} resamples, '
        f'seed {settings["bootstrap_seed"]}]',
    ]
    if settings.get('em_head'):
        out.append(f'EM head {settings["em_head"]}: rescored {counts["rescored"]} of '
                   f'{counts["agents"]} agent forecasts')
    if 'direct_agents' in counts:
        out.append(f'direct: {counts["direct_agents"]} agent forecasts on '
                   f'{counts["direct_tracks"]} tracks from {len(settings["direct_logs"])} '
                   f'log(s)')
    out += [f'note: {notice}' for notice in result['notices']]
    return '\n'.join(out)


def json_ready(value):
    """Replace non-finite floats by None, recursively, for JSON."""
    if isinstance(value, dict):
        return {key: json_ready(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_figures(collected: Collected, directory: str) -> list:
    """
    Write the Figure 4-style PNGs into ``directory``; return their paths.

    (a) ``minfde_cdf.png``: the minFDE_M CDF of greedy and NMS, before and (with a head)
    after the EM step, over the agents the head rescored; (b) ``weight_by_rank.png``:
    the mean weight of the top-10 of the K modes by rank, before and after; (c)
    ``example_agent.png``: one agent's K modes shaded by weight, before and after.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    m = collected.settings['num_modes']
    has_em = any(label.endswith(EM_SUFFIX) for label in collected.rows)
    paths = []

    figure, axes = plt.subplots(1, 2, figsize=(9.0, 3.8), sharey=True)
    for ax, label in zip(axes, (registry.get(registry.GREEDY).label,
                                registry.get(registry.NMS).label)):
        if label not in collected.rows:
            continue
        columns, _, rescored = collected.rows[label].arrays()
        before = columns['min_fde']
        if has_em:
            before = before[rescored]
        curves = [(f'{label}', before, '-')]
        if has_em:
            after, _, _ = collected.rows[label + EM_SUFFIX].arrays()
            curves.append((f'{label}+EM', after['min_fde'], '--'))
        for name, values, style in curves:
            values = np.sort(values[np.isfinite(values)])
            ax.plot(values, np.arange(1, values.size + 1) / max(values.size, 1), style,
                    label=f'{name} (mean {values.mean():.2f} m)' if values.size else name)
        ax.axvline(2.0, color='0.6', lw=0.8)
        ax.set_xlabel(f'minFDE_{m} (m)')
        ax.set_title(label)
        ax.legend(fontsize=8, loc='lower right')
    axes[0].set_ylabel('fraction of agents')
    figure.suptitle(f'(a) minFDE_{m} distribution' + (' before / after EM' if has_em else ''),
                    fontsize=10)
    figure.tight_layout()
    paths.append(os.path.join(directory, 'minfde_cdf.png'))
    figure.savefig(paths[-1], dpi=90)
    plt.close(figure)

    figure, ax = plt.subplots(figsize=(5.5, 3.6))
    ranks = np.arange(1, RANKS_SHOWN + 1)
    parts = [('before', -0.2, 'original weights')] + (
        [('after', 0.2, 'EM head')] if has_em and collected.rank_weights['after'][1] else [])
    for key, offset, name in parts:
        total, count = collected.rank_weights[key]
        ax.bar(ranks + (offset if len(parts) > 1 else 0.0), total / max(count, 1),
               width=0.4 if len(parts) > 1 else 0.7, label=f'{name} ({count} agents)')
    ax.set_xticks(ranks)
    ax.set_xlabel('rank of the mode by weight')
    ax.set_ylabel('mean weight')
    ax.set_title('(b) weight concentration of the top-10 modes', fontsize=10)
    ax.legend(fontsize=8)
    figure.tight_layout()
    paths.append(os.path.join(directory, 'weight_by_rank.png'))
    figure.savefig(paths[-1], dpi=90)
    plt.close(figure)

    example = collected.example
    if example is not None:
        panels = [('original weights', example['weights'])]
        if example['rescored'] is not None:
            panels.append(('after the EM head', example['rescored']))
        figure, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.4),
                                    squeeze=False)
        cmap = plt.get_cmap('viridis')
        for ax, (name, weights) in zip(axes[0], panels):
            shade = weights / max(float(weights.max()), 1e-12)
            for index in np.argsort(weights):  # the heaviest modes drawn last, on top
                mode = example['positions'][index]
                ax.plot(mode[:, 0], mode[:, 1], color=cmap(shade[index]),
                        alpha=0.2 + 0.8 * shade[index], lw=0.6 + 2.4 * shade[index])
            ax.plot(example['truth'][:, 0], example['truth'][:, 1], 'k--', lw=1.5,
                    label='ground truth')
            ax.plot(*example['current'], 'ko', ms=4)
            ax.set_aspect('equal', adjustable='datalim')
            ax.set_title(f'{name}: top weight {weights.max():.3f}', fontsize=9)
            ax.legend(fontsize=8, loc='best')
        figure.suptitle(f'(c) track {example["track"]} at t = {example["stamp_ns"] * 1e-9:.1f} s: '
                        f'{example["positions"].shape[0]} modes, brighter = heavier',
                        fontsize=9)
        figure.tight_layout()
        paths.append(os.path.join(directory, 'example_agent.png'))
        figure.savefig(paths[-1], dpi=90)
        plt.close(figure)
    return paths


def run_evaluate(args, out=None) -> dict:
    """Run ``wta_pruner evaluate``: print the table, write --json and --figures."""
    out = sys.stdout if out is None else out
    collected = collect_logs(args.logs, head=args.em_head, direct_paths=args.direct,
                             num_modes=args.modes, nms_distance=args.nms_distance,
                             miss_rate=args.miss_rate, sigma_m=args.sigma,
                             merge_max_iterations=args.merge_iterations,
                             merge_seeding=args.merge_seeding, methods=args.methods)
    result = summarise(collected, args.bootstrap, args.seed)
    if args.figures:
        result['figures'] = write_figures(collected, args.figures)
    print(format_evaluation(result), file=out)
    if args.figures:
        print(f'figures: {", ".join(result["figures"])}', file=out)
    if args.json:
        directory = os.path.dirname(os.path.abspath(args.json))
        os.makedirs(directory, exist_ok=True)
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump(json_ready(result), stream, indent=2)
    return result


def add_evaluate_command(sub) -> None:
    """Register ``evaluate`` on the ``wta_pruner`` subcommand parser ``sub``."""
    parser = sub.add_parser(
        'evaluate', help=f'score {" / ".join(m.label for m in registry.methods())} (and +EM, '
        'direct-M) on logs',
        description='The table of the paper from logs with ground truth: brier-minFDE, minADE, '
        'minFDE, miss rate, NLL (top-M, top-1) and the weight within 2 m of the truth, '
        'with bootstrap CIs over tracks.')
    parser.add_argument('logs', nargs='+', metavar='LOG',
                        help='MCAP logs with K-mode forecasts and a track topic')
    parser.add_argument('--em-head', metavar='HEAD', help='EM probability head folder')
    parser.add_argument('--direct', nargs='+', metavar='LOG',
                        help='logs of a model trained for M modes (scored as they are)')
    parser.add_argument('--modes', type=int, default=5, help='M, modes kept per agent')
    parser.add_argument('--methods', nargs='+', choices=registry.names(),
                        help='selection methods to score (default: all)')
    parser.add_argument('--nms-distance', type=float, default=1.0,
                        help='NMS threshold on final-point distance, metres')
    parser.add_argument('--merge-seeding', choices=MERGE_SEEDINGS, default='nms',
                        help='merge seeds: the NMS picks or the top-M modes')
    parser.add_argument('--merge-iterations', type=int, default=10,
                        help='at most this many merge iterations')
    parser.add_argument('--miss-rate', choices=MISS_RATES, default='argoverse',
                        help='miss-rate definition')
    parser.add_argument('--sigma', type=float, default=1.0,
                        help='isotropic sigma (m) for forecasts without covariances')
    parser.add_argument('--bootstrap', type=int, default=1000, help='bootstrap resamples')
    parser.add_argument('--seed', type=int, default=0, help='bootstrap seed')
    parser.add_argument('--json', metavar='OUT', help='also write everything as JSON')
    parser.add_argument('--figures', metavar='DIR', help='write Figure 4-style PNGs here')
    parser.set_defaults(func=run_evaluate)

"""
The ``evaluate`` command: the paper's table of M-mode selections, scored on logs.

``wta_pruner evaluate LOG... [--em-head HEAD] [--direct LOG...]`` reads forecast logs
that carry their own ground truth (the ``AgentStateArray`` track topic,
:func:`wta_pruner.tooling.log_data.logs_with_truth`), scores every registered selection
method at M modes, and with an EM head again after rescoring
(:func:`wta_pruner.workbench.scoring.score_batches`); ``--direct`` adds a model trained
for M modes, its modes as they are. Each row gives brier-minFDE_M, minADE_M, minFDE_M,
the miss rate, the NLL of the truth under the kept modes' GMM (mean and median) and
under the top-1 mode, and the weight within the miss threshold, with 95 % bootstrap
CIs over tracks. Track ids are per log: the same agent id in two logs is two tracks.
This module formats: the table, the JSON and the figures.
"""

import json
import math
import os
import sys

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.tooling.tables import format_table
from wta_pruner.workbench.engine import add_engine_options
from wta_pruner.workbench.evaluation import (describe_counts, expected_calibration_error,
                                             MISS_RATES, reliability, TABLE_COLUMNS)
from wta_pruner.workbench.fleet import last_summary, on_engine, score_logs
from wta_pruner.workbench.scoring import (check_settings, Collected, EM_SUFFIX, MERGE_SEEDINGS,
                                          RANKS_SHOWN, summarise)

ASPECT_LIMIT = 4.0  # the example figure keeps equal axes up to this extent ratio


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
    collected.settings.update(logs=paths, direct_logs=direct_paths,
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


# Columns whose change a +EM row shows relative to its method's row (metres: %); the
# others (rates, NLL in nats, weights, ECE) show the difference.
RELATIVE_CHANGES = ('brier_min_fde', 'min_ade', 'min_fde')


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
    ``example_agent.png``: one agent's K modes shaded by weight, before and after, in
    its own frame; (d) ``reliability.png``: per method, the hit rate of the kept modes
    against their probability, per bin, before and after (with the ECE).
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
        # In the agent's frame (x along its heading): at vehicle speeds the modes spread
        # over metres across and a hundred metres along, which equal axes would flatten.
        modes, truth = (to_agent_frame(points, example['current'], example['heading'])
                        for points in (example['positions'], example['truth']))
        along, across = np.ptp(modes[..., 0]), np.ptp(modes[..., 1])
        for ax, (name, weights) in zip(axes[0], panels):
            shade = weights / max(float(weights.max()), 1e-12)
            for index in np.argsort(weights):  # the heaviest modes drawn last, on top
                mode = modes[index]
                ax.plot(mode[:, 0], mode[:, 1], color=cmap(shade[index]),
                        alpha=0.2 + 0.8 * shade[index], lw=0.6 + 2.4 * shade[index])
            ax.plot(truth[:, 0], truth[:, 1], 'k--', lw=1.5, label='ground truth')
            ax.plot(0.0, 0.0, 'ko', ms=4)
            if max(along, across) <= ASPECT_LIMIT * max(min(along, across), 1e-3):
                ax.set_aspect('equal', adjustable='datalim')
            ax.set_xlabel('along the heading (m)')
            ax.set_ylabel('across (m)' + ('' if ax.get_aspect() == 1.0 else
                                          ', stretched'))
            ax.set_title(f'{name}: top weight {weights.max():.3f}', fontsize=9)
            ax.legend(fontsize=8, loc='best')
        figure.suptitle(f'(c) track {example["track"]} at t = {example["stamp_ns"] * 1e-9:.1f} s: '
                        f'{example["positions"].shape[0]} modes, brighter = heavier',
                        fontsize=9)
        figure.tight_layout()
        paths.append(os.path.join(directory, 'example_agent.png'))
        figure.savefig(paths[-1], dpi=90)
        plt.close(figure)

    panels = [label for label in collected.rows if not label.endswith(EM_SUFFIX)
              and not label.startswith('direct')]
    figure, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.6),
                                squeeze=False, sharey=True)
    for ax, label in zip(axes[0], panels):
        for name, style in ((label, 'o-'), (label + EM_SUFFIX, 's--')):
            if name not in collected.rows or not collected.rows[name].calibration:
                continue
            counts = np.concatenate(collected.rows[name].calibration)
            table = reliability(counts)
            ax.plot(table['mean_probability'], table['hit_rate'], style, ms=4,
                    label=f'{name} (ECE {expected_calibration_error(counts):.3f})')
        ax.plot([0, 1], [0, 1], color='0.6', lw=0.8)
        ax.set_xlabel('mode probability (bin mean)')
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7, loc='upper left')
    axes[0][0].set_ylabel('how often it is the closest kept mode')
    figure.suptitle(f"(d) reliability of the kept modes' probabilities, M = {m}",
                    fontsize=10)
    figure.tight_layout()
    paths.append(os.path.join(directory, 'reliability.png'))
    figure.savefig(paths[-1], dpi=90)
    plt.close(figure)
    return paths


def to_agent_frame(points: np.ndarray, origin, heading: float) -> np.ndarray:
    """Rotate world points (..., 2) into the frame at ``origin`` with x along ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    shifted = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    return np.stack([c * shifted[..., 0] + s * shifted[..., 1],
                     -s * shifted[..., 0] + c * shifted[..., 1]], axis=-1)


def run_evaluate(args, out=None) -> dict:
    """Run ``wta_pruner evaluate``: print the table, write --json and --figures."""
    out = sys.stdout if out is None else out
    collected = collect_logs(args.logs, head=args.em_head, direct_paths=args.direct,
                             num_modes=args.modes, nms_distance=args.nms_distance,
                             miss_rate=args.miss_rate, sigma_m=args.sigma,
                             merge_max_iterations=args.merge_iterations,
                             merge_seeding=args.merge_seeding, methods=args.methods)
    result = summarise(collected, args.bootstrap, args.seed)
    result['fleet'] = last_summary()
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
                        help='MCAP logs with K-mode forecasts and a track topic, folders '
                             'of them or manifests (one path per line)')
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
    add_engine_options(parser)
    parser.set_defaults(func=on_engine(run_evaluate))

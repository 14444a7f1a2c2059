"""
The ``evaluate`` command: the paper's table of M-mode selections, scored on logs.

``wta_pruner evaluate LOG... [--em-head HEAD] [--direct LOG...]`` reads forecast logs
that carry their own ground truth (the ``AgentStateArray`` track topic,
:func:`wta_pruner.workbench.log_truth.logs_with_truth`), scores every registered selection
method at M modes, and with an EM head again after rescoring
(:func:`wta_pruner.workbench.scoring.score_batches`); ``--direct`` adds a model trained
for M modes, its modes as they are. Each row gives brier-minFDE_M, minADE_M, minFDE_M,
the miss rate, the NLL of the truth under the kept modes' GMM (mean and median) and
under the top-1 mode, and the weight within the miss threshold, with 95 % bootstrap
CIs over tracks. Track ids are per log: the same agent id in two logs is two tracks.
This module formats: the table, the JSON and the figures.
"""

import json
import os
import sys

import numpy as np

from wta_pruner.pruner import methods as registry
from wta_pruner.pruner.checkpoint import json_ready
from wta_pruner.workbench.engine import add_engine_options
from wta_pruner.workbench.evaluation import expected_calibration_error, MISS_RATES, reliability
from wta_pruner.workbench.fleet import last_summary, on_engine
from wta_pruner.workbench.log_commands import collect_logs, format_evaluation
from wta_pruner.workbench.scoring import (Collected, EM_SUFFIX, MERGE_SEEDINGS, RANKS_SHOWN,
                                          summarise)

ASPECT_LIMIT = 4.0  # the example figure keeps equal axes up to this extent ratio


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

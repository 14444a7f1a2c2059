"""Scoring logs against their ground truth, the table the demo prints, and its figure."""

import math

import numpy as np

from wta_pruner.pruner.weights import normalize_probabilities
from wta_pruner.tooling.log_data import forecast_batches, read_forecasts
from wta_pruner.tooling.tables import format_table
from wta_pruner.workbench.evaluation import evaluate
from wta_pruner.workbench.log_truth import batches_with_truth


def evaluate_log(reader, tracks, label: str, topic=None) -> dict:
    """Mean metrics over every agent forecast of the log's forecast topic with a truth."""
    per_agent = {'min_ade': [], 'min_fde': [], 'brier_min_fde': [], 'miss': []}
    modes = set()
    counts = {}
    for batch in batches_with_truth(reader, tracks, topic, counts):
        metrics = evaluate(batch.positions, normalize_probabilities(batch.probabilities),
                           batch.truth, batch.valid)
        for name in per_agent:
            per_agent[name].append(getattr(metrics, name))
        modes.add(batch.positions.shape[1])
    row = {'method': label, 'messages': counts['messages'], 'agents': counts['forecasts'],
           'modes': '/'.join(str(m) for m in sorted(modes)) or '-'}
    for name, values in per_agent.items():
        joined = np.concatenate(values) if values else np.zeros(0)
        row['miss_rate' if name == 'miss' else name] = (
            float(np.mean(joined)) if joined.size else float('nan'))
    return row


def format_demo_table(rows: list) -> str:
    """Format a fixed-width table, one row per method."""
    header = ('method', 'messages', 'agents', 'modes', 'minADE m', 'minFDE m',
              'brier-minFDE', 'miss rate', 'node p50 ms', 'node p99 ms')
    modes_in = rows[0]['modes'] if rows else '-'

    def cell(value, digits=3):
        if isinstance(value, float):
            return '-' if math.isnan(value) else f'{value:.{digits}f}'
        return str(value)

    lines = []
    for index, row in enumerate(rows):
        modes = row['modes'] if index == 0 else f'{modes_in}->{row["modes"]}'
        lines.append((row['method'], cell(row['messages']), cell(row['agents']), modes,
                      cell(row['min_ade']), cell(row['min_fde']), cell(row['brier_min_fde']),
                      cell(row['miss_rate']), cell(row.get('node_ms_p50', float('nan')), 2),
                      cell(row.get('node_ms_p99', float('nan')), 2)))
    out = [format_table(header, lines)]
    out.append('minADE/minFDE over the kept modes, miss = minFDE > 2 m, brier-minFDE = '
               'minFDE + (1 - p)^2; node ms = received to published, from '
               '~/debug/processing_time_ms.')
    return '\n'.join(out)


def _agent_arrays(msg, agent_id):
    for batch in forecast_batches(msg):
        if agent_id in batch.agent_ids:
            row = batch.agent_ids.index(agent_id)
            return (batch.positions[row], normalize_probabilities(batch.probabilities[row]),
                    batch.current[row], batch.step_ns)
    return None


def plot_examples(path: str, input_reader, output_readers: dict, tracks,
                  num_examples: int = 3) -> None:
    """
    Plot a grid: one row per example agent, one column per method.

    Grey: the 64 input modes, darker for higher weight. Colour: the kept modes, line
    width by probability. Black: the ground truth.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    inputs = [msg for _, msg in read_forecasts(input_reader) if msg.agents]
    if not inputs:
        return
    picks = [inputs[i] for i in np.linspace(0, len(inputs) - 1, num_examples).astype(int)]
    outputs = {method: {(msg.header.stamp.sec, msg.header.stamp.nanosec): msg
                        for _, msg in read_forecasts(reader)}
               for method, reader in output_readers.items()}
    colours = {'greedy': 'tab:blue', 'nms': 'tab:green', 'merge': 'tab:red'}
    figure, axes = plt.subplots(len(picks), len(outputs), figsize=(4.2 * len(outputs),
                                                                   4.0 * len(picks)),
                                squeeze=False)
    for row, msg in enumerate(picks):
        agent_id = msg.agents[0].agent_id
        modes, weights, current, step_ns = _agent_arrays(msg, agent_id)
        truth, valid = tracks.futures([agent_id], msg.header.stamp.sec * 10 ** 9
                                      + msg.header.stamp.nanosec, step_ns, modes.shape[1])
        for column, (method, by_stamp) in enumerate(outputs.items()):
            ax = axes[row, column]
            shade = weights / weights.max()
            for mode, alpha in zip(modes, shade):
                ax.plot(mode[:, 0], mode[:, 1], color='0.5', alpha=0.15 + 0.6 * alpha, lw=0.8)
            out = by_stamp.get((msg.header.stamp.sec, msg.header.stamp.nanosec))
            kept = None if out is None else _agent_arrays(out, agent_id)
            if kept is not None:
                for mode, probability in zip(kept[0], kept[1]):
                    ax.plot(mode[:, 0], mode[:, 1], color=colours.get(method, 'tab:purple'),
                            lw=0.8 + 6.0 * probability)
                    ax.annotate(f'{probability:.2f}', mode[-1], fontsize=7)
            gt = truth[0][valid[0]]
            ax.plot(gt[:, 0], gt[:, 1], 'k--', lw=1.5)
            ax.plot(*current, 'ko', ms=4)
            ax.set_aspect('equal', adjustable='datalim')
            ax.set_title(f'{method}: {agent_id}', fontsize=9)
    figure.suptitle('grey: 64 input modes (darker = higher weight); colour: kept modes '
                    '(width = probability); black dashed: ground truth', fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)

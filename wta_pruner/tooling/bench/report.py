"""Where the bench ran, and its tables."""

import json
import os
import platform

import numpy as np

from wta_pruner.tooling.bench.settings import NUM_INPUT, NUM_KEPT
from wta_pruner.tooling.tables import format_table


def machine_info() -> dict:
    """Describe where the bench ran: cores, CPU, versions, load."""
    import torch
    model = platform.processor() or 'unknown'
    try:
        with open('/proc/cpuinfo', encoding='ascii', errors='replace') as stream:
            for line in stream:
                if line.startswith('model name'):
                    model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    return {'nproc': os.cpu_count(), 'cpu': model, 'python': platform.python_version(),
            'numpy': np.__version__, 'torch': torch.__version__,
            'torch_threads': torch.get_num_threads(), 'platform': platform.platform(),
            'load_average_start': list(os.getloadavg())}


def format_tables(report: dict) -> str:
    """Render the bench report as the plain-text tables the command prints."""
    lines = []
    machine = report['machine']
    lines.append(f'machine: {machine["nproc"]} cores, {machine["cpu"]}, Python '
                 f'{machine["python"]}, numpy {machine["numpy"]}, torch {machine["torch"]}; '
                 f'load average {", ".join(f"{v:.2f}" for v in machine["load_average_start"])}'
                 f' at start, {", ".join(f"{v:.2f}" for v in report["load_average_end"])}'
                 ' at end')
    lines.append(f'command: {report["command"]}')
    lines.append(f'DDS transport: {report["transport"]}')
    if report['kernels']:
        lines.append('')
        lines.append(f'kernels: K={NUM_INPUT}, M={NUM_KEPT}, with covariances; median ms. '
                     'Interleaved: batched, per-agent and copy one call each in turn, each '
                     'after the others; warm: 3 calls in a row after an untimed one')
        lines.append(format_table(
            ('kernel', 'T', 'N', 'batched ms', 'per-agent ms', 'speedup', 'copy ms', 'x copy',
             'warm ms', 'warm per-agent', 'warm speedup', 'same'),
            [(row['kernel'], row['num_steps'], row['num_agents'], f'{row["batched_ms"]:.3f}',
              f'{row["per_agent_ms"]:.3f}', f'{row["speedup"]:.1f}x',
              f'{row["copy_floor_ms"]:.3f}', f'{row["over_floor"]:.1f}',
              f'{row["batched_warm_ms"]:.3f}', f'{row["per_agent_warm_ms"]:.3f}',
              f'{row["speedup_warm"]:.1f}x', 'yes' if row['same_result'] else 'NO')
             for row in report['kernels']]))
    if report.get('startup'):
        lines.append('')
        lines.append('start-up: the installed node process, seconds until it prunes, resident '
                     'MB after 2 s idle; median [min, max]')
        lines.append(format_table(
            ('variant', 'runs', 'ready s', 'idle RSS MB'),
            [(row['variant'], row['runs'],
              f'{row["ready_s"]["median"]:.2f} [{row["ready_s"]["min"]:.2f}, '
              f'{row["ready_s"]["max"]:.2f}]',
              f'{row["resident_mb"]["median"]:.0f} [{row["resident_mb"]["min"]:.0f}, '
              f'{row["resident_mb"]["max"]:.0f}]') for row in report['startup']]))
    if report.get('head_swap'):
        lines.append('')
        lines.append('head swaps: a node started without a head, 16 agents (K=64, T=12) at '
                     '20 Hz; ms after the parameter call, min-max over runs')
        lines.append(format_table(
            ('swap', 'runs', 'answer', 'longest gap', 'rescoring from'),
            [(row['swap'], row['runs'], span_text(row['answer_ms']),
              span_text(row['longest_gap_ms']), span_text(row['first_rescored_ms']))
             for row in report['head_swap']]))
        first = report['head_swap'][0]
        lines.append('inputs lost per run (both swaps): ' + ', '.join(
            f'{lost} of {sent}' for lost, sent in zip(first['lost'], first['published'])))
    if report.get('node'):
        lines.append('')
        lines.append('node: N=64, K=64, T=80 with covariances (6.6 MB); ms per message, '
                     'serialized in to published, beside the bare ROS cost of the same '
                     f'message; {report.get("node_pause_ms", 0):g} ms idle before each')
        rows = []
        for row in report['node']:
            node, bare, applied = row['node_ms'], row['bare_ros_ms'], row['applied']
            rows.append((row['variant'], *(f'{value:.2f}' for value in (
                node['p50'], node['p99'], node['max'], bare['p50'], bare['p99'], bare['max'],
                row['p99_ratio'])),
                f'applied {applied["applied"]}, {applied["overruns"]} over budget'
                if 'latency_budget_ms' in row['parameters'] else ''))
        lines.append(format_table(('selection', 'node p50', 'node p99', 'node max', 'bare p50',
                                   'bare p99', 'bare max', 'p99 ratio', 'budget'), rows))
    interfaces = report.get('interfaces')
    if interfaces and interfaces.get('skipped'):
        lines += ['', f'interfaces: skipped: {interfaces["skipped"]}']
    elif interfaces and interfaces['rows']:
        first = interfaces['rows'][0]
        lines.append('')
        lines.append(
            'interfaces: objects x 64 paths x steps poses, M=6; node ms per message, serialized '
            'in to published: ForecastArray (with covariances) and PredictedObjects, '
            f'{first["messages"]} messages each, alternating, {interfaces["pause_ms"]:g} ms '
            'idle before each; bare = rclpy deserialize_message, keep 6 paths per object, '
            f'serialize_message of the same PredictedObjects, {first["bare_messages"]} calls')
        swapped = 'predicted_objects_big_endian_ms' in first
        lines.append(format_table(
            ('selection', 'objects', 'steps', 'MB in', 'FA p50', 'FA p99', 'PO p50', 'PO p99',
             'PO/FA p99', 'bare p50', 'bare p99', 'PO/bare p99')
            + (('PO BE p50', 'PO BE p99', 'BE/LE p99') if swapped else ()),
            [(row['variant'], row['objects'], row.get('steps', 80),
              f'{row["bytes"]["predicted_objects"] / 1e6:.1f}',
              *(f'{value:.2f}' for value in (
                  row['forecast_array_ms']['p50'], row['forecast_array_ms']['p99'],
                  row['predicted_objects_ms']['p50'], row['predicted_objects_ms']['p99'])),
              f'{row["objects_over_forecasts_p99"]:.2f}',
              *((f'{row["bare_rclpy_ms"]["p50"]:.0f}', f'{row["bare_rclpy_ms"]["p99"]:.0f}',
                 f'{row["objects_over_bare_p99"]:.4f}') if row['objects_over_bare_p99']
                else ('n/a',) * 3))
             + ((f'{row["predicted_objects_big_endian_ms"]["p50"]:.2f}',
                 f'{row["predicted_objects_big_endian_ms"]["p99"]:.2f}',
                 f'{row["big_over_little_endian_p99"]:.2f}') if swapped else ())
             for row in interfaces['rows']]))
    objects_run = report.get('objects_pipeline')
    if objects_run and objects_run.get('skipped'):
        lines.append(f'PredictedObjects pipeline: skipped: {objects_run["skipped"]}')
    elif objects_run:
        lines.append(
            f'PredictedObjects pipeline: the node process, {objects_run["objects"]} objects x '
            f'64 x 80 at {objects_run["rate_hz"]:g} Hz for {objects_run["seconds"]:g} s, EM '
            f'head, merge, M=6: sent {objects_run["sent"]}, node took '
            f'{objects_run["node_received"]}, published {objects_run["node_published"]}, '
            f'received {objects_run["received"]} (drops {objects_run["drops"]}); node p50 '
            f'{objects_run["node_ms"]["p50"] or float("nan"):.1f} p99 '
            f'{objects_run["node_ms"]["p99"] or float("nan"):.1f} ms, e2e p50 '
            f'{objects_run["e2e_ms"]["p50"] or float("nan"):.1f} p99 '
            f'{objects_run["e2e_ms"]["p99"] or float("nan"):.1f} ms, RSS '
            f'{objects_run["rss_mb"] or float("nan"):.0f} MB; the node counted '
            f'{objects_run.get("diagnostics", {}).get("messages_skipped", "?")} inputs lost '
            'before it since start')
    worst = report.get('worst_case')
    if worst:
        lines.append('')
        lines.append(f'worst case within the default limits: {worst["agents"]} agents, '
                     f'K={worst["modes"]}, T={worst["steps"]} with covariances '
                     f'({worst["message_mb"]:.1f} MB); node ms per message, serialized in to '
                     f'published, over {worst["messages"]} messages; peak RSS of the process')
        lines.append(format_table(
            ('selection', 'M', 'median ms', 'max ms', 'peak MB'),
            [(row['selection'], row['num_modes'], f'{row["median_ms"]:.0f}',
              f'{row["max_ms"]:.0f}', f'{row["peak_rss_mb"]:.0f}') for row in worst['rows']]))
    pipeline = report.get('pipeline')
    if pipeline:
        lines.append('')
        parameters = ', '.join(f'{k}={v}' for k, v in pipeline['parameters'].items()
                               if k != 'em_head_path')
        lines.append(f'pipeline: 64 agents, K=64, T=80 with covariances; node process with the '
                     f'EM head, {parameters}; e2e = input header stamp to planner-side receipt; '
                     'node in / out = messages the node took / published (its diagnostics)')
        runs = list(pipeline['runs'])
        if pipeline.get('sustained_run'):
            runs.append(pipeline['sustained_run'])
        if pipeline.get('budget_run'):
            runs.append(pipeline['budget_run'])

        def number(value, digits=1):
            return '-' if value is None else f'{value:.{digits}f}'
        rows = [(f'{run["rate_hz"]:.0f}', number(run['achieved_hz']), run['sent'],
                 number(run.get('node_received'), 0), number(run.get('node_published'), 0),
                 run['received'], run['drops'], number(run['e2e_ms']['p50']),
                 number(run['e2e_ms']['p99']), number(run['node_ms']['p50']),
                 number(run['node_ms']['p99']), number(run['rss_mb'], 0),
                 number(run['peak_rss_mb'], 0),
                 (f'{run["parameters"]}: {run["selections"]}' if 'parameters' in run else '')
                 + (f'sustained, {run["sent"] / run["rate_hz"]:g} s'
                    if run.get('sustained') else '')) for run in runs]
        lines.append(format_table(
            ('rate Hz', 'achieved', 'sent', 'node in', 'out', 'recv', 'drops', 'e2e p50',
             'e2e p99', 'node p50', 'node p99', 'RSS MB', 'peak MB', 'run'), rows, left=0))
        tried = ', '.join(f'{run["rate_hz"]:g}' for run in pipeline['runs'])
        lines.append(f'highest rate with no drops: '
                     f'{pipeline["highest_rate_without_drops_hz"]} Hz (rates tried: {tried})')
        cpu_rows = []
        for run in runs:
            cpu = run.get('cpu') or {}
            busiest = cpu.get('busiest_thread') or {}
            if cpu:
                cpu_rows.append((
                    f'{run["rate_hz"]:.0f}', number(cpu['seconds']), number(cpu['cores'], 2),
                    number(cpu['cpu_ms_per_message'], 2), cpu['threads'],
                    f'{busiest.get("name", "?")} {busiest.get("tid", "")}',
                    number(busiest.get('cpu_s'), 2), busiest.get('voluntary_switches', '-'),
                    cpu['threads_busy_without_sleeping'],
                    'sustained' if run.get('sustained') else run.get('parameters', '')))
        if cpu_rows:
            lines.append('node CPU per run, /proc/<pid>/stat and task/*/status; busiest '
                         'thread = most CPU; busy without sleeping = threads over 10 % of a '
                         'core with fewer voluntary switches than messages')
            lines.append(format_table(
                ('rate Hz', 'run s', 'cores', 'CPU ms/msg', 'threads', 'busiest thread',
                 'its CPU s', 'its vol. switches', 'busy without sleeping', 'run'),
                cpu_rows, left=0))
    return '\n'.join(lines)


def span_text(values) -> str:
    """Return a {'min', 'max'} figure as min-max, or n/a."""
    return 'n/a' if values is None else f'{values["min"]:.0f}-{values["max"]:.0f}'


def write_report(path: str, report: dict, text: str) -> None:
    """Write ``report`` and its printed tables (``text``) as JSON to ``path``."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, 'w', encoding='utf-8') as stream:
        json.dump(report | {'table': text}, stream, indent=2)

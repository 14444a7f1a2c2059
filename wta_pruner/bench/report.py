"""Where the bench ran, and its tables."""

import os
import platform

import numpy as np

from wta_pruner.bench.settings import NUM_INPUT, NUM_KEPT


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
        header = (f'{"kernel":<7} {"T":>3} {"N":>4} {"batched ms":>11} {"per-agent ms":>13} '
                  f'{"speedup":>8} {"copy ms":>9} {"x copy":>8} {"warm ms":>9} '
                  f'{"warm per-agent":>15} {"warm speedup":>13} {"same":>5}')
        lines += [header, '-' * len(header)]
    for row in report['kernels']:
        lines.append(f'{row["kernel"]:<7} {row["num_steps"]:>3} {row["num_agents"]:>4} '
                     f'{row["batched_ms"]:>11.3f} {row["per_agent_ms"]:>13.3f} '
                     f'{row["speedup"]:>7.1f}x {row["copy_floor_ms"]:>9.3f} '
                     f'{row["over_floor"]:>8.1f} {row["batched_warm_ms"]:>9.3f} '
                     f'{row["per_agent_warm_ms"]:>15.3f} {row["speedup_warm"]:>12.1f}x '
                     f'{"yes" if row["same_result"] else "NO":>5}')
    if report.get('node'):
        lines.append('')
        lines.append('node: N=64, K=64, T=80 with covariances (6.6 MB); ms per message, '
                     'serialized in to published, beside the bare ROS cost of the same '
                     f'message; {report.get("node_pause_ms", 0):g} ms idle before each')
        header = (f'{"selection":<15} {"node p50":>9} {"node p99":>9} {"node max":>9} '
                  f'{"bare p50":>9} {"bare p99":>9} {"bare max":>9} {"p99 ratio":>10}')
        lines += [header, '-' * len(header)]
        for row in report['node']:
            node, bare = row['node_ms'], row['bare_ros_ms']
            applied = row['applied']
            budget = (f'  applied {applied["applied"]}, {applied["overruns"]} over budget'
                      if 'latency_budget_ms' in row['parameters'] else '')
            lines.append(f'{row["variant"]:<15} {node["p50"]:>9.2f} {node["p99"]:>9.2f} '
                         f'{node["max"]:>9.2f} {bare["p50"]:>9.2f} {bare["p99"]:>9.2f} '
                         f'{bare["max"]:>9.2f} {row["p99_ratio"]:>10.2f}{budget}')
    worst = report.get('worst_case')
    if worst:
        lines.append('')
        lines.append(f'worst case within the default limits: {worst["agents"]} agents, '
                     f'K={worst["modes"]}, T={worst["steps"]} with covariances '
                     f'({worst["message_mb"]:.1f} MB); node ms per message, serialized in to '
                     f'published, over {worst["messages"]} messages; peak RSS of the process')
        header = f'{"selection":<9} {"M":>4} {"median ms":>10} {"max ms":>8} {"peak MB":>8}'
        lines += [header, '-' * len(header)]
        for row in worst['rows']:
            lines.append(f'{row["selection"]:<9} {row["num_modes"]:>4} {row["median_ms"]:>10.0f} '
                         f'{row["max_ms"]:>8.0f} {row["peak_rss_mb"]:>8.0f}')
    pipeline = report.get('pipeline')
    if pipeline:
        lines.append('')
        parameters = ', '.join(f'{k}={v}' for k, v in pipeline['parameters'].items()
                               if k != 'em_head_path')
        lines.append(f'pipeline: 64 agents, K=64, T=80 with covariances; node process with the '
                     f'EM head, {parameters}; e2e = input header stamp to planner-side receipt; '
                     'node in / out = messages the node took / published (its diagnostics)')
        header = (f'{"rate Hz":>7} {"achieved":>8} {"sent":>5} {"node in":>7} {"out":>5} '
                  f'{"recv":>5} {"drops":>5} '
                  f'{"e2e p50":>8} {"e2e p99":>8} {"node p50":>8} {"node p99":>8} '
                  f'{"RSS MB":>7} {"peak MB":>7}')
        lines += [header, '-' * len(header)]
        runs = list(pipeline['runs'])
        if pipeline.get('sustained_run'):
            runs.append(pipeline['sustained_run'])
        if pipeline.get('budget_run'):
            runs.append(pipeline['budget_run'])
        for run in runs:
            def number(value, width, digits=1):
                return f'{value:>{width}.{digits}f}' if value is not None else f'{"-":>{width}}'
            lines.append(f'{run["rate_hz"]:>7.0f} {number(run["achieved_hz"], 8)} '
                         f'{run["sent"]:>5} {number(run.get("node_received"), 7, 0)} '
                         f'{number(run.get("node_published"), 5, 0)} '
                         f'{run["received"]:>5} {run["drops"]:>5} '
                         f'{number(run["e2e_ms"]["p50"], 8)} {number(run["e2e_ms"]["p99"], 8)} '
                         f'{number(run["node_ms"]["p50"], 8)} '
                         f'{number(run["node_ms"]["p99"], 8)} {number(run["rss_mb"], 7, 0)} '
                         f'{number(run["peak_rss_mb"], 7, 0)}'
                         + (f'  {run["parameters"]}: {run["selections"]}'
                            if 'parameters' in run else '')
                         + (f'  sustained, {run["sent"] / run["rate_hz"]:g} s'
                            if run.get('sustained') else ''))
        tried = ', '.join(f'{run["rate_hz"]:g}' for run in pipeline['runs'])
        lines.append(f'highest rate with no drops: '
                     f'{pipeline["highest_rate_without_drops_hz"]} Hz (rates tried: {tried})')
    return '\n'.join(lines)

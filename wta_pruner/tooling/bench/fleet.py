"""
``wta_pruner bench-fleet``: the offline tools over a fleet of logs on 1, 2, ... workers.

Each run is the command as a user runs it (its own process, the engine it starts,
started and stopped inside the timing): ``evaluate`` and ``fit-em`` on the manifest
with every worker count asked for, then ``evaluate`` on the first 20 %, 50 % and all of
the logs (or of ``--scaling``) for the cost per log. Per run: wall time; the peak
resident memory of each worker process (what a task reports, ``ru_maxrss``) and of the
calling process when the rows are gathered (the command's fleet summary); and the peak
of the largest process of the run (``wait4``), which for ``fit-em`` is the training
after the gathering.
"""

import os
import re
import subprocess
import sys
import tempfile
import time

from wta_pruner.tooling.bench.report import write_report
from wta_pruner.tooling.processes import local_cores
from wta_pruner.tooling.tables import format_table


SUMMARY = re.compile(r'^(?P<command>[\w-]+): (?P<read>\d+) of (?P<logs>\d+) logs read.*?; '
                     r'(?P<seconds>[\d.]+) s(?:; peak resident memory per worker '
                     r'(?P<low>\d+)-(?P<high>\d+) MiB)?; this process peaked at '
                     r'(?P<caller>\d+) MiB$')


FIT_PEAK = re.compile(r'^fit-em: the fit of (?P<forecasts>\d+) forecasts peaked at '
                      r'(?P<peak>\d+) MiB in this process$')


def run_command(argv: list) -> dict:
    """Run ``wta_pruner ARGV`` in its own process; return its times and memory."""
    started = time.perf_counter()
    process = subprocess.Popen([sys.executable, '-m', 'wta_pruner.cli.main'] + argv,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stderr = process.stderr.read()
    _, status, usage = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - started
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise RuntimeError(f'wta_pruner {" ".join(argv)} failed: {stderr.strip()[-400:]}')
    summary = next((SUMMARY.match(line) for line in stderr.splitlines()
                    if SUMMARY.match(line)), None)
    result = {'seconds': seconds, 'largest_process_mib': usage.ru_maxrss / 1024.0}
    fit = next((FIT_PEAK.match(line) for line in stderr.splitlines() if FIT_PEAK.match(line)),
               None)
    if fit:
        result.update(fit_peak_mib=float(fit['peak']), forecasts=int(fit['forecasts']))
    if summary:
        result.update(logs=int(summary['logs']), read=int(summary['read']),
                      tasks_seconds=float(summary['seconds']),
                      worker_peak_mib=float(summary['high'] or 0) or None,
                      caller_peak_mib=float(summary['caller']))
    return result


def _manifest_lines(manifest: str) -> list:
    with open(manifest, encoding='utf-8') as stream:
        lines = [line.strip() for line in stream if line.strip() and not line.startswith('#')]
    base = os.path.dirname(os.path.abspath(manifest))
    return [line if os.path.isabs(line) else os.path.join(base, line) for line in lines]


def _part(folder: str, name: str, lines: list, fraction: float) -> tuple:
    """Write the first ``fraction`` of ``lines`` as a manifest; return (path, logs)."""
    part = os.path.join(folder, f'{name}_{fraction:g}.txt')
    number = max(1, int(round(fraction * len(lines))))
    with open(part, 'w', encoding='utf-8') as stream:
        stream.write(''.join(f'{line}\n' for line in lines[:number]))
    return part, number


def bench_fit_memory(manifest: str, memory_limits: list, fit_options: list, workers: int,
                     fractions=(0.25, 0.5, 1.0), log=print) -> list:
    """
    Run ``fit-em`` on growing parts of ``manifest`` under each ``--memory`` limit.

    What the fit's process holds as the set grows: with a limit it reads the shards a
    chunk at a time, so its peak follows the limit, not the set.
    """
    lines = _manifest_lines(manifest)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for fraction in fractions:
            part, number = _part(folder, 'fit', lines, fraction)
            for limit in memory_limits:
                log(f'fit-em, {number} logs, --memory {limit:g}, {workers} worker(s)')
                rows.append(dict(run_command(
                    ['fit-em', part, '--workers', str(workers), '--memory', f'{limit:g}',
                     '--out', os.path.join(folder, 'head')] + fit_options),
                    logs_given=number, workers=workers, memory_mb=limit))
    return rows


def bench_fleet(manifest: str, workers: list, fit_options: list, fractions=(0.2, 0.5, 1.0),
                log=print, scaling_manifest=None) -> dict:
    """Run the fleet bench on ``manifest`` (the cost per log on ``scaling_manifest``)."""
    lines = _manifest_lines(manifest)
    scaling_lines = _manifest_lines(scaling_manifest or manifest)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for count in workers:
            log(f'evaluate, {count} worker(s)')
            rows.append(dict(run_command(['evaluate', manifest, '--workers', str(count),
                                          '--bootstrap', '200']),
                             command='evaluate', workers=count, logs_given=len(lines)))
            log(f'fit-em, {count} worker(s)')
            rows.append(dict(run_command(['fit-em', manifest, '--workers', str(count), '--out',
                                          os.path.join(folder, f'head_{count}')] + fit_options),
                             command='fit-em', workers=count, logs_given=len(lines)))
        scaling = []
        for fraction in fractions:
            part, number = _part(folder, 'part', scaling_lines, fraction)
            log(f'evaluate, {number} logs, {max(workers)} worker(s)')
            scaling.append(dict(run_command(['evaluate', part, '--workers', str(max(workers)),
                                             '--bootstrap', '200']),
                                logs_given=number, workers=max(workers)))
    return {'manifest': manifest, 'logs': len(lines), 'cores': local_cores(), 'runs': rows,
            'scaling_manifest': scaling_manifest or manifest, 'scaling': scaling,
            'fit_options': fit_options}


def format_fleet(report: dict) -> str:
    """Lay out the runs and the cost per log."""
    def mib(value):
        return '-' if value is None else f'{value:.0f}'
    ones = {row['command']: row['seconds'] for row in report['runs'] if row['workers'] == 1}
    lines = [[row['command'], str(row['workers']), f'{row.get("read", "-")}/{row["logs_given"]}',
              f'{row["seconds"]:.1f}', f'{row.get("tasks_seconds", float("nan")):.1f}',
              f'{ones[row["command"]] / row["seconds"]:.2f}x' if row['command'] in ones else '-',
              mib(row.get('worker_peak_mib')), mib(row.get('caller_peak_mib')),
              mib(row['largest_process_mib'])] for row in report['runs']]
    text = [format_table(['command', 'workers', 'logs read', 'wall s', 'tasks s',
                          'speed-up vs 1', 'worker peak MiB', 'caller peak MiB',
                          'largest process MiB'], lines)]
    text.append('wall: the whole command, engine start and stop included; tasks: reading and '
                'reducing the logs on the engine (fit-em then trains on one thread); caller '
                'peak: the command when the rows are gathered; largest process: any process '
                f'of the run at its peak (wait4). {report["cores"]} cores.')
    text.append('')
    text.append(format_table(
        ['logs', 'workers', 'wall s', 'tasks s', 'tasks ms per log', 'worker peak MiB'],
        [[str(row['logs_given']), str(row['workers']), f'{row["seconds"]:.1f}',
          f'{row["tasks_seconds"]:.1f}', f'{1000 * row["tasks_seconds"] / row["logs_given"]:.0f}',
          mib(row.get('worker_peak_mib'))] for row in report['scaling']]))
    if report.get('fit_memory'):
        text.append('')
        text.append(format_table(
            ['fit-em logs', 'forecasts', '--memory MB', 'workers', 'wall s', 'tasks s',
             'worker peak MiB', 'fit peak MiB'],
            [[str(row['logs_given']), str(row.get('forecasts', '-')), f'{row["memory_mb"]:g}',
              str(row['workers']), f'{row["seconds"]:.1f}',
              f'{row.get("tasks_seconds", float("nan")):.1f}',
              mib(row.get('worker_peak_mib')), mib(row.get('fit_peak_mib'))]
             for row in report['fit_memory']]))
        text.append('fit peak: the fit-em process itself (gathering, then training), its '
                    'ru_maxrss; forecasts: with ground truth, of the shape trained on.')
    return '\n'.join(text)


def run_bench_fleet(args) -> int:
    """Run ``bench-fleet``; print the tables, write the JSON."""
    workers = args.workers or sorted({1, 2, local_cores()})

    def log(text):
        print(text, file=sys.stderr, flush=True)
    if args.fit_memory_only:
        report = {'manifest': args.manifest, 'cores': local_cores(), 'runs': [],
                  'scaling': [], 'fit_options': args.fit_options.split()}
    else:
        report = bench_fleet(args.manifest, workers, args.fit_options.split(), log=log,
                             scaling_manifest=args.scaling)
    if args.fit_memory:
        report['fit_memory_manifest'] = args.fit_memory_manifest or args.manifest
        report['fit_memory'] = bench_fit_memory(report['fit_memory_manifest'],
                                                args.fit_memory, args.fit_options.split(),
                                                max(workers), log=log)
    report['load_average_end'] = list(os.getloadavg())
    text = format_fleet(report)
    print(text)
    if args.out:
        write_report(args.out, report, text)
        print(f'wrote {args.out}')
    return 0


def add_bench_fleet_command(sub) -> None:
    """Register ``bench-fleet`` on the ``wta_pruner`` parser."""
    parser = sub.add_parser('bench-fleet', help='time evaluate and fit-em over a fleet of logs '
                            'on 1, 2, ... workers, and the cost per log')
    parser.add_argument('manifest', help='a manifest of logs (simulate-fleet writes one)')
    parser.add_argument('--workers', type=int, nargs='+',
                        help='worker counts (default: 1, 2 and one per core)')
    parser.add_argument('--fit-options', default='--epochs 3 --temperatures 3 --targets '
                        'posterior', help="fit-em's training options, one string")
    parser.add_argument('--scaling', metavar='MANIFEST',
                        help='logs for the cost per log (default: the manifest); of one kind, '
                             'so that 20, 50 and 100 %% of them differ only in number')
    parser.add_argument('--fit-memory', type=float, nargs='+', metavar='MB',
                        help='also run fit-em on 25, 50 and 100 %% of the logs under each of '
                             'these --memory limits: what the fit holds as the set grows')
    parser.add_argument('--fit-memory-manifest', metavar='MANIFEST',
                        help='logs for --fit-memory (default: the manifest); of one shape')
    parser.add_argument('--fit-memory-only', action='store_true',
                        help='run only the --fit-memory part')
    parser.add_argument('--out', default='out/bench/fleet.json', help='JSON file to write')
    parser.set_defaults(func=run_bench_fleet)

"""
Logs as a dataset: thousands of logs read, validated and reduced one per task.

:func:`expand_logs` turns files, folders and manifests (text files, one path per line)
into the list of logs, in a fixed order. Each log is then one task on the active
engine (:mod:`wta_pruner.workbench.engine`), which reads it, validates it and reduces
it on a worker, so that no process holds more than one log's forecasts at a time:

- ``evaluate``: :func:`score_logs`, to the per-agent metric rows of every method
  (:func:`~wta_pruner.workbench.scoring.score_batches` on that log alone), gathered in
  log order into one :class:`~wta_pruner.workbench.scoring.Collected`; the bootstrap
  runs on the gathered rows as before.
- ``fit-em``: :func:`head_shards_of_logs`, to the head's inputs and targets (the
  :class:`~wta_pruner.workbench.em_fit.HeadData` fields of every forecast with ground
  truth), in shards of one log and shape, read back in log order a chunk at a time
  (:class:`ShardedHeadData`).
- ``wta-report``: :func:`wta_report_of_logs`, to the per-agent columns of the report.

Shards are ``.npz`` files (numpy's own container: no dependency, no pickle, float64
bit for bit, each file written to a temporary name and renamed, so a task run
again after a worker died overwrites it whole). Everything gathered is concatenated in
the logs' order, never in the order tasks finish, so one worker, two, or a cluster
give the same rows bit for bit, and one seed the same head. A log that cannot be read
fails alone with its one-line error naming the file, and the rest go on; the summary
counts what was skipped and why. A file named twice (through a symlink, ``./``, an
absolute or a relative path: the same real path) is read once (:func:`distinct_logs`),
and the summary says how many entries were dropped.
"""

import contextlib
from dataclasses import dataclass, field
import errno
import glob
import hashlib
import os
import re
import resource
import shutil
import sys
import tempfile
import time
from typing import List, Optional

import numpy as np

from wta_pruner.workbench import engine as engines
from wta_pruner.workbench.training_columns import release_free_memory, WORKING_FACTOR

LOG_SUFFIX = '.mcap'
MCAP_MAGIC = b'\x89MCAP'
MANIFEST_LIMIT = 1 << 26  # bytes: a manifest of a million paths, not a stray binary


def _is_mcap(path: str) -> bool:
    try:
        with open(path, 'rb') as stream:
            return stream.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def expand_logs(specs) -> list:
    """
    Return the logs that ``specs`` name, in order: files, folders and manifests.

    A folder gives its ``*.mcap`` files, recursively, sorted by path; a file that ends
    in ``.mcap``, starts as an MCAP file or does not exist is a log (a missing one fails
    later, alone); any other file is a manifest: one path per line, relative to the
    manifest's folder, blank lines and lines starting with ``#`` skipped. LogError for a
    folder without logs or a manifest that is not text.
    """
    from wta_pruner.tooling.mcap_log import LogError
    logs = []
    for spec in specs:
        spec = os.fspath(spec)
        if os.path.isdir(spec):
            found = sorted(os.path.join(root, name) for root, _, names in os.walk(spec)
                           for name in names if name.endswith(LOG_SUFFIX))
            if not found:
                raise LogError(f'{spec}: a folder without {LOG_SUFFIX} logs')
            logs += found
        elif spec.endswith(LOG_SUFFIX) or not os.path.isfile(spec) or _is_mcap(spec):
            logs.append(spec)
        else:
            logs += _read_manifest(spec)
    return logs


def _read_manifest(path: str) -> list:
    from wta_pruner.tooling.mcap_log import LogError
    if os.path.getsize(path) > MANIFEST_LIMIT:
        raise LogError(f'{path}: not a log, and too large for a manifest of logs')
    try:
        with open(path, encoding='utf-8') as stream:
            lines = stream.read().splitlines()
    except (UnicodeDecodeError, OSError) as error:
        raise LogError(f'{path}: neither an MCAP log nor a manifest (one log path per '
                       f'line): {type(error).__name__}') from None
    base = os.path.dirname(path)
    logs = []
    for line in lines:
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        entry = line if os.path.isabs(line) else os.path.join(base, line)
        logs += expand_logs([entry]) if os.path.isdir(entry) else [entry]
    if not logs:
        raise LogError(f'{path}: a manifest without logs')
    return logs


def distinct_logs(paths) -> tuple:
    """
    Return (``paths`` with each file once, in first-named order; entries dropped).

    One file is one log however it is named: by a symlink, with ``./``, absolutely or
    relatively (the same real path). Byte-identical copies at different real paths are
    different logs. A missing path is one log too (it fails once, later).
    """
    seen, kept = set(), []
    for path in paths:
        real = os.path.realpath(os.fspath(path))
        if real not in seen:
            seen.add(real)
            kept.append(path)
    return kept, len(paths) - len(kept)


def _entries(count: int) -> str:
    return f'{count} duplicate entr{"y" if count == 1 else "ies"} dropped'


# --- what was skipped, and the summary ------------------------------------------------


@dataclass
class FleetSummary:
    """What a run over logs did: how many, what was skipped and why, where, how long."""

    command: str
    logs: int = 0
    skipped: dict = field(default_factory=dict)  # path -> one-line error
    duplicates: int = 0  # entries naming a file named before, dropped
    engine: str = ''
    workers: int = 0
    seconds: float = 0.0
    peak_rss_mib: dict = field(default_factory=dict)  # worker -> MiB
    caller_peak_rss_mib: float = 0.0  # this process, which gathers the results

    def reasons(self) -> dict:
        """Count the skipped logs by reason (the error without the file's name)."""
        counts = {}
        for path, error in self.skipped.items():
            reason = error[len(path) + 2:] if error.startswith(path + ': ') else error
            reason = re.sub(r'\s*\(.*$', '', reason).strip() or 'unreadable'
            counts[reason] = counts.get(reason, 0) + 1
        return counts

    def line(self) -> str:
        """Return the summary as one line."""
        read = self.logs - len(self.skipped)
        text = f'{self.command}: {read} of {self.logs} logs read'
        if self.skipped:
            text += ', skipped ' + ', '.join(f'{n} {reason}'
                                             for reason, n in self.reasons().items())
        if self.duplicates:
            text += ', ' + _entries(self.duplicates)
        text += f'; {self.engine}; {self.seconds:.1f} s'
        if self.peak_rss_mib:
            peaks = sorted(self.peak_rss_mib.values())
            text += f'; peak resident memory per worker {peaks[0]:.0f}-{peaks[-1]:.0f} MiB'
        return text + f'; this process peaked at {self.caller_peak_rss_mib:.0f} MiB'

    def as_dict(self) -> dict:
        """Return the summary for JSON."""
        return {'logs': self.logs, 'skipped': len(self.skipped),
                'duplicate_entries_dropped': self.duplicates,
                'skipped_by_reason': self.reasons(), 'skipped_logs': dict(self.skipped),
                'engine': self.engine, 'workers': self.workers,
                'seconds': round(self.seconds, 3),
                'peak_rss_mib_per_worker': dict(self.peak_rss_mib),
                'caller_peak_rss_mib': self.caller_peak_rss_mib}


_LAST_SUMMARY: List[FleetSummary] = []


def last_summary() -> Optional[dict]:
    """Return the summary of this process's latest run over logs, for a command's JSON."""
    return _LAST_SUMMARY[0].as_dict() if _LAST_SUMMARY else None


# Logs per task: consecutive logs up to this many bytes, and a few tasks per worker,
# so that a task costs far more than the engine's ~10 ms per task.
TASK_BYTES = 32 << 20
TASKS_PER_WORKER = 4


@dataclass(frozen=True)
class LogBatch:
    """Consecutive logs of one task: ``func`` on each item in turn."""

    func: object
    items: tuple


def run_batch(batch: LogBatch) -> list:
    """Run the batch's logs one after another (a task); [(value, one-line error)] each."""
    results = []
    for item in batch.items:
        try:
            results.append((batch.func(item), None))
        except engines.StopRun:  # not the log's failure: the run's
            raise
        except Exception as error:  # noqa: B902 - a log that fails, fails alone
            results.append((None, engines.task_error_line(error)))
    return results


def log_batches(paths: list, workers: int) -> list:
    """Split the logs' indices into runs of consecutive logs, one run per task."""
    most = max(1, -(-len(paths) // max(1, TASKS_PER_WORKER * workers)))
    batches, current, size = [], [], 0
    for index, path in enumerate(paths):
        try:
            length = os.path.getsize(path)
        except OSError:
            length = 0
        if current and (len(current) >= most or size + length > TASK_BYTES):
            batches.append(current)
            current, size = [], 0
        current.append(index)
        size += length
    return batches + ([current] if current else [])


def _raise_stopped(results) -> None:
    """Raise FolderError when a task stopped the run: a folder every task writes is full."""
    stopped = next((result for result in results if result.stop), None)
    if stopped is not None:
        raise FolderError(stopped.error)


def run_over_logs(func, tasks: list, paths: list, command: str, stream=None,
                  duplicates: int = 0) -> tuple:
    """
    Run ``func`` on the tasks (one per log of ``paths``) on the active engine.

    ``paths`` are distinct files (:func:`distinct_logs`); ``duplicates``, the entries
    dropped for naming one of them again, is reported in the summary.

    On a cluster, consecutive small logs share a task (:func:`log_batches`), read one
    after another; each still fails alone. Returns (values of the logs that were read,
    in order, with their indices; :class:`FleetSummary`). A skipped log is one line on
    ``stream`` (stderr) naming the file; when every log failed, the first one's error is
    raised as LogError.
    """
    from wta_pruner.tooling.mcap_log import LogError
    stream = sys.stderr if stream is None else stream
    engine = engines.active()
    started = time.perf_counter()
    if engine.in_process:
        groups = [[index] for index in range(len(paths))]
        results = engine.run_all(func, tasks, label=f'{command}: logs')
        _raise_stopped(results)
        for result in results:  # the shape of a batch's result
            result.value, result.error = [(result.value, result.error)], None
    else:
        groups = log_batches(paths, engine.workers or 1)
        results = engine.run_all(
            run_batch, [LogBatch(func, tuple(tasks[i] for i in group)) for group in groups],
            label=f'{command}: logs', sizes=[len(group) for group in groups],
            failures=lambda result: len(groups[result.index]) if not result.ok else sum(
                error is not None for _, error in result.value))
        _raise_stopped(results)
    summary = FleetSummary(command=command, logs=len(paths), duplicates=duplicates,
                           engine=engine.describe(),
                           workers=engine.workers or 0,
                           seconds=time.perf_counter() - started)
    summary.caller_peak_rss_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    values = []
    for group, result in zip(groups, results):
        if result.worker and not engine.in_process:
            summary.peak_rss_mib[result.worker] = max(
                summary.peak_rss_mib.get(result.worker, 0.0), result.peak_rss_mib)
        outcomes = result.value if result.ok else [(None, result.error)] * len(group)
        for index, (value, error) in zip(group, outcomes):
            path = paths[index]
            if error is None:
                values.append((index, value))
            else:
                summary.skipped[path] = error if path in error else f'{path}: {error}'
    if paths and not values:
        first = summary.skipped[paths[0]]
        raise LogError(first if len(paths) == 1 else
                       f'every one of {len(paths)} logs failed; the first: {first}')
    for path, error in summary.skipped.items():
        print(f'wta_pruner {command}: skipped {error}', file=stream)
    if summary.skipped or summary.duplicates or not engine.in_process:
        print(summary.line(), file=stream)
    _LAST_SUMMARY[:] = [summary]
    return values, summary


def on_engine(command):
    """
    Wrap a command's ``run(args)``: its logs expanded, on the engine the options ask for.

    The engine (``--workers``, ``--scheduler``; :func:`engine.engine_for`) starts
    before and stops after the command.
    """
    def run(args, *rest, **options):
        args.logs = expand_logs(args.logs)
        if getattr(args, 'direct', None):
            args.direct = expand_logs(args.direct)
        # Duplicates are dropped (and counted) where the logs are run; not tasks here.
        tasks = len(distinct_logs(args.logs)[0]) + len(
            distinct_logs(getattr(args, 'direct', None) or [])[0])
        with engines.using(engines.engine_for(args, tasks)):
            return command(args, *rest, **options)
    run.__doc__ = command.__doc__
    return run


# --- evaluate: per-agent rows of every method ----------------------------------------


@dataclass(frozen=True)
class ScoreTask:
    """One log to score: where, its track-id group, the settings and the head."""

    path: str
    group: str
    settings: tuple  # score_batches' keyword arguments, as (name, value) pairs
    head: object = None
    direct: bool = False


@dataclass
class LogScores:
    """One log's per-agent rows (a Collected of that log alone) and reader counts."""

    counts: dict
    collected: object = None  # Collected, or None when no forecast had a truth
    direct_row: object = None  # _Row of a direct-M log
    direct_modes: tuple = ()


def _one_chunk(row):
    """Return a _Row whose lists hold one array each (cheap to send, same concatenation)."""
    from wta_pruner.workbench.scoring import _Row
    if not row.groups:
        return row
    columns, groups, rescored = row.arrays()
    return _Row(columns={key: [value] for key, value in columns.items()}, groups=[groups],
                rescored=[] if rescored is None else [rescored],
                calibration=[np.concatenate(row.calibration)])


def score_log(task: ScoreTask) -> LogScores:
    """Read one log and score it (a task: runs on a worker)."""
    from wta_pruner.workbench.log_truth import batches_with_truth
    from wta_pruner.tooling.mcap_log import LogReader
    from wta_pruner.workbench.scoring import _score_direct, score_batches
    settings = dict(task.settings)
    counts = {}
    batches = batches_with_truth(LogReader(task.path), counts=counts, group=task.group)
    if task.direct:
        rows, scored, notices = {}, {}, []
        try:
            _score_direct(batches, counts, settings['num_modes'], settings['miss_rate'],
                          settings['sigma_m'], rows, scored, notices)
        except ValueError:
            if counts.get('forecasts', 0) - counts.get('skipped_no_truth', 0) > 0:
                raise
            return LogScores(counts=counts)
        (label, row), = rows.items()
        modes = tuple(int(m) for m in label[len('direct-'):].split('/'))
        return LogScores(counts=counts, direct_row=_one_chunk(row), direct_modes=modes)
    try:
        collected = score_batches(batches, counts, head=task.head, source=task.path,
                                  **settings)
    except ValueError:
        if counts.get('agents', 0) > 0:
            raise
        return LogScores(counts=counts)  # no forecast with ground truth in this log
    collected.rows = {label: _one_chunk(row) for label, row in collected.rows.items()}
    return LogScores(counts=counts, collected=collected)


def score_logs(paths, head=None, direct_paths=(), methods=None, **settings):
    """
    Score every log on the active engine and gather the rows in log order.

    Returns (Collected, FleetSummary) as :func:`~wta_pruner.workbench.scoring.score_batches`
    would for all of them read in turn (track ids ``f'{index}:{agent_id}'``, direct logs'
    ``f'direct{index}:...'``). ValueError when no log has a forecast with ground truth.
    """
    from wta_pruner.pruner import methods as registry
    from wta_pruner.workbench.evaluation import describe_counts
    from wta_pruner.workbench.scoring import (_Row, Collected, em_row_notices, EM_SUFFIX,
                                              RANKS_SHOWN)
    paths, duplicates = distinct_logs(list(paths))
    direct_paths, direct_duplicates = distinct_logs(list(direct_paths or []))
    pairs = tuple(sorted(dict(settings, methods=methods).items(),
                         key=lambda item: item[0]))
    tasks = [ScoreTask(path, str(index), pairs, head) for index, path in enumerate(paths)]
    tasks += [ScoreTask(path, f'direct{index}', pairs, None, direct=True)
              for index, path in enumerate(direct_paths)]
    values, summary = run_over_logs(score_log, tasks, paths + direct_paths, 'evaluate',
                                    duplicates=duplicates + direct_duplicates)
    chosen = registry.methods() if methods is None else tuple(map(registry.get, methods))
    rows = {method.label: _Row() for method in chosen}
    if head is not None:
        rows.update({method.label + EM_SUFFIX: _Row() for method in chosen})
    counts = {'logs': len(paths) - sum(p in summary.skipped for p in paths)}
    direct_counts, direct_row, direct_modes = {}, _Row(), set()
    rank_weights = {'before': [np.zeros(RANKS_SHOWN), 0], 'after': [np.zeros(RANKS_SHOWN), 0]}
    problems, notices, example, collected_settings = {}, [], None, None
    for index, part in values:
        if index >= len(paths):
            add_counts(direct_counts, part.counts)
            if part.direct_row is not None:
                _extend(direct_row, part.direct_row)
                direct_modes.update(part.direct_modes)
            continue
        add_counts(counts, part.counts)
        scored = part.collected
        if scored is None:
            continue
        collected_settings = scored.settings
        for label, row in scored.rows.items():
            _extend(rows[label], row)
        for key in rank_weights:
            rank_weights[key][0] = rank_weights[key][0] + scored.rank_weights[key][0]
            rank_weights[key][1] += scored.rank_weights[key][1]
        if scored.example is not None and (example is None
                                           or scored.example['score'] > example['score']):
            example = scored.example
        for problem, number in scored.head_problems.items():
            problems[problem] = problems.get(problem, 0) + number
        # The log's own +EM notices are worded again for all logs, below.
        own = set(em_row_notices(scored.head_problems, scored.counts)) if head else set()
        notices += [notice for notice in scored.notices
                    if notice not in own and notice not in notices]
    for key in ('agents', 'tracks', 'rescored', 'not_rescored', 'messages', 'forecasts',
                'skipped_no_truth', 'skipped_invalid'):
        counts.setdefault(key, 0)
    if counts['agents'] == 0:
        named = ', '.join(paths) if len(paths) <= 3 else f'{len(paths)} logs'
        raise ValueError(f'no agent forecasts with a ground-truth future in {named} '
                         f'({describe_counts(counts)})')
    if head is not None:
        head_notices = em_row_notices(problems, counts)
        notices = head_notices[:len(problems)] + notices + head_notices[len(problems):]
        if counts['rescored'] == 0:
            for method in chosen:
                rows.pop(method.label + EM_SUFFIX)
    if direct_paths:
        if not direct_row.groups:
            raise ValueError('no agent forecasts with a ground-truth future in the direct-M '
                             'input')
        num_modes = collected_settings['num_modes']
        if direct_modes != {num_modes}:
            notices.append(f'--direct logs have {"/".join(map(str, sorted(direct_modes)))} '
                           f'modes, not M={num_modes}; scored as they are')
        rows['direct-' + '/'.join(map(str, sorted(direct_modes)))] = direct_row
        _, groups, _ = direct_row.arrays()
        counts['direct_agents'] = int(groups.size)
        counts['direct_tracks'] = int(np.unique(groups).size)
        counts['direct_skipped_no_truth'] = direct_counts.get('skipped_no_truth', 0)
    return Collected(settings=dict(collected_settings), rows=rows, counts=counts,
                     notices=notices, rank_weights=rank_weights, example=example,
                     head_problems=problems), summary


def add_counts(total: dict, part: dict) -> dict:
    """Add a reader's counts into ``total``: numbers, and {reason: count} maps, key by key."""
    for key, value in part.items():
        if isinstance(value, dict):
            add_counts(total.setdefault(key, {}), value)
        else:
            total[key] = total.get(key, 0) + value
    return total


def _extend(row, part) -> None:
    for key, chunks in part.columns.items():
        row.columns[key] += chunks
    row.groups += part.groups
    row.rescored += part.rescored
    row.calibration += part.calibration


# --- fit-em: the head's inputs and targets as shards ---------------------------------

HEAD_FIELDS = ('positions', 'probabilities', 'covariances', 'truth', 'valid', 'current',
               'headings', 'groups', 'agent_types')


# Forecasts per shard file: a log's forecasts of one shape are split into files of this
# many (about 30 MB at K = 64, T = 12), so that a chunk of rows never loads a whole
# large log: at most the files its rows touch (for the split's train or validation
# rows, the files they share with the other set too).
SHARD_ROWS = 1024


@dataclass(frozen=True)
class ShardTask:
    """One log to reduce to head shards in ``folder``."""

    path: str
    index: int
    folder: str


@dataclass(frozen=True)
class HeadShard:
    """Up to :data:`SHARD_ROWS` of one log's forecasts of one (K, T, step), in an npz file."""

    key: tuple  # (K, T, step_ns)
    count: int
    path: str
    fields: tuple  # the HeadData fields it holds (covariances, agent_types when all have)


def reduce_log_for_head(task: ShardTask) -> tuple:
    """Read one log and write its head shards (a task: runs on a worker)."""
    from wta_pruner.workbench.log_truth import batches_with_truth
    from wta_pruner.tooling.mcap_log import LogReader
    counts = {}
    chunks = {}
    for batch in batches_with_truth(LogReader(task.path), counts=counts,
                                    group=str(task.index)):
        key = batch.positions.shape[1:3] + (batch.step_ns,)
        chunks.setdefault(key, []).append(batch)
    shards = []
    for number, (key, parts) in enumerate(chunks.items()):
        arrays = {}
        for name in HEAD_FIELDS:
            if name == 'groups':  # as head_data: the split by track uses the agent ids
                arrays[name] = np.concatenate([np.asarray(b.agent_ids) for b in parts])
            elif all(getattr(b, name) is not None for b in parts):
                arrays[name] = np.concatenate([getattr(b, name) for b in parts])
        total = len(arrays['groups'])
        for piece, start in enumerate(range(0, total, SHARD_ROWS)):
            path = os.path.join(task.folder, f'{task.index:07d}_{number}_{piece:04d}.npz')
            _save_npz(path, {name: array[start:start + SHARD_ROWS]
                             for name, array in arrays.items()})
            shards.append(HeadShard(key=tuple(int(k) for k in key),
                                    count=min(SHARD_ROWS, total - start), path=path,
                                    fields=tuple(arrays)))
    return counts, shards


class FolderError(OSError):
    """A folder the run writes to cannot take more (full, read-only); one line."""


# Errors of writing that are the folder's, not the log's: every log would meet them.
FOLDER_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM})


def describe_disk(folder: str) -> str:
    """Say which file system ``folder`` is on and how much it has free."""
    mount = os.path.realpath(folder)
    while not os.path.ismount(mount) and os.path.dirname(mount) != mount:
        mount = os.path.dirname(mount)
    device = '?'
    with contextlib.suppress(OSError, ValueError):
        with open('/proc/mounts', encoding='utf-8', errors='replace') as stream:
            for line in stream:
                fields = line.split()
                if len(fields) > 1 and fields[1] == mount:
                    device = fields[0]  # the last line for a mount point is the one in use
    try:
        stats = os.statvfs(mount)
    except OSError:
        return f'{device} mounted at {mount}'
    free, total = stats.f_bavail * stats.f_frsize, stats.f_blocks * stats.f_frsize
    return f'{device} mounted at {mount}, {free / 2 ** 20:.0f} of {total / 2 ** 20:.0f} MiB free'


def _save_npz(path: str, arrays: dict) -> None:
    """
    Write ``arrays`` to ``path`` whole or not at all (a temporary name, then renamed).

    A write the folder refuses (full, read-only) raises :class:`~.engine.StopRun`
    naming the folder and its disk: it is the folder's failure, not the log's.
    """
    temporary = f'{path}.{os.getpid()}.tmp'
    try:
        with open(temporary, 'wb') as stream:
            np.savez(stream, **arrays)
        os.replace(temporary, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.remove(temporary)  # no partial shard left behind
        if isinstance(error, OSError) and error.errno in FOLDER_ERRNOS:
            folder = os.path.dirname(path) or '.'
            raise engines.StopRun(f'the shards folder {folder} cannot be written: '
                                  f'{error.strerror} (the disk: {describe_disk(folder)})'
                                  ) from None
        raise


# What fit-em's working arrays may take, by default (above the interpreter's ~260 MiB).
DEFAULT_FIT_MEMORY_MB = 2048
# The least --memory fit-em takes. Below it, chunks are so small that each reads far
# more of its shards than it uses: --memory 1 took 10 times the default's time and
# 1e-300 never ended. On 8 simulated logs (2877 forecasts, K = 64, T = 25) a fit at
# 256 MB took 9.5 s of CPU against 9.3-13.3 s by default, at 128 MB 23.8 s, over twice
# (docs/fleet.md).
MIN_FIT_MEMORY_MB = 256


def check_fit_memory(memory_mb: float) -> None:
    """Raise ValueError (one line) for a ``--memory`` that is below the floor or not finite."""
    if not (MIN_FIT_MEMORY_MB <= memory_mb < float('inf')):
        raise ValueError(f'--memory {memory_mb:g} MB is below the floor of '
                         f'{MIN_FIT_MEMORY_MB} MB: chunks that small make the fit several '
                         f'times slower (give {MIN_FIT_MEMORY_MB} or more)'
                         if memory_mb < MIN_FIT_MEMORY_MB else
                         f'--memory must be a number of MB, got {memory_mb:g}')


@contextlib.contextmanager
def head_shards_of_logs(paths, counts: Optional[dict] = None, folder: Optional[str] = None,
                        memory_mb: float = DEFAULT_FIT_MEMORY_MB):
    """
    Reduce every log to head shards on the active engine; give the set of one shape.

    Yields (:class:`ShardedHeadData` of the most common (K, T, step), ties to the one
    seen first, read ``memory_mb`` at a time; forecasts left out for another shape),
    as :func:`~wta_pruner.workbench.em_fit.head_data` of the logs read in turn.
    ``counts`` gets the readers' counts summed. ``folder`` keeps the shards (it must be
    readable by every worker); by default they go to a temporary folder, removed when
    the block ends. ValueError when there is no forecast with ground truth.
    """
    paths, duplicates = distinct_logs(list(paths))
    counts = {} if counts is None else counts
    engine = engines.active()
    folder = folder or engine.scratch
    if folder is None and engine.scheduler:
        raise engines.EngineError('fit-em on a cluster needs --shards DIR: a folder every '
                                  'worker and this machine can read and write')
    keep = folder is not None
    folder = folder or tempfile.mkdtemp(prefix='wta_pruner_shards_')
    os.makedirs(folder, exist_ok=True)
    try:
        tasks = [ShardTask(path, index, folder) for index, path in enumerate(paths)]
        try:
            values, _ = run_over_logs(reduce_log_for_head, tasks, paths, 'fit-em',
                                      duplicates=duplicates)
        except FolderError as error:
            # The run's shards would be a part of the set: none are kept.
            removed = _remove_shards(folder, len(paths)) if keep else 0
            raise FolderError(f'{error}; stopped at once, '
                              + (f'{removed} shard(s) of this run removed' if removed
                                 else 'no shard of this run left')) from None
        totals = {}  # key -> forecasts, in the order the keys were first seen
        shards = []
        for _, (log_counts, log_shards) in values:
            add_counts(counts, log_counts)
            for shard in log_shards:
                totals[shard.key] = totals.get(shard.key, 0) + shard.count
                shards.append(shard)
        for key in ('messages', 'forecasts', 'skipped_no_truth', 'skipped_invalid'):
            counts.setdefault(key, 0)
        if not totals:
            raise ValueError('no forecasts with ground truth')
        key = max(totals, key=totals.get)
        yield (ShardedHeadData([s for s in shards if s.key == key], key, memory_mb * 2 ** 20),
               sum(n for k, n in totals.items() if k != key))
    finally:
        if not keep:
            shutil.rmtree(folder, ignore_errors=True)


def _remove_shards(folder: str, logs: int) -> int:
    """Remove the shards (and temporary files) that a run over ``logs`` logs writes."""
    removed = 0
    for path in glob.glob(os.path.join(glob.escape(folder), '[0-9]' * 7 + '_*.npz*')):
        index = os.path.basename(path)[:7]
        if int(index) < logs and (path.endswith('.npz') or path.endswith('.tmp')):
            with contextlib.suppress(OSError):
                os.remove(path)
                removed += 1
    return removed


def head_data_of_logs(paths, counts: Optional[dict] = None, folder: Optional[str] = None):
    """Return :func:`head_shards_of_logs`'s set read into memory, as HeadData."""
    with head_shards_of_logs(paths, counts, folder) as (data, left_out):
        return data.load(), left_out


class ShardedHeadData:
    """
    Forecasts with ground truth in head shards of one shape, read a chunk of rows at a time.

    What :func:`~wta_pruner.workbench.em_fit.fit_head` takes in place of a HeadData
    when the set need not fit in memory: it holds the shards' names and each forecast's
    track id (``groups``, for the split by track and the bootstrap), and gives the
    forecasts in row order (the shards' order, then theirs) as HeadData chunks of at
    most ``memory_bytes``. A subset (:meth:`subset`) is a choice of rows of the same
    shards.
    """

    def __init__(self, shards: list, key: tuple, memory_bytes: float,
                 rows: Optional[np.ndarray] = None, groups: Optional[np.ndarray] = None,
                 row_bytes: Optional[int] = None) -> None:
        """Hold ``shards`` of shape ``key`` (K, T, step_ns); ``rows``: a subset of them."""
        self.shards, self.key, self.memory_bytes = list(shards), tuple(key), memory_bytes
        self.step_s = self.key[2] * 1e-9
        self.fields = [name for name in HEAD_FIELDS
                       if all(name in shard.fields for shard in self.shards)]
        self._offsets = np.cumsum([0] + [shard.count for shard in self.shards])
        self.rows = np.arange(self._offsets[-1]) if rows is None else np.asarray(rows)
        if self.rows.size > 1 and not np.all(np.diff(self.rows) > 0):
            raise ValueError('a set of shards takes rows in increasing order')
        self.groups = self._read(self.rows, ['groups'])['groups'] if groups is None \
            else groups
        if row_bytes is None:
            with np.load(self.shards[0].path) as stored:
                row_bytes = sum(stored[name][:1].nbytes for name in self.fields)
        self.row_bytes = int(row_bytes)
        self.chunk_rows = max(1, int(memory_bytes // (WORKING_FACTOR * self.row_bytes)))

    def __len__(self) -> int:
        """Count the forecasts."""
        return len(self.rows)

    @property
    def shape(self) -> tuple:
        """(K, T) of the forecasts."""
        return self.key[:2]

    def subset(self, rows: np.ndarray) -> 'ShardedHeadData':
        """Select rows (indices into this set, in increasing order)."""
        rows = np.asarray(rows)
        if rows.dtype == bool:  # a mask, as HeadData.subset takes
            rows = np.flatnonzero(rows)
        if rows.size > 1 and not np.all(np.diff(rows) > 0):
            raise ValueError('a subset of shards takes rows in increasing order')
        return ShardedHeadData(self.shards, self.key, self.memory_bytes, self.rows[rows],
                               self.groups[rows], self.row_bytes)

    def _read(self, rows: np.ndarray, names) -> dict:
        """Read fields ``names`` of the shards' rows ``rows`` (increasing), in that order."""
        shard_of = np.searchsorted(self._offsets, rows, side='right') - 1
        parts = {name: [] for name in names}
        # Rows are increasing, so each shard's rows are one run of them.
        shards, starts = np.unique(shard_of, return_index=True)
        for shard, start, stop in zip(shards, starts, list(starts[1:]) + [len(rows)]):
            local = rows[start:stop] - self._offsets[shard]
            with np.load(self.shards[shard].path) as stored:
                for name in names:
                    parts[name].append(stored[name][local])
        arrays = {}
        for name in names:  # one field's parts at a time: the read costs one copy more
            arrays[name] = np.concatenate(parts.pop(name))
        return arrays

    def _head_data(self, rows: np.ndarray):
        from wta_pruner.workbench.em_fit import HeadData
        arrays = self._read(rows, self.fields)
        return HeadData(**{name: arrays.get(name) for name in HEAD_FIELDS},
                        step_s=self.step_s)

    def chunks(self):
        """Yield (first row, HeadData) of at most ``chunk_rows`` forecasts, in row order."""
        for start in range(0, len(self), self.chunk_rows):
            yield start, self._head_data(self.rows[start:start + self.chunk_rows])
            release_free_memory()  # what reading and using the chunks before made is freed

    def load(self):
        """Read every forecast into one HeadData."""
        return self._head_data(self.rows)

    def in_memory(self):
        """Return the set as HeadData when it fits in one chunk, else itself."""
        return self.load() if len(self) <= self.chunk_rows else self

    def digest(self) -> str:
        """Hash the data as :meth:`HeadData.digest <.em_fit.HeadData.digest>` does."""
        from wta_pruner.workbench.em_fit import DIGEST_FIELDS
        sha = hashlib.sha256()
        for name in DIGEST_FIELDS:  # a field at a time, each over every chunk
            for start in range(0, len(self), self.chunk_rows):
                part = self._read(self.rows[start:start + self.chunk_rows], [name])[name]
                sha.update(np.ascontiguousarray(part).tobytes())
        return sha.hexdigest()


# --- wta-report: per-agent columns ----------------------------------------------------


@dataclass(frozen=True)
class ReportTask:
    """One log to reduce to the WTA report's columns."""

    path: str
    index: int
    num_modes: int
    nms_distance: float


def report_log(task: ReportTask) -> tuple:
    """Read one log; return its WTA report columns and counts (a task: runs on a worker)."""
    from wta_pruner.tooling.mcap_log import LogReader
    from wta_pruner.workbench.log_truth import batches_with_truth
    from wta_pruner.workbench.scoring import wta_report_columns
    counts = {}
    columns = wta_report_columns(batches_with_truth(LogReader(task.path), counts=counts,
                                                    group=str(task.index)),
                                 task.num_modes, task.nms_distance)
    return columns, counts


def wta_report_of_logs(paths, num_modes: int = 5, nms_distance: float = 1.0,
                       counts: Optional[dict] = None) -> dict:
    """
    Return the WTA failure report of logs (per-agent columns, one task per log).

    ``counts`` gets the readers' counts, summed. ValueError when no log has a forecast
    with ground truth.
    """
    from wta_pruner.workbench.scoring import wta_report_from_columns
    paths, duplicates = distinct_logs(list(paths))
    counts = {} if counts is None else counts
    tasks = [ReportTask(path, index, num_modes, nms_distance)
             for index, path in enumerate(paths)]
    values, _ = run_over_logs(report_log, tasks, paths, 'wta-report',
                              duplicates=duplicates)
    for _, (_, log_counts) in values:
        add_counts(counts, log_counts)
    named = ', '.join(paths) if len(paths) <= 3 else f'{len(paths)} logs'
    return wta_report_from_columns([columns for _, (columns, _) in values], num_modes,
                                   nms_distance, counts, named)


# --- a simulated fleet ----------------------------------------------------------------


@dataclass(frozen=True)
class SimulateTask:
    """One simulated log to write."""

    path: str
    seed: int
    duration_s: float


def simulate_log(task: SimulateTask) -> int:
    """Write one simulated log (a task: runs on a worker); return its forecast messages."""
    from wta_pruner.tooling.simulated_log import write_simulated_log
    from wta_pruner.tooling.simulation import SimulationConfig
    temporary = task.path + '.tmp.mcap'
    counts = {}
    write_simulated_log(temporary, SimulationConfig(seed=task.seed, duration_s=task.duration_s),
                        counts=counts)
    os.replace(temporary, task.path)
    return counts['forecasts']


def simulate_fleet(folder: str, logs: int, seed: int = 0, duration_s: float = 20.0,
                   stream=None) -> str:
    """
    Write ``logs`` simulated logs (seeds ``seed``...) and ``manifest.txt`` into ``folder``.

    ValueError for a duration whose scenes hold no forecast. A log that holds none
    all the same (no vehicle with a whole future) is said, and left out of the
    manifest: every command would refuse it.
    """
    from wta_pruner.tooling.simulation import check_scene_duration
    check_scene_duration(duration_s)
    stream = sys.stderr if stream is None else stream
    os.makedirs(folder, exist_ok=True)
    names = [f'sim_{seed + number:06d}.mcap' for number in range(logs)]
    tasks = [SimulateTask(os.path.join(folder, name), seed + number, duration_s)
             for number, name in enumerate(names)]
    engine = engines.active()
    started = time.perf_counter()
    results = engine.run_all(simulate_log, tasks, label='simulate-fleet: logs')
    failed = [(task.path, result.error) for task, result in zip(tasks, results) if not result.ok]
    for path, error in failed:
        print(f'wta_pruner simulate-fleet: failed {path}: {error}', file=stream)
    empty = [name for name, result in zip(names, results) if result.ok and not result.value]
    manifest = os.path.join(folder, 'manifest.txt')
    with open(manifest, 'w', encoding='utf-8') as out:
        out.write(''.join(f'{name}\n' for name, result in zip(names, results)
                          if result.ok and result.value))
    forecasts = sum(result.value for result in results if result.ok)
    text = (f'wrote {logs - len(failed)} simulated logs (seeds {seed}..{seed + logs - 1}, '
            f'{duration_s:g} s each, {forecasts} forecast messages) and {manifest}; '
            f'{len(failed)} failed; ')
    if empty:
        shown = ', '.join(empty[:3]) + (f' and {len(empty) - 3} more' if len(empty) > 3 else '')
        text += (f'{len(empty)} hold no forecast ({shown}: no vehicle with its whole future '
                 'in the scene), left out of the manifest; ')
    return text + f'{engine.describe()}; {time.perf_counter() - started:.1f} s'

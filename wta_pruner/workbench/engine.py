"""
The offline tools' engine: Dask's distributed scheduler, or the calling process.

Every offline command that works on many logs or many trainings (``evaluate``,
``fit-em``, ``wta-report``, ``eth-ucy``, ``highway``, ``simulate-fleet``) hands its
independent tasks to :meth:`Engine.run_all`. By default (``--workers``, one per core) the
command starts a local cluster of worker processes, one thread each, and stops it when
done; ``--scheduler ADDRESS`` joins a cluster that is already running (``dask scheduler``
and ``dask worker`` on the team's machines, dask-jobqueue on SLURM/PBS, dask-kubernetes),
whose workers must have this package installed and see the same paths. ``--workers 0``
runs the tasks one after another in the calling process, with no engine at all.

Dask is an optional dependency of the tools (tools/requirements.in), never of the node:
it is imported here only when a cluster is asked for, and its absence is one line
(:data:`MISSING`). Why Dask and not Ray: docs/fleet.md.

A task is a module-level function and one item. What it raises is caught on the worker
and comes back as that item's one-line error (a damaged log fails alone, and is not
retried: it would fail again). A worker that dies is replaced by its nanny, and the
scheduler runs the tasks it held again elsewhere (up to ``allowed-failures`` times);
results are gathered as they finish, so a death costs at most the tasks on that worker.
Each result carries the worker's peak resident memory so far (``ru_maxrss``), which the
summary reports per worker.
"""

from contextlib import contextmanager
from dataclasses import dataclass
import importlib.util
import logging
import os
import resource
import socket
import struct
import sys
import threading
import time
from typing import Any, Callable, List, Optional

from wta_pruner.pruner.errors import one_line
from wta_pruner.tooling.processes import local_cores

MISSING = ("the engine for --workers/--scheduler is Dask's distributed scheduler, which is "
           'not installed: pip install distributed (or --workers 0 to run in this process)')
# Below this many tasks the default is this process: starting a cluster costs ~3 s.
MIN_TASKS_FOR_CLUSTER = 8
# Times a task may be on a worker that dies before the run gives it up.
ALLOWED_FAILURES = 3
# Set in each worker process before it starts (its math libraries read them then).
WORKER_ENVIRONMENT = {'OMP_NUM_THREADS': 1, 'MKL_NUM_THREADS': 1, 'OPENBLAS_NUM_THREADS': 1}
# How long a scheduler that answers may take to complete the handshake (a busy one).
SCHEDULER_TIMEOUT_S = 60.0
# How long to wait for a TCP connection to the scheduler's port: nothing listening is
# refused at once; this bounds a host that drops the connection silently.
CONNECT_PROBE_S = 4.0
DASK_PORT = 8786  # Dask's default scheduler port, for an address without one
# A Dask server writes its handshake first: a few hundred bytes, framed by their length
# (8 bytes). How long to wait for them before Dask's client writes its own, and the
# most a handshake's length may say.
HANDSHAKE_GRACE_S = 2.0
HANDSHAKE_MAX_BYTES = 1 << 20
# What one local worker is given room for: its process and nanny, and one log's work
# (evaluate of 20 s simulated logs peaked at 108 MiB a worker; a large log takes more).
WORKER_MEMORY_MIB = 512


class EngineError(ValueError):
    """The engine cannot start or is not installed; one line for the user."""


class StopRun(Exception):
    """
    A task's failure that every other task would meet too (its output folder is full).

    Raised in a task, it ends the whole run at once: the tasks not yet run are not
    started (on a cluster, cancelled), and the result says why (``TaskResult.stop``).
    """


def available_memory_mib() -> Optional[float]:
    """Return the memory this process could still take, MiB (cgroup limit too), or None."""
    found = []
    try:
        with open('/proc/meminfo', encoding='ascii') as stream:
            for line in stream:
                if line.startswith('MemAvailable:'):
                    found.append(int(line.split()[1]) / 1024.0)
    except (OSError, ValueError, IndexError):
        pass
    # A container's limit, less what it uses: cgroup v2, then v1 (no limit: huge).
    for limit_file, used_file in (('memory.max', 'memory.current'),
                                  ('memory/memory.limit_in_bytes',
                                   'memory/memory.usage_in_bytes')):
        try:
            with open(f'/sys/fs/cgroup/{limit_file}', encoding='ascii') as stream:
                limit = stream.read().strip()
            with open(f'/sys/fs/cgroup/{used_file}', encoding='ascii') as stream:
                used = int(stream.read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 1 << 60:
            found.append((int(limit) - used) / 2 ** 20)
        break
    return min(found) if found else None


def local_worker_limit() -> tuple:
    """Return (most local workers worth starting, why): one per core, within memory."""
    cores = local_cores()
    memory = available_memory_mib()
    by_memory = cores if memory is None else max(1, int(memory // WORKER_MEMORY_MIB))
    if by_memory < cores:
        return by_memory, (f'memory for {by_memory} ({memory:.0f} MiB available, '
                           f'{WORKER_MEMORY_MIB} MiB a worker) on {cores} cores')
    return cores, f'{cores} core(s)'


def _probe_scheduler(address: str) -> None:
    """
    Fail at once, in one line, when nothing listens at ``address`` or it is not Dask.

    A host where nothing listens refuses the connection at once, while a busy
    scheduler's kernel still accepts it: only the first is cut short here. A server
    that writes first, and not a Dask handshake (an SSH banner), or closes the
    connection, is no scheduler; one that is silent may be a busy scheduler, and is left
    to Dask's client.
    """
    scheme, _, location = address.rpartition('://')
    if scheme not in ('', 'tcp', 'tls'):
        return  # another transport (inproc, ucx): Dask's own connect decides
    host, _, port = location.rpartition(':')
    if not host or not port.isdigit():  # no port: Dask's default
        host, port = location, str(DASK_PORT)
    host = host.strip('[]')
    try:
        connection = socket.create_connection((host, int(port)), timeout=CONNECT_PROBE_S)
    except socket.timeout:
        raise EngineError(f'cannot reach the Dask scheduler at {address}: no answer to '
                          f'a connection within {CONNECT_PROBE_S:g} s') from None
    except OSError as error:
        reason = error.strerror or one_line(error)
        raise EngineError(f'cannot reach the Dask scheduler at {address}: {reason} '
                          '(is a scheduler running there?)') from None
    with connection:
        if scheme == 'tls':
            return  # the server waits for the TLS hello: nothing to read yet
        first = b''
        connection.settimeout(HANDSHAKE_GRACE_S)
        try:
            while len(first) < 8:
                part = connection.recv(8 - len(first))
                if not part:
                    break
                first += part
        except socket.timeout:
            if not first:
                return  # silent: busy, or waiting for the client to speak
        except OSError:
            pass  # reset: as closed
    if len(first) < 8 or struct.unpack('<Q', first)[0] > HANDSHAKE_MAX_BYTES:
        raise EngineError(f'{address} answered, but not as a Dask scheduler ('
                          + ('it closed the connection' if not first else
                             f'its first bytes: {first!r}') + ')')


def _connect_client(distributed, address: str):
    """
    Return a Dask client of the scheduler at ``address``, or raise within the timeout.

    Dask's client waits for the scheduler's handshake without a limit; a server that
    accepts and never answers would hold the command for good. The client is made on
    a thread of its own, given :data:`SCHEDULER_TIMEOUT_S` and a little more.
    """
    made = {}

    def connect():
        try:
            made['client'] = distributed.Client(address, timeout=f'{SCHEDULER_TIMEOUT_S:g}s')
        except BaseException as error:  # noqa: B902 - raised again in the caller
            made['error'] = error
    thread = threading.Thread(target=connect, daemon=True, name='wta_pruner_scheduler')
    thread.start()
    thread.join(SCHEDULER_TIMEOUT_S + HANDSHAKE_GRACE_S)
    if thread.is_alive():
        raise EngineError(f'no answer from the Dask scheduler at {address} within '
                          f'{SCHEDULER_TIMEOUT_S:g} s (busy for that long, or not a Dask '
                          'scheduler)')
    if 'error' in made:
        raise made['error']
    return made['client']


@dataclass
class TaskResult:
    """What became of one item: its value, or its one-line error."""

    index: int
    value: Any = None
    error: Optional[str] = None
    worker: str = ''
    peak_rss_mib: float = 0.0
    seconds: float = 0.0
    stop: bool = False  # the error is a StopRun: the run ended at this task

    @property
    def ok(self) -> bool:
        """Return whether the task gave a value."""
        return self.error is None


def task_error_line(error: BaseException) -> str:
    """Return a task's exception as one line: a LogError's own line (it names the file)."""
    from wta_pruner.pruner.errors import one_line as typed_line
    from wta_pruner.tooling.mcap_log import LogError
    text = str(error).strip().splitlines()
    return text[0] if isinstance(error, LogError) and text else typed_line(error)


def run_task(func: Callable, index: int, item, reraise: bool = False) -> TaskResult:
    """Run ``func(item)`` and catch what it raises (unless ``reraise``); runs on the worker."""
    started = time.perf_counter()
    stop = False
    try:
        value, error = func(item), None
    except StopRun as caught:  # every other task would fail the same way
        value, error, stop = None, str(caught).strip().splitlines()[0], True
    except Exception as caught:  # noqa: B902 - every failure of one item is that item's
        if reraise:
            raise
        value, error = None, task_error_line(caught)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    return TaskResult(index=index, value=value, error=error,
                      worker=f'{os.uname().nodename}:{os.getpid()}', peak_rss_mib=peak,
                      seconds=time.perf_counter() - started, stop=stop)


class Progress:
    """One line on stderr over the tasks: done of total, failed, elapsed."""

    def __init__(self, label: str, total: int, stream=None, enabled: bool = True) -> None:
        self.label, self.total, self.done, self.failed = label, total, 0, 0
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled and total > 0
        self.started = time.monotonic()
        self._last = 0.0
        self._tty = getattr(self.stream, 'isatty', lambda: False)()

    def line(self) -> str:
        """Return the progress line."""
        width = 24
        filled = int(width * self.done / max(self.total, 1))
        return (f'{self.label} [{"#" * filled}{"." * (width - filled)}] {self.done}/'
                f'{self.total}, {self.failed} failed, {time.monotonic() - self.started:.0f} s')

    def advance(self, failed: int, done: int = 1) -> None:
        """Count finished items and redraw (a terminal) or print now and then (a file)."""
        self.done += done
        self.failed += int(failed)
        if not self.enabled:
            return
        now = time.monotonic()
        if self._tty:
            self.stream.write('\r' + self.line())
            if self.done == self.total:
                self.stream.write('\n')
        elif self.done == self.total or now - self._last >= 10.0:
            self.stream.write(self.line() + '\n')
            self._last = now
        self.stream.flush()


class Engine:
    """
    Where tasks run: a local cluster, a cluster at an address, or this process.

    ``workers``: None for one per core, 0 for this process; ``scheduler``: the address
    of a running Dask scheduler (then ``workers`` is ignored); ``scratch``: a folder the
    workers and this process share, for what tasks write (fit-em's shards). Use as a
    context manager; the cluster starts on entry and stops on exit. Entered again while
    started (:func:`using` an engine already in a ``with``), it is the same cluster, and
    only the outermost exit stops it.
    """

    def __init__(self, workers: Optional[int] = 0, scheduler: Optional[str] = None,
                 memory_limit: Optional[str] = None, progress=None,
                 scratch: Optional[str] = None) -> None:
        if workers is not None and workers < 0:
            raise EngineError(f'--workers must be >= 0, got {workers}')
        self.scheduler = scheduler
        self.workers = local_cores() if workers is None and not scheduler else workers
        if self.workers and not scheduler:
            # More worker processes than cores gain nothing and, past memory, fail;
            # 64 on 2 cores hung in start-up and tore down with tracebacks.
            most, why = local_worker_limit()
            if self.workers > most:
                print(f'note: --workers {self.workers} capped at {most}: {why}',
                      file=sys.stderr if progress is None else progress)
                self.workers = most
        self.memory_limit = memory_limit
        self.scratch = scratch  # a folder the workers and this process share, or None
        self.progress_stream = progress
        self.client = None
        self._cluster = None
        self.peaks = {}  # worker -> peak resident MiB seen in its results
        self.started_s = 0.0
        self._entered = 0  # nested with blocks: a second start would leak the first

    @property
    def in_process(self) -> bool:
        """Return whether tasks run in this process (no engine)."""
        return not self.scheduler and not self.workers

    def __enter__(self) -> 'Engine':
        if self.in_process:
            return self
        if self._entered:
            self._entered += 1
            return self
        started = time.perf_counter()
        try:
            import distributed
        except ImportError:
            raise EngineError(MISSING) from None
        import dask
        dask.config.set({'distributed.scheduler.allowed-failures': ALLOWED_FAILURES,
                         # Give a busy worker or scheduler time to answer.
                         'distributed.comm.timeouts.connect': f'{SCHEDULER_TIMEOUT_S:g}s',
                         # One thread per worker for the math libraries, as Dask sets, but
                         # not its MALLOC_TRIM_THRESHOLD_=65536: trimming the heap at every
                         # free made training page-fault ~50x as often here (126 million
                         # minor faults, 220 s of system time for eth-ucy --scenes hotel
                         # --seeds 0 1, against 2.6 million and 29 s in one process).
                         'distributed.nanny.pre-spawn-environ': WORKER_ENVIRONMENT})
        try:
            if self.scheduler:
                _probe_scheduler(self.scheduler)
                self.client = _connect_client(distributed, self.scheduler)
                self.workers = len(self.client.scheduler_info()['workers'])
            else:
                self._cluster = distributed.LocalCluster(
                    n_workers=self.workers, threads_per_worker=1, processes=True,
                    dashboard_address=':0', worker_dashboard_address=None,
                    memory_limit=self.memory_limit or 'auto', silence_logs=logging.ERROR)
                self.client = distributed.Client(self._cluster)
        except EngineError:
            self.close()
            raise
        except MemoryError:  # the first bytes read as a frame length: EiB (HTTP, SSH)
            self.close()
            raise EngineError(f'{self.scheduler} answered, but not as a Dask scheduler '
                              "(its reply is not Dask's protocol)") from None
        except Exception as error:  # noqa: B902 - OSError, TimeoutError, comm errors
            self.close()
            where = f'the Dask scheduler at {self.scheduler}' if self.scheduler else \
                'a local Dask cluster'
            raise EngineError(f'cannot start or reach {where}: '
                              f'{task_error_line(error)}') from None
        self.started_s = time.perf_counter() - started
        self._entered = 1
        return self

    def __exit__(self, *exc_info) -> None:
        self._entered = max(0, self._entered - 1)
        if not self._entered:
            self.close()

    def close(self) -> None:
        """Stop the local cluster (a joined cluster is left running)."""
        self._entered = 0
        if self.client is not None:
            self.client.close()
            self.client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def describe(self) -> str:
        """Say where the tasks ran."""
        if self.in_process:
            return 'in this process'
        if self.scheduler:
            return f'{self.workers} worker(s) of the cluster at {self.scheduler}'
        return f'a local cluster of {self.workers} worker(s), one thread each'

    def run_all(self, func: Callable, items: list, label: str = 'tasks',
                show_progress: Optional[bool] = None, sizes: Optional[list] = None,
                failures: Optional[Callable] = None) -> List[TaskResult]:
        """
        Run ``func`` on every item; return the results in the items' order.

        A task that raises :class:`StopRun` ends the run: the items not yet run are not
        (on a cluster they are cancelled; one running then finishes unheard), and their
        results say so. ``func`` must be importable by the workers (a
        module-level function). One
        progress line (on a cluster by default, in process when ``show_progress``) over
        the items, or over what they hold: ``sizes`` (how many each item counts for)
        and ``failures`` (result -> how many of those failed).
        """
        items = list(items)
        sizes = [1] * len(items) if sizes is None else list(sizes)
        failures = failures or (lambda result: int(not result.ok))
        show = (not self.in_process) if show_progress is None else show_progress
        progress = Progress(label, sum(sizes), self.progress_stream, show)
        results: List[Optional[TaskResult]] = [None] * len(items)
        if self.in_process:
            debug = bool(os.environ.get('WTA_PRUNER_DEBUG'))  # the traceback, as main() shows
            for index, item in enumerate(items):
                results[index] = run_task(func, index, item, reraise=debug)
                progress.advance(failures(results[index]), sizes[index])
                if results[index].stop:
                    break
        else:
            from distributed import as_completed
            futures = self.client.map(run_task, [func] * len(items), range(len(items)), items,
                                      pure=False)
            where = {future.key: index for index, future in enumerate(futures)}
            for future in as_completed(futures):
                index = where[future.key]
                try:
                    results[index] = future.result()
                except Exception as error:  # noqa: B902 - KilledWorker, lost connection
                    results[index] = TaskResult(index=index, error=f'worker lost: '
                                                f'{task_error_line(error)}')
                future.release()  # the result is here now: a later death cannot lose it
                progress.advance(failures(results[index]), sizes[index])
                if results[index].stop:
                    self.client.cancel([f for i, f in enumerate(futures)
                                        if results[i] is None])
                    break
        stopped = next((r for r in results if r is not None and r.stop), None)
        for index, result in enumerate(results):
            if result is None:  # not run, or cancelled: another task stopped the run
                results[index] = TaskResult(index=index,
                                            error=f'stopped, not run: {stopped.error}')
        for result in results:
            if result.worker:
                self.peaks[result.worker] = max(self.peaks.get(result.worker, 0.0),
                                                result.peak_rss_mib)
        return results

    def memory_summary(self) -> str:
        """Return the peak resident memory per worker process seen, in MiB."""
        if not self.peaks:
            return 'no tasks ran'
        peaks = sorted(self.peaks.values())
        return (f'peak resident memory per worker process {peaks[0]:.0f}-{peaks[-1]:.0f} MiB '
                f'({len(peaks)} process(es))')


_ACTIVE: List[Engine] = []


@contextmanager
def using(engine: Engine):
    """Make ``engine`` the one :func:`active` returns inside the block, started."""
    with engine:
        _ACTIVE.append(engine)
        try:
            yield engine
        finally:
            _ACTIVE.pop()


def active() -> Engine:
    """Return the engine of the innermost :func:`using` block, else this process."""
    return _ACTIVE[-1] if _ACTIVE else Engine(workers=0)


def add_engine_options(parser, min_tasks: int = MIN_TASKS_FOR_CLUSTER) -> None:
    """Register ``--workers`` and ``--scheduler`` on a command's parser."""
    parser.add_argument('--workers', type=int, default=None, metavar='N',
                        help='local worker processes, one thread each (default: one per '
                             f'core, or this process for fewer than {min_tasks} tasks; 0: '
                             'this process, no engine)')
    parser.add_argument('--scheduler', metavar='ADDRESS',
                        help='join the Dask cluster at ADDRESS (tcp://host:8786) instead')


def engine_for(args, tasks: int, min_tasks: int = MIN_TASKS_FOR_CLUSTER) -> Engine:
    """
    Return the engine ``--workers``/``--scheduler`` ask for, for ``tasks`` tasks.

    By default a local cluster of one worker per core (no more than the tasks), or this
    process for fewer than ``min_tasks`` tasks.
    """
    workers = getattr(args, 'workers', 0)
    scheduler = getattr(args, 'scheduler', None)
    if workers is None and not scheduler:
        workers = min(local_cores(), tasks) if tasks >= min_tasks else 0
        if workers and importlib.util.find_spec('distributed') is None:
            # Not asked for: the engine is optional (a rosdep install has no Dask).
            print('note: Dask is not installed, so the logs are read in this process '
                  '(pip install distributed for one worker per core)', file=sys.stderr)
            workers = 0
    return Engine(workers=workers, scheduler=scheduler, scratch=getattr(args, 'shards', None))

"""Logs as a dataset on the engine: the same rows and head on 1 or 2 workers, failures."""

import ast
import contextlib
import io
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench import engine as engines
from wta_pruner.workbench import fleet
from wta_pruner.workbench.log_truth import logs_with_truth
from wta_pruner.workbench.scoring import score_batches, summarise

ROOT = pathlib.Path(__file__).resolve().parents[1]
TEST_DIR = str(pathlib.Path(__file__).resolve().parent)
SLOW = pytest.mark.slow  # local clusters of worker processes (the experiment: training)
SETTINGS = {'num_modes': 5, 'nms_distance': 1.0, 'miss_rate': 'waymo', 'sigma_m': 1.0,
            'merge_max_iterations': 10, 'merge_seeding': 'nms'}


@pytest.fixture(scope='module')
def logs(tmp_path_factory):
    """Three small simulated logs, a damaged one and a manifest naming a missing one."""
    root = tmp_path_factory.mktemp('fleet')
    paths = []
    for seed in (1, 2, 3):
        paths.append(str(root / f'sim_{seed}.mcap'))
        write_simulated_log(paths[-1], SimulationConfig(seed=seed, duration_s=6.0))
    damaged = root / 'damaged.mcap'
    damaged.write_bytes(open(paths[0], 'rb').read()[:4000])
    manifest = root / 'manifest.txt'
    manifest.write_text('# the fleet\nsim_1.mcap\n\ndamaged.mcap\nsim_2.mcap\nmissing.mcap\n'
                        f'{paths[2]}\n')
    return {'root': root, 'good': paths, 'damaged': str(damaged), 'manifest': str(manifest)}


@pytest.fixture(scope='module')
def clusters():
    """Local clusters of one and of two workers, started once for the module."""
    with engines.Engine(workers=1) as one, engines.Engine(workers=2) as two:
        yield {1: one, 2: two}


def _scored(paths, engine, head=None):
    with engines.using(engine) if not engine.in_process else contextlib.nullcontext():
        collected, summary = fleet.score_logs(paths, head=head, **SETTINGS)
    return collected, summary


def _rows(collected):
    return {label: row.arrays() for label, row in collected.rows.items()}


def _assert_rows_equal(a, b):
    assert list(a) == list(b)
    for label in a:
        (columns_a, groups_a, rescored_a), (columns_b, groups_b, rescored_b) = a[label], b[label]
        assert np.array_equal(groups_a, groups_b), label
        for key in columns_a:  # bit for bit, NaN where NaN
            assert columns_a[key].tobytes() == columns_b[key].tobytes(), (label, key)
        assert (rescored_a is None) == (rescored_b is None)
        if rescored_a is not None:
            assert np.array_equal(rescored_a, rescored_b)


def test_manifest_folder_and_file_expand_in_a_fixed_order(logs):
    root = logs['root']
    assert fleet.expand_logs([logs['manifest']]) == [
        str(root / 'sim_1.mcap'), str(root / 'damaged.mcap'), str(root / 'sim_2.mcap'),
        str(root / 'missing.mcap'), logs['good'][2]]
    assert fleet.expand_logs([str(root)]) == sorted(logs['good'] + [logs['damaged']])
    assert fleet.expand_logs([logs['good'][1], str(root / 'none.mcap')]) == [
        logs['good'][1], str(root / 'none.mcap')]
    binary = root / 'binary.bin'
    binary.write_bytes(b'\xff\xfe\x00' * 10)
    from wta_pruner.tooling.mcap_log import LogError
    with pytest.raises(LogError, match='neither an MCAP log nor a manifest'):
        fleet.expand_logs([str(binary)])
    (root / 'empty_folder').mkdir(exist_ok=True)
    with pytest.raises(LogError, match='without .mcap logs'):
        fleet.expand_logs([str(root / 'empty_folder')])


@SLOW
def test_evaluate_rows_are_bitwise_equal_on_one_and_two_workers_and_in_turn(logs, clusters):
    from wta_pruner.pruner.em_head import EmHead, HeadConfig
    head = EmHead.identity(HeadConfig(num_modes=64, num_steps=25, step_s=0.2))
    paths = logs['good']
    clients = [engine.client for engine in clusters.values()]
    by_engine = {name: _scored(paths, engine, head)
                 for name, engine in [('process', engines.Engine(workers=0))]
                 + list(clusters.items())}
    # As every log read in turn into one process before the engine (track ids index:id).
    counts = {}
    reference = score_batches(logs_with_truth(paths, counts=counts), counts, head=head,
                              **SETTINGS)
    # Each with block ran on the module's clusters, started once, and left them running.
    assert [engine.client for engine in clusters.values()] == clients
    for name, (collected, summary) in by_engine.items():
        _assert_rows_equal(_rows(collected), _rows(reference))
        assert collected.counts['agents'] == reference.counts['agents'] > 0, name
        assert collected.counts['tracks'] == reference.counts['tracks']
        assert collected.counts['rescored'] == reference.counts['agents']
        assert summary.skipped == {}
    tables = [json.dumps(summarise(collected, 50, 0), sort_keys=True)
              for collected, _ in by_engine.values()]
    assert tables[0] == tables[1] == tables[2]
    assert len(by_engine[2][1].peak_rss_mib) == 2  # both workers took logs


@SLOW
def test_fit_em_gives_the_same_head_on_one_and_two_workers(logs, clusters, tmp_path):
    from wta_pruner.workbench.log_commands import fit_em_logs
    from wta_pruner.pruner.checkpoint import WEIGHTS_FILE
    heads = {}
    # In memory, and read from the shards a chunk at a time (4 MB: some 15 forecasts).
    for workers, engine in clusters.items():
        for memory_mb in (None, 4):
            folder = tmp_path / f'head_{workers}_{memory_mb}'
            out = io.StringIO()
            with engines.using(engine):
                fit_em_logs(logs['good'], str(folder), epochs=2, temperatures=[3.0],
                            targets=['posterior'], out=out, memory_mb=memory_mb, folds=1)
            assert ('at a time (--memory 4 MB)' in out.getvalue()) == bool(memory_mb)
            config = json.loads((folder / 'head.json').read_text())['config']
            heads[workers, memory_mb] = (config['data_hash'],
                                         (folder / WEIGHTS_FILE).read_bytes(),
                                         config['training']['chosen'])
    for memory_mb in (None, 4):
        assert heads[1, memory_mb][0] and heads[1, memory_mb] == heads[2, memory_mb]
    assert heads[1, None][0] == heads[1, 4][0]  # the same data, whatever the limit
    # The shards read back are the data a single process stacks from the logs in turn.
    from wta_pruner.workbench.em_fit import head_data
    direct, left_out = head_data(logs_with_truth(logs['good']))
    with engines.using(clusters[2]):
        sharded, sharded_left_out = fleet.head_data_of_logs(logs['good'],
                                                            folder=str(tmp_path / 'shards'))
    assert sharded.digest() == direct.digest() and left_out == sharded_left_out
    for name in fleet.HEAD_FIELDS:
        a, b = getattr(direct, name), getattr(sharded, name)
        assert (a is None and b is None) or (a.dtype == b.dtype and np.array_equal(a, b))
    assert sorted(os.listdir(tmp_path / 'shards')) == [f'{i:07d}_0_0000.npz' for i in range(3)]


def test_consecutive_small_logs_share_a_task_up_to_a_size(tmp_path, monkeypatch):
    sizes = [10, 10, 10, 50, 10, 10, 10, 10, 10, 10]
    paths = []
    for index, size in enumerate(sizes):
        paths.append(str(tmp_path / f'{index}.mcap'))
        open(paths[-1], 'wb').write(b'x' * size)
    monkeypatch.setattr(fleet, 'TASK_BYTES', 60)
    assert fleet.log_batches(paths, workers=1) == [[0, 1, 2], [3, 4], [5, 6, 7], [8, 9]]
    assert fleet.log_batches(paths + ['missing.mcap'], workers=10) == [[i] for i in range(11)]


@SLOW
def test_a_damaged_or_missing_log_is_reported_and_skipped(logs, tmp_path, monkeypatch):
    from wta_pruner.cli.main import main
    monkeypatch.setattr(fleet, 'TASKS_PER_WORKER', 1)  # tasks of 3 and 2 logs: they share
    out, errors = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(errors):
        code = main(['evaluate', logs['manifest'], '--bootstrap', '20', '--workers', '2',
                     '--json', str(tmp_path / 'result.json')])
    assert code == 0, errors.getvalue()
    lines = errors.getvalue().splitlines()
    skipped = [line for line in lines if line.startswith('wta_pruner evaluate: skipped ')]
    assert len(skipped) == 2 and all('error:' not in line for line in lines)
    assert logs['damaged'] in skipped[0] and 'not a readable MCAP file' in skipped[0]
    assert str(logs['root'] / 'missing.mcap') in skipped[1] and 'no such file' in skipped[1]
    assert any(line.startswith('evaluate: 3 of 5 logs read, skipped 1 not a readable MCAP '
                               'file, 1 no such file; a local cluster of 2 worker(s)')
               for line in lines), lines
    result = json.loads((tmp_path / 'result.json').read_text())
    assert result['fleet']['skipped_by_reason'] == {'not a readable MCAP file': 1,
                                                    'no such file': 1}
    assert result['counts']['logs'] == 3
    # Every log damaged: one line and exit status 2, as for a single log.
    errors = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
        code = main(['fit-em', logs['damaged'], '--out', str(tmp_path / 'head')])
    assert code == 2
    assert errors.getvalue().splitlines() == [
        line for line in errors.getvalue().splitlines()
        if line.startswith(f'wta_pruner fit-em: error: {logs["damaged"]}: ')] != []


def record_and_die_once(item) -> int:
    """Append the item to its log; on the first run of the item marked, kill this worker."""
    folder, index, victim = item
    with open(os.path.join(folder, f'ran_{index}'), 'a') as stream:
        stream.write('x')
    marker = os.path.join(folder, 'killed')
    if index == victim and not os.path.exists(marker):
        open(marker, 'w').close()
        os.kill(os.getpid(), signal.SIGKILL)
    return index * index


def record_and_stop_the_run(item) -> int:
    """Record the item; the one marked raises StopRun (a full disk every task would hit)."""
    folder, index, stopper = item
    time.sleep(0.2)
    open(os.path.join(folder, f'ran_{index}'), 'w').close()
    if index == stopper:
        raise engines.StopRun('the folder is full')
    return index


@SLOW
def test_a_task_that_stops_the_run_cancels_the_rest_on_a_cluster(tmp_path, monkeypatch):
    monkeypatch.setenv('PYTHONPATH', TEST_DIR + os.pathsep + os.environ.get('PYTHONPATH', ''))
    items = [(str(tmp_path), index, 1) for index in range(12)]
    with engines.Engine(workers=1) as engine:
        results = engine.run_all(record_and_stop_the_run, items, show_progress=False)
    assert results[0].value == 0 and results[1].stop and results[1].error == (
        'the folder is full')
    not_run = [r for r in results if r.error == 'stopped, not run: the folder is full']
    assert len(not_run) >= 6, [r.error for r in results]
    # At most the one task running when the run stopped ran unheard.
    assert 12 - len(not_run) <= len(list(tmp_path.glob('ran_*'))) <= 13 - len(not_run)


@SLOW
def test_a_killed_worker_costs_a_retry_of_its_task_not_the_run(tmp_path, monkeypatch):
    # The workers import this module to run its function: put the tests on their path.
    monkeypatch.setenv('PYTHONPATH', TEST_DIR + os.pathsep + os.environ.get('PYTHONPATH', ''))
    items = [(str(tmp_path), index, 3) for index in range(8)]
    with engines.Engine(workers=2) as engine:
        results = engine.run_all(record_and_die_once, items, show_progress=False)
    assert [r.value for r in results] == [i * i for i in range(8)]
    assert all(r.ok for r in results)
    runs = {index: len((tmp_path / f'ran_{index}').read_text()) for index in range(8)}
    assert runs[3] == 2  # killed once, run again on a worker that lived
    assert sum(runs.values()) <= len(items) + 2, runs  # at most the dead worker's tasks again


def test_the_engine_is_an_optional_dependency_of_the_tools_only():
    runtime = [*(ROOT / 'wta_pruner' / 'pruner').rglob('*.py'),
               *(ROOT / 'wta_pruner' / 'ros').rglob('*.py')]
    for path in runtime:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                     else [node.module or ''] if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                assert name.split('.')[0] not in ('dask', 'distributed'), path
                assert not name.startswith(('wta_pruner.workbench.engine',
                                            'wta_pruner.workbench.fleet')), path
    package = (ROOT / 'package.xml').read_text()
    assert 'dask' not in package and 'distributed' not in package
    requirements = (ROOT / 'tools' / 'requirements.in').read_text().split()
    assert 'distributed' in requirements


def test_without_dask_a_cluster_is_one_line_and_in_process_still_runs(logs, monkeypatch):
    import builtins
    real_import = builtins.__import__

    def no_dask(name, *args, **kwargs):
        if name.split('.')[0] in ('dask', 'distributed'):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)
    monkeypatch.setattr(builtins, '__import__', no_dask)
    with pytest.raises(engines.EngineError) as caught:
        engines.Engine(workers=2).__enter__()
    assert '\n' not in str(caught.value) and 'pip install distributed' in str(caught.value)
    collected, _ = _scored(logs['good'][:1], engines.Engine(workers=0))
    assert collected.counts['agents'] > 0


@SLOW
def test_experiment_runs_on_two_workers_give_what_they_give_in_turn(tmp_path):
    # Each command in a process of its own, as a user runs it: the math libraries' settings
    # must be made before torch first computes (reproducible.py), which this process is past.
    options = ['highway', '--duration', '40', '--epochs', '1', '--hidden', '8', '--seeds',
               '0', '1', '--no-em', '--no-finetune']
    # Both at once: one computes while the other starts up or waits on its cluster, and a
    # busy machine must not change what a seed gives. Stderr to files: no pipe fills up.
    runs = {}
    for workers in ('0', '2'):
        with open(tmp_path / f'stderr_{workers}.txt', 'w') as stream:
            runs[workers] = subprocess.Popen(
                [sys.executable, '-m', 'wta_pruner.cli.main'] + options + [
                    '--out', str(tmp_path / workers), '--workers', workers],
                stdout=subprocess.DEVNULL, stderr=stream)
    try:
        for workers, run in runs.items():
            run.wait(timeout=600)
            stderr = (tmp_path / f'stderr_{workers}.txt').read_text()
            assert run.returncode == 0, stderr[-2000:]
            if workers == '2':  # one progress line; each run's training in its own log
                assert 'epoch 1/1' not in stderr and 'runs (scene, seed)' in stderr
                for log in ('highway.log', 'seed_1/highway.log'):
                    assert 'epoch 1/1' in (tmp_path / workers / log).read_text(), log
    finally:
        _stop(list(runs.values()))  # one that timed out, or the other when one failed
    for name in ('wta_failure.json', 'seed_1/wta_failure.json',
                 'highway/model_wta/weights.npz', 'seed_1/highway/model_wta/weights.npz',
                 'seed_1/highway/model_direct/weights.npz'):
        assert (tmp_path / '0' / name).read_bytes() == (tmp_path / '2' / name).read_bytes(), name
    from wta_pruner.tooling.mcap_log import LogReader
    # Every message the same (not the same bytes: CDR's padding bytes are whatever was
    # in memory).
    logs = [[(m.topic, m.log_time_ns, msg) for m, msg in LogReader(str(
        tmp_path / workers / 'seed_1/highway/test_forecasts_wta.mcap')).decoded()]
        for workers in ('0', '2')]
    assert logs[0] == logs[1] and len(logs[0]) > 10


def _scheduler_address(scheduler_file: pathlib.Path, scheduler, timeout_s: float = 60.0):
    """Return the address a scheduler started with --scheduler-file wrote, once written."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and scheduler.poll() is None:
        try:
            return json.loads(scheduler_file.read_text())['address']
        except (OSError, ValueError, KeyError):  # not there yet, or half written
            time.sleep(0.1)
    raise AssertionError(f'the scheduler wrote no address (exit {scheduler.poll()})')


@SLOW
def test_an_existing_cluster_is_joined_by_its_address(logs, tmp_path):
    # A scheduler and two workers started as a team starts them (Dask's own commands),
    # on loopback: evaluate and fit-em join them by --scheduler and give what this
    # process gives alone.
    from wta_pruner.cli.main import main
    from wta_pruner.pruner.checkpoint import WEIGHTS_FILE
    cli = [sys.executable, '-m', 'distributed.cli.']
    quiet = {'stdout': subprocess.DEVNULL, 'stderr': subprocess.DEVNULL}
    # Port 0: the scheduler picks a free one and writes its address to the file.
    scheduler_file = tmp_path / 'scheduler.json'
    scheduler = subprocess.Popen(cli[:2] + [cli[2] + 'dask_scheduler', '--host', '127.0.0.1',
                                            '--port', '0', '--no-dashboard',
                                            '--scheduler-file', str(scheduler_file)], **quiet)
    workers = []
    try:
        address = _scheduler_address(scheduler_file, scheduler)
        for _ in range(2):
            workers.append(subprocess.Popen(
                cli[:2] + [cli[2] + 'dask_worker', address, '--nthreads', '1', '--nworkers',
                           '1', '--no-dashboard', '--host', '127.0.0.1'], **quiet))
        with engines.Engine(scheduler=address) as engine:  # no import of Dask here
            engine.client.wait_for_workers(2, timeout=120)
        results = {}
        for name, options in (('alone', ['--workers', '0']), ('cluster', [
                '--scheduler', address])):
            errors = io.StringIO()
            # A cluster's workers write fit-em's shards where this process reads them.
            shards = ['--shards', str(tmp_path / 'shards')] if name == 'cluster' else []
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(errors):
                assert main(['evaluate', *logs['good'], '--bootstrap', '20', '--json',
                             str(tmp_path / f'{name}.json')] + options) == 0
                # 4 MB (some 15 forecasts a chunk: read from the shards), below the
                # command's floor: through the function the command calls.
                from wta_pruner.workbench.log_commands import fit_em_logs
                with engines.using(engines.Engine(workers=0) if name == 'alone' else
                                   engines.Engine(scheduler=address)):
                    fit_em_logs(logs['good'], str(tmp_path / name), epochs=2,
                                temperatures=[3.0], targets=['posterior'], out=io.StringIO(),
                                shards=shards[1] if shards else None, memory_mb=4,
                                folds=1)
            result = json.loads((tmp_path / f'{name}.json').read_text())
            summary = result.pop('fleet')
            assert summary['skipped'] == 0 and summary['logs'] == len(logs['good']), summary
            results[name] = (json.dumps(result, sort_keys=True),
                             (tmp_path / name / WEIGHTS_FILE).read_bytes(),
                             json.loads((tmp_path / name / 'head.json').read_text())[
                                 'config']['data_hash'])
            if name == 'cluster':
                assert f'2 worker(s) of the cluster at {address}' in errors.getvalue()
        assert results['alone'] == results['cluster']
    finally:
        # The workers first: a worker whose scheduler is gone takes seconds to close.
        for group in (workers, [scheduler]):
            _stop(group)


def _stop(processes):
    """Terminate ``processes`` together; kill any that has not ended within 30 s."""
    for process in processes:
        process.terminate()
    for process in processes:
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _main(argv):
    from wta_pruner.cli.main import main
    out, errors = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(errors):
        code = main(argv)
    return code, out.getvalue(), errors.getvalue()


def test_a_log_named_several_ways_is_read_once(logs, tmp_path, monkeypatch):
    # One file through its name, ./, an absolute path and a symlink (and a relative path
    # from elsewhere): one log, and the summary says how many entries were dropped.
    root = logs['root']
    link = tmp_path / 'link.mcap'
    link.symlink_to(logs['good'][0])
    copy = tmp_path / 'copy.mcap'  # the same bytes at another real path: another log
    copy.write_bytes(pathlib.Path(logs['good'][0]).read_bytes())
    monkeypatch.chdir(tmp_path)
    relative = os.path.relpath(logs['good'][0], tmp_path)
    manifest = root / 'thrice.txt'
    manifest.write_text(f'sim_1.mcap\n./sim_1.mcap\n{logs["good"][0]}\n{link}\n')
    results = {}
    for name, entries in (('once', [logs['good'][0]]), ('named 5 times', [str(manifest),
                                                                          relative])):
        code, _, errors = _main(['evaluate', *entries, '--workers', '0', '--bootstrap', '5',
                                 '--json', str(tmp_path / 'result.json')])
        assert code == 0, errors
        results[name] = json.loads((tmp_path / 'result.json').read_text())
    assert results['named 5 times']['counts'] == results['once']['counts']
    assert results['named 5 times']['fleet']['duplicate_entries_dropped'] == 4
    assert 'evaluate: 1 of 1 logs read, 4 duplicate entries dropped; in this process' in errors
    assert results['named 5 times']['settings']['logs'] == [str(root / 'sim_1.mcap')]
    with engines.using(engines.Engine(workers=0)):
        single = fleet.wta_report_of_logs([logs['good'][0]])
        repeated = fleet.wta_report_of_logs([logs['good'][0], str(link), relative])
        assert repeated == single
        with fleet.head_shards_of_logs([logs['good'][0]]) as (data, _):
            once = len(data)
        with fleet.head_shards_of_logs([logs['good'][0], str(link), relative]) as (data, _):
            assert len(data) == once > 0
        with fleet.head_shards_of_logs([logs['good'][0], str(copy)]) as (data, _):
            assert len(data) == 2 * once  # a copy is another log
    assert fleet.last_summary()['duplicate_entries_dropped'] == 0


def test_skipped_logs_are_counted_after_dropping_duplicates(logs, tmp_path):
    root = logs['root']
    manifest = tmp_path / 'missing_thrice.txt'
    missing = root / 'missing.mcap'
    manifest.write_text(f'{logs["good"][1]}\n{missing}\n{root}/./missing.mcap\n'
                        f'{root}/../{root.name}/missing.mcap\n')
    code, _, errors = _main(['evaluate', str(manifest), '--workers', '0', '--bootstrap', '5'])
    assert code == 0, errors
    lines = errors.splitlines()
    assert [line for line in lines if 'skipped' in line][0] == (
        f'wta_pruner evaluate: skipped {missing}: no such file')
    assert any(line.startswith('evaluate: 1 of 2 logs read, skipped 1 no such file, '
                               '2 duplicate entries dropped; in this process')
               for line in lines), lines


@contextlib.contextmanager
def _tcp_server(answer):
    """Serve TCP on loopback, not as Dask: ``answer(connection)`` for each client."""
    import socket
    import threading
    server = socket.create_server(('127.0.0.1', 0))
    connections = []

    def serve():
        while True:
            try:
                connection, _ = server.accept()
            except OSError:  # closed: the test is over
                return
            connections.append(connection)
            threading.Thread(target=answer, args=(connection,), daemon=True).start()
    threading.Thread(target=serve, daemon=True).start()
    try:
        yield f'tcp://127.0.0.1:{server.getsockname()[1]}'
    finally:
        server.close()
        for connection in connections:
            connection.close()


def _one_error_line(argv, command='evaluate'):
    started = time.monotonic()
    code, _, errors = _main(argv)
    lines = errors.splitlines()
    assert code == 2 and len(lines) == 1, errors
    assert lines[0].startswith(f'wta_pruner {command}: error: '), lines
    return lines[0], time.monotonic() - started


def test_a_scheduler_address_where_nothing_listens_fails_at_once(logs):
    import socket
    with socket.socket() as unused:  # bound, never listening: connections are refused
        unused.bind(('127.0.0.1', 0))
        address = f'tcp://127.0.0.1:{unused.getsockname()[1]}'
        line, seconds = _one_error_line(['evaluate', logs['good'][0], '--scheduler', address])
    assert line.endswith(f'cannot reach the Dask scheduler at {address}: Connection refused '
                         '(is a scheduler running there?)'), line
    assert seconds < 5.0  # it waited 61 s


def test_a_server_that_speaks_first_and_not_dask_is_one_line(logs):
    def banner(connection):
        connection.sendall(b'SSH-2.0-OpenSSH_9.6\r\n')
    with _tcp_server(banner) as address:
        line, _ = _one_error_line(['wta-report', logs['good'][0], '--scheduler', address],
                                  'wta-report')
    assert line.endswith(f'{address} answered, but not as a Dask scheduler (its first '
                         "bytes: b'SSH-2.0-')"), line


@SLOW
def test_a_server_that_answers_dask_with_something_else_is_one_line(logs, monkeypatch):
    # An HTTP server: Dask's handshake gets a 400, whose first 8 bytes read as a frame
    # length of 3 EiB (the 47-line traceback, rc 1). One that never answers: a limit.
    def http(connection):
        connection.recv(4096)
        connection.sendall(b'HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n')
    # Neither writes first: the probe's wait for a first word only delays the outcome.
    monkeypatch.setattr(engines, 'HANDSHAKE_GRACE_S', 0.5)
    with _tcp_server(http) as address:
        line, _ = _one_error_line(['evaluate', logs['good'][0], '--scheduler', address])
    assert line.endswith(f'{address} answered, but not as a Dask scheduler (its reply is '
                         "not Dask's protocol)"), line
    monkeypatch.setattr(engines, 'SCHEDULER_TIMEOUT_S', 1.0)
    with _tcp_server(lambda connection: None) as address:
        line, seconds = _one_error_line(['evaluate', logs['good'][0], '--scheduler',
                                         address])
    assert line.endswith(f'no answer from the Dask scheduler at {address} within 1 s (busy '
                         'for that long, or not a Dask scheduler)'), line
    assert seconds < 30.0  # it waited for ever


@SLOW
def test_a_busy_scheduler_is_waited_for(tmp_path, monkeypatch):
    # A scheduler stopped for longer than the probe waits for its first word (its kernel
    # still accepts connections) is joined once it goes on: the fast failure is for a
    # port where nothing listens.
    monkeypatch.setattr(engines, 'HANDSHAKE_GRACE_S', 0.5)
    stopped_s = engines.HANDSHAKE_GRACE_S + 1.0
    scheduler_file = tmp_path / 'scheduler.json'
    scheduler = subprocess.Popen(
        [sys.executable, '-m', 'distributed.cli.dask_scheduler', '--host', '127.0.0.1',
         '--port', '0', '--no-dashboard', '--scheduler-file', str(scheduler_file)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        address = _scheduler_address(scheduler_file, scheduler)
        scheduler.send_signal(signal.SIGSTOP)
        started = time.monotonic()
        import threading
        timer = threading.Timer(stopped_s, scheduler.send_signal, (signal.SIGCONT,))
        timer.start()
        with engines.Engine(scheduler=address) as engine:
            assert engine.workers == 0 and engine.client is not None
        assert time.monotonic() - started >= stopped_s
        timer.join()
    finally:
        scheduler.send_signal(signal.SIGCONT)
        _stop([scheduler])


def test_local_workers_are_capped_at_the_cores_and_memory(monkeypatch):
    from wta_pruner.tooling.processes import local_cores
    notes = io.StringIO()
    engine = engines.Engine(workers=64, progress=notes)
    most, why = engines.local_worker_limit()
    assert engine.workers == most <= local_cores()
    assert notes.getvalue() == f'note: --workers 64 capped at {most}: {why}\n'
    assert engines.Engine(workers=most, progress=notes).workers == most
    assert notes.getvalue().count('\n') == 1  # said once, where it capped
    # Memory for one worker only.
    monkeypatch.setattr(engines, 'WORKER_MEMORY_MIB', engines.available_memory_mib() * 0.6)
    notes = io.StringIO()
    assert engines.Engine(workers=2, progress=notes).workers == 1
    assert notes.getvalue().startswith('note: --workers 2 capped at 1: memory for 1 (')


@SLOW
def test_many_more_workers_than_cores_run_without_tracebacks_or_leaks(tmp_path):
    run = subprocess.run([sys.executable, '-m', 'wta_pruner.cli.main', 'simulate-fleet',
                          '--out', str(tmp_path), '--logs', '2', '--duration', '7',
                          '--workers', '64'], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert 'note: --workers 64 capped at ' in run.stderr
    for bad in ('Traceback', 'leaked semaphore', 'CommClosedError', 'Error'):
        assert bad not in run.stderr, run.stderr
    assert 'wrote 2 simulated logs' in run.stdout


def test_a_fleet_duration_that_yields_no_forecasts_is_refused(tmp_path):
    from wta_pruner.tooling.simulation import shortest_scene_s, simulate, SimulationConfig
    shortest = shortest_scene_s()
    assert simulate(SimulationConfig(duration_s=shortest - 0.05)).forecasts == []
    assert len(simulate(SimulationConfig(duration_s=shortest)).forecasts) >= 1
    line, _ = _one_error_line(['simulate-fleet', '--out', str(tmp_path / 'fleet'), '--logs',
                               '6', '--duration', '4', '--workers', '0'], 'simulate-fleet')
    assert line.endswith('--duration 4 yields no forecasts: a forecast is made only with its '
                         'whole 5 s future in the scene; give --duration 5 or more'), line
    assert not (tmp_path / 'fleet').exists()
    with engines.using(engines.Engine(workers=0)):
        text = fleet.simulate_fleet(str(tmp_path / 'fleet'), 1, 0, shortest)
    assert '(seeds 0..0, 5 s each, 1 forecast messages)' in text, text
    assert (tmp_path / 'fleet' / 'manifest.txt').read_text() == 'sim_000000.mcap\n'


def test_a_full_shards_disk_stops_the_run_names_the_folder_and_leaves_no_shards(
        logs, tmp_path, monkeypatch):
    # The second shard's write runs out of space half way: the folder's failure, not the
    # log's. The run stops there (the third log is not read), and no shard is left.
    import errno
    real_savez, calls = np.savez, []

    def savez_on_a_full_disk(stream, **arrays):
        calls.append(stream.name)
        if len(calls) >= 2:
            stream.write(b'\0' * 1000)
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_savez(stream, **arrays)
    monkeypatch.setattr(fleet.np, 'savez', savez_on_a_full_disk)
    shards = tmp_path / 'shards'
    line, _ = _one_error_line(['fit-em', *logs['good'], '--out', str(tmp_path / 'head'),
                               '--shards', str(shards), '--workers', '0', '--epochs', '1'],
                              'fit-em')
    disk = fleet.describe_disk(str(shards)).split(',')[0]
    assert line.startswith(f'wta_pruner fit-em: error: the shards folder {shards} cannot be '
                           f'written: No space left on device (the disk: {disk}, '), line
    assert line.endswith('MiB free); stopped at once, 1 shard(s) of this run removed'), line
    assert len(calls) == 2 and os.listdir(shards) == []
    assert not (tmp_path / 'head').exists()
    # Without --shards, the temporary folder goes as before.
    calls.clear()
    line, _ = _one_error_line(['fit-em', *logs['good'], '--out', str(tmp_path / 'head'),
                               '--workers', '0'], 'fit-em')
    assert 'No space left on device' in line and line.endswith(
        'stopped at once, no shard of this run left'), line
    assert len(calls) == 2 and not os.path.exists(os.path.dirname(calls[0]))


def test_fit_em_refuses_a_memory_below_its_floor_in_one_line(logs, tmp_path):
    for value in ('1', '1e-300', '255'):
        line, seconds = _one_error_line(['fit-em', logs['good'][0], '--out',
                                         str(tmp_path / 'head'), '--memory', value], 'fit-em')
        assert line == (f'wta_pruner fit-em: error: --memory {float(value):g} MB is below the '
                        'floor of 256 MB: chunks that small make the fit several times '
                        'slower (give 256 or more)'), line
    line, _ = _one_error_line(['fit-em', logs['good'][0], '--out', str(tmp_path / 'head'),
                               '--memory', 'nan'], 'fit-em')
    assert line.endswith('--memory must be a number of MB, got nan')
    assert not (tmp_path / 'head').exists()

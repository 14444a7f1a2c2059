"""The node's runtime: no torch, no workbench, numba only to rescore, its kernels cached."""

import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile

import pytest
from rclpy.serialization import serialize_message
from test_robustness import STEPS

import wta_pruner
from wta_pruner.pruner import kernel_cache
from wta_pruner.tooling.simulated_log import forecast_message

# What the node must not load: training and offline tooling.
FORBIDDEN = ('torch', 'wta_pruner.workbench', 'wta_pruner.cli', 'wta_pruner.tooling.bench', 'mcap',
             'dask', 'distributed')  # the offline tools' engine (issue 22)

NODE_IMPORTS = """
import importlib, json, pkgutil, sys
import wta_pruner.pruner
names = ['wta_pruner.ros.node', 'wta_pruner.ros.lifecycle_node', 'wta_pruner.ros.pruning',
         'wta_pruner.ros.conversions', 'wta_pruner.ros.forecast_cdr', 'wta_pruner.ros.autoware']
names += ['wta_pruner.pruner.' + m.name for m in pkgutil.iter_modules(wta_pruner.pruner.__path__)]
for name in names:
    importlib.import_module(name)
import rclpy
from rclpy.parameter import Parameter
from wta_pruner.pruner.em_head import EmHead, HeadConfig, save_head
from wta_pruner.ros.lifecycle_node import WtaPrunerLifecycleNode
from wta_pruner.ros.node import WtaPrunerNode
folder, message = sys.argv[1], sys.argv[2]
save_head(EmHead.identity(HeadConfig(num_modes=64, num_steps=%d, step_s=0.1)), folder)
rclpy.init()
node = WtaPrunerNode(parameter_overrides=[Parameter('em_head_path', value=folder),
                                          Parameter('selection', value='nms')])
node.process_serialized(open(message, 'rb').read())
managed = WtaPrunerLifecycleNode(parameter_overrides=[Parameter('em_head_path', value=folder)])
managed.trigger_configure()
print(json.dumps({'rescored': node._stats.rescored, 'modules': sorted(sys.modules),
                  'managed_head': managed._head is not None}))
""" % STEPS


def test_the_node_and_its_rescoring_load_neither_torch_nor_the_workbench(
        tmp_path, ros_domain):
    message = tmp_path / 'message.cdr'
    message.write_bytes(serialize_message(forecast_message(3, STEPS, seed=0)))
    run = subprocess.run([sys.executable, '-c', NODE_IMPORTS, str(tmp_path / 'head'),
                          str(message)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result['rescored'] == 3 and result['managed_head']  # the head ran, and loaded
    loaded = [m for m in result['modules']
              if any(m == f or m.startswith(f + '.') for f in FORBIDDEN)]
    assert loaded == [], f'the node loaded {loaded}'


LAZY_NUMBA = """
import json, sys, time
import rclpy
from rclpy.parameter import Parameter
from wta_pruner.pruner.em_head import EmHead, HeadConfig, save_head
from wta_pruner.ros import markers
from wta_pruner.ros.node import WtaPrunerNode
folder, message = sys.argv[1], open(sys.argv[2], 'rb').read()
save_head(EmHead.identity(HeadConfig(num_modes=64, num_steps=%d, step_s=0.1)), folder)
rclpy.init()
node = WtaPrunerNode()  # the defaults: merge, markers, no head
node.process_serialized(message)
before = {'numba': 'numba' in sys.modules, 'published': node._stats.published}
(result,) = node.set_parameters([Parameter('em_head_path', value=folder)])
waiting = node._heads.waiting_path  # numba takes a good part of a second to load
waited = 0
deadline = time.monotonic() + 120
while node._stats.rescored == 0 and time.monotonic() < deadline:
    node.process_serialized(message)  # pruned with the weights as they are meanwhile
    waited += 1
print(json.dumps({'before': before, 'accepted': result.successful, 'waiting': waiting,
                  'waited': waited, 'rescored': node._stats.rescored,
                  'published': node._stats.published, 'numba': 'numba' in sys.modules,
                  'path': node._heads.path}))
""" % STEPS


def test_a_node_without_a_head_loads_no_numba_and_serves_a_later_head_without_stopping(
        tmp_path, ros_domain):
    message = tmp_path / 'message.cdr'
    message.write_bytes(serialize_message(forecast_message(3, STEPS, seed=0)))
    folder = str(tmp_path / 'head')
    run = subprocess.run([sys.executable, '-c', LAZY_NUMBA, folder, str(message)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    # Merging and the markers are numpy: without a head, no compiler in the process.
    assert result['before'] == {'numba': False, 'published': 1}
    # The change is accepted at once; the head waits for its kernels on another thread
    # while every message is still pruned and published, then serves.
    assert result['accepted'] and result['waiting'] == folder and result['path'] == folder
    assert result['rescored'] == 3 and result['numba']
    assert result['published'] == 1 + result['waited']
    assert 'loaded: rescoring' in run.stderr


KERNEL_STATS = """
import json
from wta_pruner.pruner import head_features, kernel_cache, merge_compiled
from wta_pruner.pruner.em_head import rescoring_kernels
from wta_pruner.pruner.selection import merge_passes
from wta_pruner.ros import predicted_objects_cdr
rescoring_kernels()  # what a node with a head loads before it serves it
merge_passes('compiled')  # what merge_kernels:=compiled loads at start
predicted_objects_cdr.compile_kernels()  # what a PredictedObjects node compiles too
hits = misses = 0
paths = set()
for module in (head_features, merge_compiled, predicted_objects_cdr):
    for value in vars(module).values():
        if hasattr(value, 'py_func') and hasattr(value, 'stats'):
            hits += sum(value.stats.cache_hits.values())
            misses += sum(value.stats.cache_misses.values())
            paths.add(value.stats.cache_path)
print(json.dumps({'hits': hits, 'misses': misses, 'paths': sorted(paths),
                  'chosen': kernel_cache.configure_kernel_cache()}))
"""


def read_only_namespace():
    """Return the command prefix that runs a command with the package read-only, or None."""
    unshare = shutil.which('unshare')
    if unshare is None or subprocess.run([unshare, '-rm', 'true'],
                                         capture_output=True).returncode != 0:
        return None
    package = os.path.dirname(os.path.realpath(wta_pruner.__file__))
    # A private mount namespace: the package is read-only for this command alone.
    return [unshare, '-rm', 'sh', '-c', f'mount --bind "{package}" "{package}" && '
            f'mount -o remount,bind,ro "{package}" && exec "$@"', 'read-only']


def run_python(prefix, script, env):
    run = subprocess.run(prefix + [sys.executable, '-c', script], capture_output=True,
                         text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout.strip().splitlines()[-1]), run.stderr


def test_a_restart_loads_every_kernel_from_the_cache_even_from_a_read_only_install(
        tmp_path, ros_domain):
    # With the package read-only (a private mount namespace) the cache goes to
    # $XDG_CACHE_HOME/wta_pruner/numba; where namespaces are not allowed, to a given
    # NUMBA_CACHE_DIR. Either way the second start compiles nothing.
    env = {k: v for k, v in os.environ.items() if k != kernel_cache.CACHE_ENVIRONMENT}
    prefix = read_only_namespace()
    if prefix is None:
        env[kernel_cache.CACHE_ENVIRONMENT] = cache = str(tmp_path / 'numba')
    else:
        env['XDG_CACHE_HOME'] = str(tmp_path / 'xdg')
        cache = str(tmp_path / 'xdg' / 'wta_pruner' / 'numba')
    first, _ = run_python(prefix or [], KERNEL_STATS, env)
    assert first['misses'] > 0 and first['hits'] == 0  # compiled, into a fresh cache
    assert all(path.startswith(cache) for path in first['paths'])
    assert first['chosen'] == (cache if prefix else None)
    assert glob.glob(os.path.join(cache, '**', '*.nbi'), recursive=True)
    second, _ = run_python(prefix or [], KERNEL_STATS, env)
    # Nothing compiled at the restart. (Helpers a kernel calls are compiled on their own
    # the first time, then come inside their caller from the cache: fewer hits.)
    assert second['misses'] == 0 and 0 < second['hits'] <= first['misses']


def test_with_nowhere_to_write_the_kernels_still_load(tmp_path):
    prefix = read_only_namespace()
    if prefix is None:
        pytest.skip('no private mount namespace here (unshare -rm)')
    package = os.path.dirname(os.path.realpath(wta_pruner.__file__))
    env = {k: v for k, v in os.environ.items() if k != kernel_cache.CACHE_ENVIRONMENT}
    env.update(HOME=package, XDG_CACHE_HOME=package)  # read-only too
    script = ('import json; from wta_pruner.pruner import head_features, kernel_cache; '
              'print(json.dumps({"chosen": kernel_cache.configure_kernel_cache(), '
              '"path": head_features._features.stats.cache_path}))')
    result, stderr = run_python(prefix, script, env)
    assert result['chosen'].startswith(os.path.join(tempfile.gettempdir(),
                                                    'wta_pruner-numba-'))
    assert result['path'].startswith(result['chosen'])
    assert 'compile at every start' in stderr
    shutil.rmtree(result['chosen'], ignore_errors=True)


def test_the_cache_folder_is_chosen_by_what_can_be_written(tmp_path):
    blocked = tmp_path / 'a file'
    blocked.write_text('')  # nothing can be made below a file, even by root
    package = str(tmp_path / 'package')
    assert kernel_cache.choose_cache_dir(package, {}) is None  # writable: numba's own
    assert os.path.isdir(os.path.join(package, '__pycache__'))
    assert kernel_cache.choose_cache_dir(str(blocked / 'pkg'), {
        'NUMBA_CACHE_DIR': '/given'}) is None  # given: numba's own
    xdg = {'XDG_CACHE_HOME': str(tmp_path / 'xdg')}
    assert kernel_cache.choose_cache_dir(str(blocked / 'pkg'), xdg) == str(
        tmp_path / 'xdg' / 'wta_pruner' / 'numba')
    with pytest.warns(RuntimeWarning, match='compile at every start'):
        chosen = kernel_cache.choose_cache_dir(str(blocked / 'pkg'),
                                               {'XDG_CACHE_HOME': str(blocked / 'xdg')})
    assert os.path.basename(chosen).startswith('wta_pruner-numba-') and os.path.isdir(chosen)
    os.rmdir(chosen)


def test_a_waiting_head_is_kept_replaced_dropped_and_retried_as_the_parameter_says(
        monkeypatch, captured, tmp_path):
    import shutil
    import threading
    import time
    from rclpy.parameter import Parameter
    from wta_pruner.pruner.em_head import EmHead, HeadConfig, save_head
    from wta_pruner.ros import node as node_module
    release, loaded, failures = threading.Event(), [], []

    def kernels():  # numba's import and the kernels' load, held until released
        if not loaded:
            release.wait(30)
            if failures:
                raise RuntimeError(failures.pop())
            loaded.append(True)
    monkeypatch.setattr(node_module, 'rescoring_kernels', kernels)
    monkeypatch.setattr(node_module, 'rescoring_kernels_loaded', lambda: bool(loaded))
    first, second = str(tmp_path / 'first'), str(tmp_path / 'second')
    for folder in (first, second):
        save_head(EmHead.identity(HeadConfig(num_modes=64, num_steps=STEPS, step_s=0.1)),
                  folder)
    node = captured().node
    heads = node._heads

    def set_parameter(name, value):
        (result,) = node.set_parameters([Parameter(name, value=value)])
        assert result.successful, result.reason

    def wait_for(condition):
        deadline = time.monotonic() + 30
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert condition()

    set_parameter('em_head_path', first)
    assert node._head is None and heads.waiting_path == first
    # Another parameter changes while it waits: the checked head stays, not read again.
    shutil.move(first, first + '.moved')
    set_parameter('num_modes', 5)
    assert heads.waiting_path == first and not node._stats.exceptions
    shutil.move(first + '.moved', first)
    set_parameter('em_head_path', '')
    assert heads.waiting_path == '' and node._head is None
    set_parameter('em_head_path', second)
    failures.append('no compiler')
    release.set()
    wait_for(lambda: heads.loader_error is not None)
    assert node._head is None and heads.waiting_path == second
    node._report()  # the failure counted and logged once; the head still waits
    assert dict(node._stats.exceptions) == {'RuntimeError': 1}
    release.clear()
    set_parameter('em_head_path', first)  # a new attempt
    assert heads.loader_error is None and heads.waiting_path == first
    release.set()
    wait_for(lambda: bool(loaded))
    assert node._head is not None and heads.path == first and heads.waiting_path == ''


def test_warm_kernels_compiles_the_groups_it_is_given_and_refuses_others(capsys):
    # tools/dev.sh test runs it before the suite; a vehicle may run it after an install.
    from wta_pruner.pruner import merge_compiled
    from wta_pruner.ros import warm_kernels
    assert warm_kernels.main(['merge', 'nope']) == 2
    assert 'unknown kernel group(s) nope' in capsys.readouterr().err
    assert warm_kernels.main(['merge']) == 0 and merge_compiled._warmed

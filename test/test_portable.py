"""The same results on every CPU: the dispatch switches work, figures agree, the lock holds."""

import json
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

from wta_pruner.tooling.cpu_dispatch import (ACROSS_CPU_RELATIVE_TOLERANCE, RESTRICTED,
                                             restricted_environment)

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent


def _run(code, level=None, *args) -> str:
    """Run ``python -c code`` (None: portable_figures.py) at ``level``; return stdout."""
    environment = dict(os.environ)
    for name in RESTRICTED['x86-64-v2']:  # this process's own restriction, if any, is off
        environment.pop(name, None)
    if level is not None:
        environment.update(restricted_environment(level))
    command = ['-c', code] if code is not None else [str(HERE / 'portable_figures.py')]
    run = subprocess.run([sys.executable, *command, *args], capture_output=True,
                         text=True, timeout=600, env=environment)
    assert run.returncode == 0, run.stderr[-3000:]
    return run.stdout


SHOW = 'import json; from wta_pruner.tooling.cpu_dispatch import dispatch; ' \
       'print(json.dumps(dispatch()))'


@pytest.mark.skipif(os.uname().machine != 'x86_64', reason='the levels are x86-64 levels')
def test_each_restricted_level_takes_that_levels_code_paths():
    from wta_pruner.tooling.cpu_dispatch import dispatch
    native = dispatch() if 'WTA_PRUNER_CPU' not in os.environ else json.loads(
        _run(SHOW).splitlines()[-1])
    from wta_pruner.tooling.cpu_dispatch import host_level
    for level, ceiling in (('x86-64-v3', 3), ('x86-64-v2', 2)):
        if ceiling > host_level():
            with pytest.raises(ValueError, match='cannot run'):
                restricted_environment(level)  # it would compile what this CPU cannot run
            continue
        paths = json.loads(_run(SHOW, level).splitlines()[-1])
        numpy_targets = set(paths['numpy'].values())
        assert not any('V4' in target or 'AVX512' in target for target in numpy_targets)
        assert paths['numba']['cpu'] == level and not paths['numba']['zmm']
        assert paths['torch'] in ({'AVX2', 'DEFAULT'} if ceiling == 3 else {'DEFAULT'})
        assert 0 < paths['glibc'] <= ceiling
        if ceiling == 2:  # below this machine's own level: each switch moved its library
            assert numpy_targets == {'baseline(X86_V2)'}
            assert not paths['numba']['ymm'] and not paths['numba']['fma']
    if native['glibc'] >= 3:  # an AVX2 machine: the numbers below prove the v2 switches
        assert native['numpy']['exp'] != 'baseline(X86_V2)' and native['numba']['fma']


@pytest.mark.slow  # numba compiled for another CPU in a process of its own
@pytest.mark.skipif(os.uname().machine != 'x86_64', reason='the levels are x86-64 levels')
def test_figures_agree_across_cpu_levels_within_the_stated_tolerance(tmp_path):
    # Features (numba's vectorised sums), merging's means and numpy's exp and log differ
    # in their last bits between levels (docs/testing.md); the figures agree within the
    # tolerance the docs state. This process against the farthest level from it: v2, or
    # the CPU's own paths when this process is restricted (.ci/run's second passes).
    from portable_figures import candidate_figures
    log = str(tmp_path / 'sim.mcap')
    mine = candidate_figures(log)
    restricted = os.environ.get('WTA_PRUNER_CPU')
    theirs = json.loads(_run(None, None if restricted else 'x86-64-v2', log).splitlines()[-1])
    for own, other in zip(mine, theirs):
        for metric in ('brier_min_fde', 'min_fde', 'nll', 'ece'):
            for method, value in own[metric].items():
                assert other[metric][method] == pytest.approx(
                    value, rel=ACROSS_CPU_RELATIVE_TOLERANCE, abs=1e-12), \
                    (restricted, own['name'], metric, method)


def _names(lines):
    return {re.split(r'[=<>\[ ;]', line, maxsplit=1)[0].lower().replace('_', '-')
            for line in lines if line.strip() and not line.startswith(('#', ' ', '-'))}


def test_the_lock_pins_every_requirement_and_its_dependencies_with_hashes():
    wanted = _names((ROOT / 'tools' / 'requirements.in').read_text().splitlines())
    lock = (ROOT / 'tools' / 'requirements.txt').read_text()
    entries = re.findall(r'^([A-Za-z0-9_.-]+)==(\S+) \\\n((?:    --hash=sha256:[0-9a-f]{64}'
                         r'(?: \\)?\n)+)', lock, flags=re.MULTILINE)
    pinned = {name.lower().replace('_', '-') for name, _, _ in entries}
    assert wanted <= pinned, wanted - pinned
    # Every requirement line of the lock is a pin with its hashes: nothing unpinned.
    requirement_lines = [line for line in lock.splitlines()
                         if line and not line.startswith((' ', '#'))]
    assert len(requirement_lines) == len(entries) > 2 * len(wanted)
    # The pins the ROS wheels need stay as tools/requirements.in pins them.
    for line in (ROOT / 'tools' / 'requirements.in').read_text().splitlines():
        if line.startswith('ros-jazzy-') and '==' in line:
            name, version = line.split('==')
            assert re.search(rf'^{re.escape(name.split("[")[0])}=={re.escape(version)} ', lock,
                             flags=re.MULTILINE), line
    assert np.__version__ in re.findall(r'^numpy==(\S+)', lock, flags=re.MULTILINE)

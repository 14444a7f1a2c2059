"""The node programs limit the BLAS and numba pools, unless the user set a limit."""

import subprocess
import sys

from wta_pruner.ros.entry import limit_thread_pools


def test_limits_are_set_where_nobody_set_them():
    environ = {}
    assert limit_thread_pools(environ) == {'OPENBLAS_NUM_THREADS': '1',
                                           'NUMBA_NUM_THREADS': '1'}
    assert environ == {'OPENBLAS_NUM_THREADS': '1', 'NUMBA_NUM_THREADS': '1'}


def test_a_users_setting_stays_in_any_variable_the_library_reads():
    for given in ({'OPENBLAS_NUM_THREADS': '4'}, {'OMP_NUM_THREADS': '3'},
                  {'GOTO_NUM_THREADS': '2'}):
        environ = dict(given, NUMBA_NUM_THREADS='2')
        assert limit_thread_pools(environ) == {}
        assert environ == dict(given, NUMBA_NUM_THREADS='2')


def test_the_entry_module_imports_no_numpy():
    # The limits work only before numpy loads: importing the entry points must not.
    code = ('import sys; import wta_pruner.ros.entry; '
            'print("numpy" in sys.modules)')
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert run.stdout.strip() == 'False', run.stderr


def test_a_running_process_can_limit_numpys_blas_unless_the_user_did():
    import os
    code = ('from wta_pruner.tooling.processes import limit_blas_threads as limit; '
            'print(limit(1), limit(1))')
    env = {k: v for k, v in os.environ.items()
           if k not in ('OPENBLAS_NUM_THREADS', 'GOTO_NUM_THREADS', 'OMP_NUM_THREADS')}
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         env=env, timeout=60)
    before, after = run.stdout.split()
    assert after == '1', run.stderr  # the second call finds the limit the first set
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         env=dict(env, OMP_NUM_THREADS='2'), timeout=60)
    assert run.stdout.split() == ['None', 'None'], run.stderr

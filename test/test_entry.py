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

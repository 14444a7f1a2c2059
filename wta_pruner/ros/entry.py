"""
The node programs' entry points: the process's thread pools first, then the node.

numpy's OpenBLAS starts its pool when numpy is imported, one thread per core, and a
worker left without work spins for a while before it sleeps. The EM head's first layer
was a BLAS product every message (50 ms at 20 Hz), so one worker never slept:
measured, 1.28 cores for a node that needs 0.27 (issue 30). That layer is a compiled
loop now (:func:`~wta_pruner.pruner.head_features.mlp_corrections`), and the limit
stays for any product numpy may still make: small ones, which one thread does faster.
These entry points put it in the environment before anything imports numpy
(:func:`limit_thread_pools`), and only then import the node. A limit the user set, in
any variable the library reads, stays as it is.

numba's pool is the same: it starts only for a ``parallel=True`` kernel, which the
package has none of; its limit is set all the same, so that none ever spins.
"""

import os
import sys

# (variable set, value, variables that already decide it: a user's setting stays).
# OpenBLAS reads OPENBLAS_NUM_THREADS, then GOTO_NUM_THREADS, then OMP_NUM_THREADS.
THREAD_LIMITS = (
    ('OPENBLAS_NUM_THREADS', '1',
     ('OPENBLAS_NUM_THREADS', 'GOTO_NUM_THREADS', 'OMP_NUM_THREADS')),
    ('NUMBA_NUM_THREADS', '1', ('NUMBA_NUM_THREADS',)),
)


def limit_thread_pools(environ=None) -> dict:
    """
    Set the thread limits of :data:`THREAD_LIMITS` that nobody set; return those set.

    Effective only before numpy (and numba) are imported, which is why the node
    programs start here; ``environ`` is ``os.environ`` unless given (tests).
    """
    environ = os.environ if environ is None else environ
    applied = {}
    for name, value, deciding in THREAD_LIMITS:
        if not any(environ.get(other) for other in deciding):
            environ[name] = applied[name] = value
    return applied


def pruner_node(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner wta_pruner_node``."""
    limit_thread_pools()
    from wta_pruner.ros.node import main
    return main(args)


def lifecycle_node(args=None) -> int:
    """Entry point of ``ros2 run wta_pruner wta_pruner_lifecycle_node``."""
    limit_thread_pools()
    from wta_pruner.ros.lifecycle_node import main
    return main(args)


if __name__ == '__main__':
    sys.exit(pruner_node())

"""
Where numba keeps the compiled kernels, so that a restart loads them instead of compiling.

Every kernel is ``numba.njit(cache=True)``: compiled once (seconds), then loaded from
the cache at each start (milliseconds). numba keeps the cache beside the source
(``__pycache__``) when it can write there and refuses to define a cached kernel when it
finds no folder it can write, which would stop the node at import. An installed package
is often read-only (a system prefix, a container image), so :func:`configure_kernel_cache`
decides before any kernel is defined:

- ``NUMBA_CACHE_DIR`` set: numba's, as given;
- the package's ``__pycache__`` writable: there, numba's default;
- else ``$XDG_CACHE_HOME/wta_pruner/numba`` (``~/.cache/wta_pruner/numba``), per user;
- else (no writable home either) a new temporary folder, with a warning: the kernels
  compile again at every start, but the node runs.

The cache is not built at build time: numba keys its entries by the CPU it compiled
for (name and features) and by the sources' hash, so kernels compiled on a build machine
are not the ones a vehicle computer would load (docs/em-head-format.md).
"""

import functools
import os
import sys
import tempfile
import warnings

CACHE_ENVIRONMENT = 'NUMBA_CACHE_DIR'
USER_CACHE_SUBDIR = os.path.join('wta_pruner', 'numba')
PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


def writable(folder: str) -> bool:
    """Return whether ``folder`` exists or can be made, and a file can be written in it."""
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError:
        return False
    return True


def user_cache_dir(environ=os.environ) -> str:
    """Return ``$XDG_CACHE_HOME/wta_pruner/numba``, or under ``~/.cache`` without it."""
    base = environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return os.path.join(base, USER_CACHE_SUBDIR)


def choose_cache_dir(package_dir: str = PACKAGE_DIR, environ=os.environ):
    """
    Return the folder numba should cache in, or None for numba's own choice.

    None when ``NUMBA_CACHE_DIR`` is set or the package's ``__pycache__`` is writable;
    else the user cache folder if writable, else a new temporary folder.
    """
    if environ.get(CACHE_ENVIRONMENT) or writable(os.path.join(package_dir, '__pycache__')):
        return None
    folder = user_cache_dir(environ)
    if writable(folder):
        return folder
    folder = tempfile.mkdtemp(prefix='wta_pruner-numba-')
    warnings.warn(f'wta_pruner: neither {package_dir} nor {user_cache_dir(environ)} can be '
                  f'written; numba kernels are cached in {folder} and compile at every '
                  f'start (set {CACHE_ENVIRONMENT} to keep them)', RuntimeWarning)
    return folder


@functools.lru_cache(maxsize=None)
def configure_kernel_cache():
    """
    Point numba's cache where it can be written (:func:`choose_cache_dir`); once a process.

    Call before any ``cache=True`` kernel is defined. Returns the folder chosen, or
    None for numba's own. Sets the environment (numba reads it again when it compiles)
    and, when numba is already imported, its config.
    """
    folder = choose_cache_dir()
    if folder is not None:
        os.environ[CACHE_ENVIRONMENT] = folder
        config = sys.modules.get('numba.core.config')
        if config is not None:
            config.CACHE_DIR = folder
    return folder


def frozen(array):
    """
    Return a read-only view of ``array``: no copy.

    numba compiles a read-only array (a decoded message's, a served head's) as a type of
    its own. The kernels therefore take every input array read-only, writable or not,
    so that one signature per dtype is compiled (and cached) instead of one per
    combination of flags: half the compiling on a fresh install.
    """
    view = array.view()
    view.setflags(write=False)
    return view

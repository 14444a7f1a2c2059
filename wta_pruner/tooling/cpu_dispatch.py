"""
Which code path each numeric library takes on this CPU, and how to make it take another's.

numpy, torch (its ATen kernels, MKL and oneDNN), numba and glibc's libm each pick their
kernels by the CPU's instruction set when they start. Results that depend on the
vector width or on fused multiply-add then depend on the machine. :data:`RESTRICTED`
holds, per x86-64 level, the environment that makes a more capable CPU take the code
paths of a less capable one, so a developer's machine can show what another CPU would:

- ``x86-64-v3``: AVX2 and FMA, no AVX-512 (an AMD Zen 2-4 or an Intel Haswell to
  Alder Lake, and the machine the suite is checked on);
- ``x86-64-v2``: SSE4.2, no AVX (numpy's baseline build).

Each switch was checked to change the path it names (:func:`dispatch`, and
``test/test_portable.py`` in a subprocess per level). OpenBLAS's ``OPENBLAS_CORETYPE``
is not among them: this workplace sets it on some processors to work around old
OpenBLAS defects, and no figure the suite claims bit for bit goes through numpy's BLAS
(docs/testing.md).

``python -m wta_pruner.tooling.cpu_dispatch exports LEVEL`` prints the shell exports
(``tools/dev.sh`` evaluates them for ``WTA_PRUNER_CPU=LEVEL``); ``... levels`` the levels
below this CPU's own (what ``.ci/run`` repeats the numeric tests at); ``... show`` what
this process's libraries take.
"""

import os
import sys

# numpy >= 2.4 names its dispatch targets by x86-64 level: X86_V3 is AVX2 + FMA3 (and
# the rest of v3), X86_V4 AVX-512. Single feature names (AVX2) are not targets any more
# and are ignored; disabling a level leaves its features listed as found.
_NUMPY_ABOVE_V3 = 'X86_V4 AVX512_ICL AVX512_SPR'
# glibc's ifuncs (libm's exp and log have FMA variants) by its cpu tunables.
_GLIBC_ABOVE_V3 = 'glibc.cpu.hwcaps=-AVX512F,-AVX512CD,-AVX512BW,-AVX512DQ,-AVX512VL'
_GLIBC_ABOVE_V2 = _GLIBC_ABOVE_V3 + ',-AVX2,-FMA,-AVX,-F16C,-BMI1,-BMI2,-LZCNT,-MOVBE'

RESTRICTED = {
    'x86-64-v3': {
        'NPY_DISABLE_CPU_FEATURES': _NUMPY_ABOVE_V3,
        'ATEN_CPU_CAPABILITY': 'avx2',
        'MKL_ENABLE_INSTRUCTIONS': 'AVX2',
        'ONEDNN_MAX_CPU_ISA': 'AVX2',
        # numba takes the host's features unless told, whatever the CPU name: a
        # feature string makes the name's own defaults apply.
        'NUMBA_CPU_NAME': 'x86-64-v3',
        'NUMBA_CPU_FEATURES': '+cx16',
        'GLIBC_TUNABLES': _GLIBC_ABOVE_V3,
    },
    'x86-64-v2': {
        'NPY_DISABLE_CPU_FEATURES': 'X86_V3 ' + _NUMPY_ABOVE_V3,
        'ATEN_CPU_CAPABILITY': 'default',
        'MKL_ENABLE_INSTRUCTIONS': 'SSE4_2',
        'ONEDNN_MAX_CPU_ISA': 'SSE41',
        'NUMBA_CPU_NAME': 'x86-64-v2',
        'NUMBA_CPU_FEATURES': '+cx16',
        'GLIBC_TUNABLES': _GLIBC_ABOVE_V2,
    },
}


# How far a figure computed on one CPU level may be from another level's (relative): the
# means of the kept sets' figures differed by at most 6e-9 between x86-64-v3 and -v2
# (docs/testing.md); on one level they are the same bit for bit.
ACROSS_CPU_RELATIVE_TOLERANCE = 1e-6


# What each x86-64 level needs of the CPU, as numpy names the features it detects.
_LEVEL_FEATURES = {
    2: ('SSE42', 'POPCNT', 'SSSE3'),
    3: ('AVX2', 'FMA3', 'BMI2', 'F16C'),
    4: ('AVX512F', 'AVX512CD', 'AVX512BW', 'AVX512DQ', 'AVX512VL'),
}


def host_level() -> int:
    """Return this CPU's x86-64 level (2, 3 or 4; 0 on another architecture)."""
    import platform
    if platform.machine() not in ('x86_64', 'AMD64'):
        return 0
    from numpy._core._multiarray_umath import __cpu_features__ as features
    level = 1
    for number in sorted(_LEVEL_FEATURES):
        if not all(features.get(name, False) for name in _LEVEL_FEATURES[number]):
            break
        level = number
    return level


def levels_below_host() -> list:
    """Return the levels of :data:`RESTRICTED` this CPU can show and does not run natively."""
    host = host_level()
    return [level for level in RESTRICTED if int(level[-1]) < host]


def restricted_environment(level: str) -> dict:
    """
    Return the environment variables that restrict every library to ``level``.

    ValueError for a level this CPU does not have: numba would compile instructions it
    cannot run.
    """
    if level not in RESTRICTED:
        raise ValueError(f'no such CPU level {level!r}; one of {", ".join(RESTRICTED)}')
    if int(level[-1]) > host_level():
        raise ValueError(f'this CPU cannot run {level} code (it is x86-64 level '
                         f'{host_level()}): restrict to a level at or below its own')
    return dict(RESTRICTED[level])


def _numba_probe() -> dict:
    """Compile a multiply-add loop and say what the host's numba target made of it."""
    import numba
    import numpy as np
    from numba.core import config

    @numba.njit(fastmath={'contract'}, cache=False)
    def multiply_add(a, b, c):  # pragma: no cover (compiled)
        out = np.empty_like(a)
        for i in range(a.shape[0]):
            out[i] = a[i] * b[i] + c[i]
        return out

    ones = np.ones(64)
    multiply_add(ones, ones, ones)
    asm = next(iter(multiply_add.inspect_asm().values()))
    return {'cpu': config.CPU_NAME or 'host', 'zmm': 'zmm' in asm, 'ymm': 'ymm' in asm,
            'fma': 'vfmadd' in asm}


def _glibc_isa_level() -> int:
    """Return the x86-64 level whose hwcaps glibc's loader takes here (0: unknown)."""
    import subprocess
    try:
        text = subprocess.run(['/lib64/ld-linux-x86-64.so.2', '--list-diagnostics'],
                              capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return 0
    for line in text.splitlines():
        if line.startswith('dl_hwcaps_subdirs_active='):
            active = int(line.split('=')[1], 16)  # bits of x86-64-v4, v3, v2
            return next((4 - bit for bit in range(3) if active >> bit & 1), 1)
    return 0


def dispatch() -> dict:
    """
    Return the code path each library takes in this process.

    Returns
    -------
    dict
        ``numpy``: {function: target} for float64 exp, log, add and sqrt;
        ``torch``: ATen's CPU capability; ``numba``: the target CPU and whether a
        compiled multiply-add uses 512- or 256-bit registers and FMA; ``glibc``: the
        x86-64 level of the loader's hwcaps.

    """
    import numpy as np
    from numpy.lib.introspect import opt_func_info
    info = opt_func_info(func_name='^(exp|log|add|sqrt)$', signature='float64.*')
    numpy_paths = {name: next(iter(signatures.values()))['current']
                   for name, signatures in info.items()}
    figures = {'numpy': numpy_paths, 'numpy_version': np.__version__}
    try:
        import torch
        figures['torch'] = torch.backends.cpu.get_cpu_capability()
    except ImportError:
        figures['torch'] = None
    figures['numba'] = _numba_probe()
    figures['glibc'] = _glibc_isa_level()
    return figures


def main(argv=None) -> int:
    """Print a level's exports (``exports LEVEL``), ``levels`` below this CPU's, or ``show``."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ['exports'] and len(argv) == 2:
        try:
            environment = restricted_environment(argv[1])
        except ValueError as error:
            print(error, file=sys.stderr)
            return 2
        for name, value in environment.items():
            print(f"export {name}='{value}'")
        return 0
    if argv == ['levels']:
        print(' '.join(levels_below_host()))
        return 0
    if argv == ['show']:
        import json
        print(json.dumps(dispatch(), indent=1, sort_keys=True))
        print('restricted to', os.environ.get('WTA_PRUNER_CPU', 'nothing'))
        return 0
    print('usage: python -m wta_pruner.tooling.cpu_dispatch exports LEVEL | levels | show',
          file=sys.stderr)
    return 2


if __name__ == '__main__':
    sys.exit(main())

"""
Compile the node's numba kernels into this machine's cache ahead of the first start.

``python -m wta_pruner.ros.warm_kernels [GROUP ...]``, GROUP one of :data:`GROUPS`
(default: all). A node compiles what it needs when it starts, and a fresh install's first
start pays for it (some 15 s here for every kernel); this pays it once beforehand, in the
cache the node will read (:mod:`wta_pruner.pruner.kernel_cache`), and with the CPU
settings of this process (numba keys each cached kernel by its CPU). Groups are
independent, so several processes can compile them side by side: ``tools/dev.sh test``
runs two before the suite, so that its processes load the kernels instead of each
compiling them again.
"""

import sys


def _head() -> None:
    from wta_pruner.pruner.em_head import rescoring_kernels
    rescoring_kernels()


def _merge() -> None:
    from wta_pruner.pruner.selection import COMPILED_KERNELS, merge_passes
    merge_passes(COMPILED_KERNELS)


def _codec() -> None:
    from wta_pruner.ros import predicted_objects_cdr
    predicted_objects_cdr.compile_kernels()


# The kernels a node may load: the EM head's, merging's compiled passes, the
# PredictedObjects codec's.
GROUPS = {'head': _head, 'merge': _merge, 'codec': _codec}


def main(argv=None) -> int:
    """Compile the named groups (all without arguments); 2 for an unknown name."""
    names = list(sys.argv[1:] if argv is None else argv) or list(GROUPS)
    unknown = [name for name in names if name not in GROUPS]
    if unknown:
        print(f'unknown kernel group(s) {", ".join(unknown)}; expected {", ".join(GROUPS)}',
              file=sys.stderr)
        return 2
    for name in names:
        GROUPS[name]()
    return 0


if __name__ == '__main__':
    sys.exit(main())

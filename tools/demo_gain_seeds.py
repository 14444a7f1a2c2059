"""
Print the demo test's minFDE gains over training seeds, under this process's CPU paths.

test_em_guard.py's demo thresholds come from this: run it on each CPU level,
``WTA_PRUNER_CPU=x86-64-v2 tools/dev.sh shell python tools/demo_gain_seeds.py 0 1 2 ...``
(docs/testing.md), one JSON line per seed. The heads are the test's own
(test/demo_heads.py).
"""

import json
import os
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'test'))

from demo_heads import demo_sets, fit_demo_head, METHODS, min_fde_gain  # noqa: E402


def main(seeds) -> None:
    """Fit the demo test's head once per seed and print its gains on the demo log."""
    demo, train, val = demo_sets(tempfile.mkdtemp())
    for seed in seeds:
        head, report = fit_demo_head(train, val, seed)
        rescored = demo.rescored(head)
        gains = {method: min_fde_gain(demo, rescored, method) for method in METHODS}
        print(json.dumps({'seed': seed, 'chosen': report.chosen, **gains}), flush=True)


if __name__ == '__main__':
    main([int(seed) for seed in sys.argv[1:]] or range(8))

"""
Print the demo test's minFDE gains over training seeds, under this process's CPU paths.

test_em_guard.py's demo thresholds come from this: run it on each CPU level,
``WTA_PRUNER_CPU=x86-64-v2 tools/dev.sh shell python tools/demo_gain_seeds.py 0 1 2 ...``
(docs/testing.md), one JSON line per seed.
"""

import json
import sys
import tempfile

from wta_pruner.pruner.em_head import HeadConfig
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench.em_fit import candidate_row, fit_head, head_data, split_by_track
from wta_pruner.workbench.log_truth import logs_with_truth

METHODS = ['greedy', 'nms']


def main(seeds) -> None:
    """Fit the demo test's head once per seed and print its gains on the demo log."""
    folder = tempfile.mkdtemp()
    for seed, duration in ((0, 20.0), (1, 60.0), (2, 60.0)):
        write_simulated_log(f'{folder}/{seed}.mcap',
                            SimulationConfig(seed=seed, duration_s=duration))
    demo, _ = head_data(logs_with_truth([f'{folder}/0.mcap']))
    held_out, _ = head_data(logs_with_truth([f'{folder}/1.mcap', f'{folder}/2.mcap']))
    train, val = split_by_track(held_out, 0.2, seed=0)
    for seed in seeds:
        head, report = fit_head(train, val, HeadConfig(num_modes=64, num_steps=25, step_s=0.2),
                                temperatures=(3.0,), targets=('clustered',), epochs=25,
                                patience=10, methods=METHODS, selection_modes=6,
                                nms_distance=2.5, progress=None, objective='min_fde',
                                seed=seed)
        rescored = demo.rescored(head)
        gains = {}
        for method in METHODS:
            fde = [candidate_row('', demo, weights, [method], 6, 2.5)['min_fde'][method]
                   for weights in (demo.probabilities, rescored)]
            gains[method] = 1.0 - fde[1] / fde[0]
        print(json.dumps({'seed': seed, 'chosen': report.chosen, **gains}), flush=True)


if __name__ == '__main__':
    main([int(seed) for seed in sys.argv[1:]] or range(8))

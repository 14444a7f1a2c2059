"""
The demo test's heads: fitted on two other seeds' scenes, scored on the demo's own log.

``test_em_guard.py`` asserts on them; ``tools/demo_gain_seeds.py`` measures them over
seeds and CPU levels for its thresholds, with this same code.
"""

from wta_pruner.pruner.em_head import HeadConfig
from wta_pruner.tooling.simulated_log import write_simulated_log
from wta_pruner.tooling.simulation import SimulationConfig
from wta_pruner.workbench.em_fit import candidate_row, fit_head, head_data, split_by_track
from wta_pruner.workbench.log_truth import logs_with_truth

METHODS = ['greedy', 'nms']
MODES, NMS_DISTANCE = 6, 2.5


def demo_sets(folder) -> tuple:
    """Write the logs into ``folder``; return (demo, train, val) as HeadData."""
    for seed, duration in ((0, 20.0), (1, 60.0), (2, 60.0)):
        write_simulated_log(f'{folder}/{seed}.mcap',
                            SimulationConfig(seed=seed, duration_s=duration))
    demo, _ = head_data(logs_with_truth([f'{folder}/0.mcap']))
    held_out, _ = head_data(logs_with_truth([f'{folder}/1.mcap', f'{folder}/2.mcap']))
    train, val = split_by_track(held_out, 0.2, seed=0)
    return demo, train, val


def fit_demo_head(train, val, seed: int) -> tuple:
    """Return (head, report) of the clustered head chosen for minFDE, trained with ``seed``."""
    return fit_head(train, val, HeadConfig(num_modes=64, num_steps=25, step_s=0.2),
                    temperatures=(3.0,), targets=('clustered',), epochs=25, patience=10,
                    methods=METHODS, selection_modes=MODES, nms_distance=NMS_DISTANCE,
                    progress=None, objective='min_fde', seed=seed)


def min_fde_gain(demo, rescored, method: str) -> float:
    """Return 1 - minFDE_M with ``rescored`` weights / with the demo's own, for ``method``."""
    fde = [candidate_row('', demo, weights, [method], MODES, NMS_DISTANCE)['min_fde'][method]
           for weights in (demo.probabilities, rescored)]
    return 1.0 - fde[1] / fde[0]

"""
Kept-set figures of a small simulated log, as fit-em's candidate rows score them.

``test_portable.py`` computes them in its own process and, through ``python
portable_figures.py LOG``, in a process restricted to another CPU level.
"""

import json
import sys


def candidate_figures(log_path: str) -> list:
    """
    Write a small simulated log and score its kept sets, as fit-em's candidate rows do.

    Two rows, {name, metric: {method: figure}}: the forecasts' own weights and a random
    head's, for greedy, NMS and merge at M = 5. What ``test_portable.py`` compares
    between CPU levels (:data:`ACROSS_CPU_RELATIVE_TOLERANCE`).
    """
    import numpy as np
    from wta_pruner.pruner.em_head import EmHead, HeadConfig, weight_shapes
    from wta_pruner.tooling.simulated_log import write_simulated_log
    from wta_pruner.tooling.simulation import SimulationConfig
    from wta_pruner.workbench.em_fit import candidate_row, head_data
    from wta_pruner.workbench.log_truth import logs_with_truth
    simulation = SimulationConfig(seed=4, duration_s=8.0)
    write_simulated_log(log_path, simulation)
    data, _ = head_data(logs_with_truth([log_path]))
    config = HeadConfig(num_modes=64, num_steps=simulation.num_steps,
                        step_s=simulation.forecast_step_s)
    rng = np.random.default_rng(1)
    head = EmHead(config, {name: rng.normal(scale=0.3, size=shape).astype(np.float32)
                           for name, shape in weight_shapes(config).items()})
    return [candidate_row(name, data, weights, ['greedy', 'nms', 'merge'], 5, 2.5, 1.0)
            for name, weights in (('own', None), ('head', head))]


if __name__ == '__main__':
    print(json.dumps(candidate_figures(sys.argv[1])))

"""
The columns of the EM head's features, by group, and its first layer's serving matrix.

What :mod:`.head_features` computes and a head's config selects (:data:`GROUPS`, in
layout order; that module's docstring says what each column is). numpy only: a node
reads a head's config, and checks its weights, before it loads the compiled kernels.
"""

import numpy as np

TRAJECTORY_SAMPLES = 6
NUM_AGENT_TYPES = 4

TRAJECTORY = 'trajectory'
WEIGHT = 'weight'
DENSITY = 'density'
SET = 'set'
UNCERTAINTY = 'uncertainty'
MOTION = 'motion'
AGENT_TYPE = 'agent_type'
GROUPS = (TRAJECTORY, WEIGHT, DENSITY, SET, UNCERTAINTY, MOTION, AGENT_TYPE)

UNCERTAINTY_WIDTH = 3
MOTION_WIDTH = 7


def group_widths(num_radii: int) -> dict:
    """Return the number of columns of every group {name: width} for this many radii."""
    return {TRAJECTORY: 2 * TRAJECTORY_SAMPLES, WEIGHT: 2, DENSITY: num_radii,
            SET: num_radii + 1, UNCERTAINTY: UNCERTAINTY_WIDTH, MOTION: MOTION_WIDTH,
            AGENT_TYPE: NUM_AGENT_TYPES}


def group_columns(groups, num_radii: int) -> np.ndarray:
    """Return the columns of the full layout that ``groups`` select, in layout order."""
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValueError(f'unknown feature groups {sorted(unknown)}; known: {GROUPS}')
    columns, start = [], 0
    for name, width in group_widths(num_radii).items():
        if name in groups:
            columns.extend(range(start, start + width))
        start += width
    return np.asarray(columns, dtype=np.int64)


def first_layer_matrix(first_weight: np.ndarray, first_bias: np.ndarray) -> np.ndarray:
    """
    Return [W1^T; b1] (F + 1, H) float32, C-ordered, for :func:`.head_features.mlp_corrections`.

    ``first_weight`` (H, F) and ``first_bias`` (H,) as torch's ``nn.Linear`` keeps them.
    """
    return np.ascontiguousarray(np.vstack([np.asarray(first_weight, dtype=np.float32).T,
                                           np.asarray(first_bias, dtype=np.float32)[None]]))

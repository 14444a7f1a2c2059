"""What the bench runs on: methods, sizes and settings shared by its parts."""

from wta_pruner.pruner.methods import AGGREGATE, GREEDY, MERGE, NMS
from wta_pruner.pruner.selection import (  # noqa: F401 (NUMPY: for the bench's commands)
    COMPILED_KERNELS as COMPILED, NUMPY_KERNELS as NUMPY)
from wta_pruner.tooling.synthetic import STEP_S  # noqa: F401

# Kernel rows: a method, or 'method/compiled' for its compiled passes (merge_kernels).
KERNELS = (GREEDY, NMS, MERGE, f'{MERGE}/{COMPILED}', AGGREGATE, f'{AGGREGATE}/{COMPILED}',
           'em')
NUM_INPUT = 64
NUM_KEPT = 6
NMS_DISTANCE_M = 2.5
MERGE_ITERATIONS = 10

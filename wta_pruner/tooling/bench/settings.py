"""What the bench runs on: methods, sizes and settings shared by its parts."""

from wta_pruner.pruner.methods import GREEDY, MERGE, NMS
from wta_pruner.tooling.synthetic import STEP_S  # noqa: F401

KERNELS = (GREEDY, NMS, MERGE, 'em')
NUM_INPUT = 64
NUM_KEPT = 6
NMS_DISTANCE_M = 2.5
MERGE_ITERATIONS = 10

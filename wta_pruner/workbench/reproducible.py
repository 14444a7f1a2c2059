"""
Training that gives the same weights for a seed, whatever else the machine is doing.

Torch on the CPU computes with MKL and OpenMP. Left to the environment, three things
change the result of the same training: the number of intra-op threads (how sums are
split), MKL's dynamic threading (fewer threads when the machine is busy), and MKL's
choice of code path by CPU and memory alignment (its conditional numerical
reproducibility). The code fixes all three: training runs on :data:`TRAINING_THREADS`
threads with torch's deterministic algorithms, and :func:`pin_math_libraries` sets
MKL to strict run-to-run reproducibility and no dynamic threads before torch first
computes (the command line calls it first). Data order comes from the seed alone.

Reproducible means: the same weights on the same kind of machine (CPU and instruction
set) and the same software; another CPU may differ in the last bits.
"""

from contextlib import contextmanager
import os

TRAINING_THREADS = 1
# Read by MKL and OpenMP when they first start: set before torch computes anything.
MATH_LIBRARY_SETTINGS = {
    'MKL_CBWR': 'AUTO,STRICT',  # the same code path run to run, whatever the alignment
    'MKL_DYNAMIC': 'FALSE',  # exactly the threads asked for, busy machine or not
    'OMP_DYNAMIC': 'FALSE',
}


def pin_math_libraries() -> None:
    """Set the math libraries' reproducibility settings for this process, overriding any."""
    os.environ.update(MATH_LIBRARY_SETTINGS)


@contextmanager
def deterministic_training(seed: int):
    """
    Run the body on fixed threads with deterministic algorithms, torch seeded.

    Restores the thread count and the deterministic-algorithm setting afterwards.
    """
    import torch
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(TRAINING_THREADS)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)

"""
Forecast metrics against ground truth, batched over agents (definitions as in Argoverse 2).

Shapes: ``modes`` (N, M, T, 2), ``probabilities`` (N, M) normalised over the M kept
modes, ``ground_truth`` (N, T, 2), ``valid`` (N, T) bool. A step that is not valid is
ignored; an agent with no valid step gets NaN and is left out of the means.
"""

from dataclasses import dataclass

import numpy as np

MISS_THRESHOLD_M = 2.0


@dataclass(frozen=True)
class AgentMetrics:
    """Per-agent metrics (N,) of one selection against the ground truth."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    brier_min_fde: np.ndarray
    miss: np.ndarray

    def means(self) -> dict:
        """Mean of each metric over the agents that have a valid step."""
        keep = np.isfinite(self.min_fde)
        if not keep.any():
            return {name: float('nan') for name in ('min_ade', 'min_fde', 'brier_min_fde',
                                                    'miss_rate')}
        return {
            'min_ade': float(self.min_ade[keep].mean()),
            'min_fde': float(self.min_fde[keep].mean()),
            'brier_min_fde': float(self.brier_min_fde[keep].mean()),
            'miss_rate': float(self.miss[keep].mean()),
        }


def displacement_errors(modes: np.ndarray, ground_truth: np.ndarray,
                        valid: np.ndarray) -> tuple:
    """
    Average and final displacement (N, M) of every mode over the valid steps.

    The final displacement is taken at each agent's last valid step.
    """
    distances = np.linalg.norm(modes - ground_truth[:, None, :, :], axis=-1)
    mask = valid[:, None, :].astype(np.float64)
    counts = mask.sum(axis=-1)
    with np.errstate(invalid='ignore', divide='ignore'):
        ade = (distances * mask).sum(axis=-1) / counts
    has_valid = valid.any(axis=1)
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    fde = np.take_along_axis(distances, last[:, None, None], axis=2)[:, :, 0]
    ade = np.where(has_valid[:, None], ade, np.nan)
    fde = np.where(has_valid[:, None], fde, np.nan)
    return ade, fde


def evaluate(modes: np.ndarray, probabilities: np.ndarray, ground_truth: np.ndarray,
             valid: np.ndarray, miss_threshold: float = MISS_THRESHOLD_M) -> AgentMetrics:
    """minADE_M, minFDE_M, brier-minFDE_M and miss (minFDE_M > threshold) per agent."""
    ade, fde = displacement_errors(modes, ground_truth, valid)
    has_valid = valid.any(axis=1)
    best = np.argmin(np.where(np.isfinite(fde), fde, np.inf), axis=1)
    min_fde = np.take_along_axis(fde, best[:, None], axis=1)[:, 0]
    best_probability = np.take_along_axis(probabilities, best[:, None], axis=1)[:, 0]
    min_ade = np.where(has_valid, np.nanmin(np.where(has_valid[:, None], ade, 0.0), axis=1),
                       np.nan)
    return AgentMetrics(
        min_ade=min_ade,
        min_fde=min_fde,
        brier_min_fde=min_fde + (1.0 - best_probability) ** 2,
        miss=np.where(has_valid, min_fde > miss_threshold, False),
    )

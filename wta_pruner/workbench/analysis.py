"""
The WTA failure in numbers: redundancy of the K modes and where their weight sits.

For a batch of K-mode forecasts (N, K, T, 2) with weights (N, K) and ground truth
(N, T, 2, with validity): how many modes end within ``redundant_radius_m`` of a mode
with a higher weight, and how much weight the modes ending within ``truth_radius_m``
of the true final point carry. Final points are taken at each agent's last valid step.
"""

import numpy as np

from wta_pruner.pruner.weights import normalize_probabilities


def last_valid_points(modes: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray) -> tuple:
    """Return the modes' (N, K, 2) and the truth's (N, 2) points at the last valid step."""
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    rows = np.arange(len(last))
    return modes[rows, :, last], ground_truth[rows, last]


def redundant_modes(final_points: np.ndarray, probabilities: np.ndarray,
                    radius_m: float) -> np.ndarray:
    """Count per agent (N,) the modes ending within ``radius_m`` of a higher-weighted one."""
    dx = final_points[:, :, None, 0] - final_points[:, None, :, 0]
    dy = final_points[:, :, None, 1] - final_points[:, None, :, 1]
    near = dx * dx + dy * dy < radius_m * radius_m
    # Mode k is redundant if some mode j outranks it (higher weight, or equal and lower
    # index) and ends near it.
    p = probabilities
    index = np.arange(p.shape[1])
    outranks = (p[:, None, :] > p[:, :, None]) | (
        (p[:, None, :] == p[:, :, None]) & (index[None, None, :] < index[None, :, None]))
    return (near & outranks).any(axis=2).sum(axis=1)


def mass_near_truth(final_points: np.ndarray, truth: np.ndarray, probabilities: np.ndarray,
                    radius_m: float) -> np.ndarray:
    """Return per agent (N,) the weight of the modes ending within ``radius_m`` of the truth."""
    distance = np.linalg.norm(final_points - truth[:, None, :], axis=-1)
    return (normalize_probabilities(probabilities) * (distance < radius_m)).sum(axis=1)


def wta_diagnostics(modes: np.ndarray, probabilities: np.ndarray, ground_truth: np.ndarray,
                    valid: np.ndarray, redundant_radius_m: float = 1.0,
                    truth_radius_m: float = 2.0) -> dict:
    """Per-agent redundancy and mass near the truth, for agents with a valid step."""
    keep = valid.any(axis=1)
    finals, truth = last_valid_points(modes[keep], ground_truth[keep], valid[keep])
    return {
        'redundant_modes': redundant_modes(finals, probabilities[keep], redundant_radius_m),
        'mass_near_truth': mass_near_truth(finals, truth, probabilities[keep], truth_radius_m),
    }

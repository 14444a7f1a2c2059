"""
Mixture weights as the pruner reads them: any non-negative scale, all-zero rows uniform.

Shared by the selection methods, the EM head, the E-step and the metrics. Numpy only.
"""

import numpy as np


def normalize_probabilities(probabilities: np.ndarray) -> np.ndarray:
    """Scale each row to sum to 1; a row of zeros becomes uniform."""
    p = np.asarray(probabilities, dtype=np.float64)
    total = p.sum(axis=-1, keepdims=True)
    if total.size and total.min() > 0.0:  # the usual case, without the masked passes
        return p / total
    uniform = np.full_like(p, 1.0 / max(p.shape[-1], 1))
    with np.errstate(invalid='ignore', divide='ignore'):
        return np.where(total > 0.0, p / np.where(total > 0.0, total, 1.0), uniform)


def log_weights(probabilities: np.ndarray) -> np.ndarray:
    """Log of weights normalised per row; all-zero rows count as uniform."""
    p = np.asarray(probabilities, dtype=np.float64)
    total = p.sum(axis=-1, keepdims=True)
    p = np.where(total > 0, p / np.where(total > 0, total, 1.0), 1.0 / p.shape[-1])
    with np.errstate(divide='ignore'):
        return np.log(p)


def logsumexp(values: np.ndarray, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """Return log(sum(exp(values))) along ``axis`` without overflow or underflow."""
    peak = np.max(values, axis=axis, keepdims=True)
    peak = np.where(np.isfinite(peak), peak, 0.0)
    total = np.log(np.sum(np.exp(values - peak), axis=axis, keepdims=True)) + peak
    return total if keepdims else np.squeeze(total, axis=axis)


def temperature_scaled(probabilities: np.ndarray, temperature: float) -> np.ndarray:
    """
    Return p_m^(1/temperature) renormalised per row (float64): temperature scaling.

    Monotone in p, so the order of the modes is kept, and a zero weight stays zero;
    a temperature above 1 softens the weights, below 1 sharpens them. Rows of
    ``probabilities`` (any non-negative scale) are normalised first; all-zero rows
    count as uniform.
    """
    logs = log_weights(probabilities) / float(temperature)
    logs -= np.max(logs, axis=-1, keepdims=True)
    scaled = np.exp(logs)
    return scaled / scaled.sum(axis=-1, keepdims=True)

"""
The E-step of one-step EM: how much each mode explains the ground truth.

w_k = p_k N(y* | y_k, S_k) / sum_z p_z N(y* | y_z, S_z), with N the product over the
valid steps of bivariate Gaussians from the forecast's own (sigma_x, sigma_y, rho), or
a fixed isotropic sigma where a forecast has none (as with EMP). Computed in log space
with logsumexp: with tens of steps the likelihoods underflow.

``temperature`` divides the log-likelihood before normalising. A 64-mode WTA forecaster
has small sigmas, and the product over 12 steps makes w almost one-hot (the WTA label
again); a temperature above 1 shares mass among neighbouring modes, which is the point
of the EM step. Numpy only.
"""

from typing import Optional

import numpy as np

from wta_pruner.pruner.weights import log_weights, logsumexp, normalize_probabilities

LOG_TWO_PI = float(np.log(2.0 * np.pi))
DEFAULT_TEMPERATURES = (1.0, 3.0, 10.0, 30.0)  # the grid the head is fitted over
TARGETS = ('posterior', 'clustered')  # what the head trains towards: :func:`posterior`, ...
# The guard's tolerance (:mod:`.em_fit`), relative to no head's figure: 0.5 %. Below the
# spread over training seeds of the no-head rows on the test scenes (ETH/UCY NMS minFDE_5
# 0.512-0.520 m, 1.6 %; brier-minFDE_5 1.019-1.028, 0.9 %), so what it lets through
# cannot move a test figure by as much as a retraining does; above float32's rounding of
# the rescored weights and the ties it breaks, so a head that changes nothing is not
# refused. Here, not in em_fit: the command line's parser reads it without torch.
DEFAULT_TOLERANCE = 0.005
# fit-em chooses the head on out-of-fold figures over this many folds of tracks (1: on
# its validation split alone): the guard's bounds then cover every track, not a fifth.
DEFAULT_FOLDS = 5
# The guards ``guard-power`` compares: (how the bound is computed, :func:`.em_fit.worse_bounds`;
# whether brier-minFDE must be shown better than no head's; the fewest tracks that bound
# anything), by name.
GUARD_VARIANTS = {'bootstrap': ('bootstrap', False, 2), 'tracks': ('tracks', False, 2),
                  'tracks, gain': ('tracks', True, 2),
                  'tracks, gain, 20 tracks': ('tracks', True, 20),  # fit-em's default
                  # Measured beside it, not fit-em's: each forecast's top-M NLL capped at
                  # the no-head set's 99th percentile of that validation set (the tail of
                  # thousands of nats is what refuses most helpful heads at 800).
                  'tracks, gain, 20 tracks, NLL capped': ('tracks', True, 20, 0.99)}
CLUSTER_CHUNK = 1024  # agents per block of :func:`clustered`


def trajectory_log_likelihood(positions: np.ndarray, covariances: Optional[np.ndarray],
                              truth: np.ndarray, valid: np.ndarray,
                              sigma_m: float = 1.0) -> np.ndarray:
    """
    Return log N(y* | y_k, S_k) (N, K): the sum over valid steps of 2D Gaussian terms.

    ``covariances`` (N, K, T, 3) as [sigma_x, sigma_y, rho], or None for an isotropic
    ``sigma_m``. Invalid steps contribute nothing.
    """
    delta = truth[:, None, :, :] - positions  # (N, K, T, 2)
    if covariances is None:
        sigma_x = sigma_y = np.full(delta.shape[:-1], float(sigma_m))
        rho = np.zeros(delta.shape[:-1])
    else:
        sigma_x = covariances[..., 0].astype(np.float64)
        sigma_y = covariances[..., 1].astype(np.float64)
        rho = covariances[..., 2].astype(np.float64)
    dx = delta[..., 0] / sigma_x
    dy = delta[..., 1] / sigma_y
    one_minus = 1.0 - rho * rho
    quadratic = (dx * dx + dy * dy - 2.0 * rho * dx * dy) / one_minus
    per_step = -(0.5 * quadratic + np.log(sigma_x) + np.log(sigma_y)
                 + 0.5 * np.log(one_minus) + LOG_TWO_PI)
    return (per_step * valid[:, None, :]).sum(axis=-1)


def responsibilities(positions: np.ndarray, probabilities: np.ndarray,
                     covariances: Optional[np.ndarray], truth: np.ndarray, valid: np.ndarray,
                     sigma_m: float = 1.0, temperature: float = 1.0) -> np.ndarray:
    """Return the E-step weights w (N, K), rows summing to 1; ``temperature`` > 0."""
    return posterior(log_weights(probabilities), trajectory_log_likelihood(
        positions, covariances, truth, valid, sigma_m), temperature)


def posterior(log_probabilities: np.ndarray, log_likelihood: np.ndarray,
              temperature: float = 1.0) -> np.ndarray:
    """
    Return the E-step weights (N, K) from log-weights and trajectory log-likelihoods.

    w_k ~ p_k N_k^(1 / temperature), normalised in log space; ``temperature`` > 0.
    """
    if temperature <= 0:
        raise ValueError(f'temperature must be > 0, got {temperature}')
    log_joint = np.asarray(log_probabilities) + np.asarray(log_likelihood) / temperature
    return np.exp(log_joint - logsumexp(log_joint, axis=1, keepdims=True))


def entropy(weights: np.ndarray) -> np.ndarray:
    """Measure the Shannon entropy, in nats, of each row of weights."""
    with np.errstate(divide='ignore', invalid='ignore'):
        terms = np.where(weights > 0, weights * np.log(weights), 0.0)
    return -terms.sum(axis=-1)


def clustered(weights: np.ndarray, positions: np.ndarray, probabilities: np.ndarray,
              distance_m: float) -> np.ndarray:
    """
    Move every mode's E-step weight to the mode a selection would keep for it: (N, K).

    A mode's representative is reached by climbing from it to the heaviest mode (by the
    forecast's own weight, ties to the lower index) whose final point lies within
    ``distance_m`` of the current one, until no heavier mode is that close: the
    modes NMS and greedy keep first. The target then says "keep this one of the
    duplicates", which the head can learn from the message alone (the weight near a
    mode among heavier ones, the distance to the nearest heavier mode), where the plain
    E-step gives duplicates near the truth the same weight. Rows still sum to 1.
    """
    num_agents, num_modes = weights.shape
    order = normalize_probabilities(probabilities)
    representative = np.empty((num_agents, num_modes), dtype=np.int64)
    for start in range(0, num_agents, CLUSTER_CHUNK):  # bounds the (n, K, K) temporaries
        rows = slice(start, start + CLUSTER_CHUNK)
        finals = positions[rows, :, -1, :]
        squared = ((finals[:, :, None, :] - finals[:, None, :, :]) ** 2).sum(axis=-1)
        # argmax over the near modes of the weight: the first of equal ones, the lower
        # index; a mode is near itself, so this is one climb.
        near = np.where(squared <= distance_m * distance_m, order[rows, None, :], -1.0)
        representative[rows] = np.argmax(near, axis=2)
    for _ in range(num_modes):  # pointer jumping: each round doubles the climb
        jumped = np.take_along_axis(representative, representative, axis=1)
        if np.array_equal(jumped, representative):
            break
        representative = jumped
    flat = representative + num_modes * np.arange(num_agents)[:, None]
    return np.bincount(flat.ravel(), weights=np.asarray(weights, dtype=np.float64).ravel(),
                       minlength=num_agents * num_modes).reshape(num_agents, num_modes)

"""
Mode selection for multi-modal forecasts: greedy, NMS and probability-weighted merging.

Every function works on a batch of agents that share K (modes) and T (steps):

- ``positions``: (N, K, T, 2) float, metres.
- ``probabilities``: (N, K) float, non-negative mixture weights (any scale).
- ``covariances``: None, or (N, K, T, 3) float as [sigma_x, sigma_y, rho] per step.

Loops run over the M output modes or over merge iterations, never over agents or the
K input modes. No ROS import: the node is a thin adapter around :func:`select`.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np

GREEDY = 'greedy'
NMS = 'nms'
MERGE = 'merge'
METHODS = (GREEDY, NMS, MERGE)


@dataclass(frozen=True)
class Selection:
    """
    The M kept modes of every agent, sorted by probability (highest first).

    ``source_indices`` (N, M) names the input mode each kept mode is, for greedy and
    NMS; for merge it is the input mode that seeded the cluster. ``assignment`` (N, K)
    is, for merge, the output mode (column of the result) every input mode was merged
    into, and None otherwise. ``iterations`` counts the merge iterations (0 otherwise).
    """

    method: str
    positions: np.ndarray
    probabilities: np.ndarray
    covariances: Optional[np.ndarray]
    source_indices: np.ndarray
    assignment: Optional[np.ndarray]
    iterations: int

    @property
    def num_modes(self) -> int:
        """M, the number of kept modes per agent."""
        return self.probabilities.shape[1]


def normalize_probabilities(probabilities: np.ndarray) -> np.ndarray:
    """Scale each row to sum to 1; a row of zeros becomes uniform."""
    p = np.asarray(probabilities, dtype=np.float64)
    total = p.sum(axis=-1, keepdims=True)
    uniform = np.full_like(p, 1.0 / max(p.shape[-1], 1))
    with np.errstate(invalid='ignore', divide='ignore'):
        return np.where(total > 0.0, p / np.where(total > 0.0, total, 1.0), uniform)


def order_by_probability(probabilities: np.ndarray) -> np.ndarray:
    """Mode indices by decreasing probability; ties keep the lower index first."""
    return np.argsort(-np.asarray(probabilities), axis=-1, kind='stable')


def greedy_indices(probabilities: np.ndarray, num_modes: int) -> np.ndarray:
    """Return the indices (N, M) of the M most probable modes of each agent."""
    return order_by_probability(probabilities)[:, :num_modes]


def nms_indices(positions: np.ndarray, probabilities: np.ndarray, num_modes: int,
                distance_threshold: float) -> np.ndarray:
    """
    Pick (N, M) indices by non-maximum suppression on final waypoints (MTR semantics).

    Modes are visited in decreasing probability. Each pick suppresses every mode whose
    final point lies strictly closer than ``distance_threshold`` to the pick's final
    point. When no unsuppressed mode is left, the remaining picks are the suppressed
    modes in probability order, so M distinct modes come out whenever K >= M.
    """
    num_agents, num_input = probabilities.shape
    order = order_by_probability(probabilities)
    goals = _gather(positions[:, :, -1, :], order)
    # Squared distances against the squared threshold: the same strict test, no sqrt.
    dx = goals[:, :, None, 0] - goals[:, None, :, 0]
    dy = goals[:, :, None, 1] - goals[:, None, :, 1]
    close = dx * dx + dy * dy < distance_threshold * distance_threshold
    rows = np.arange(num_agents)
    picked = np.zeros((num_agents, num_input), dtype=bool)
    suppressed = np.zeros((num_agents, num_input), dtype=bool)
    picks = np.empty((num_agents, num_modes), dtype=np.int64)
    for slot in range(num_modes):
        free = ~picked & ~suppressed
        candidates = np.where(free.any(axis=1, keepdims=True), free, ~picked)
        # argmax of a boolean row is its first True: the most probable candidate.
        choice = candidates.argmax(axis=1)
        picks[:, slot] = choice
        picked[rows, choice] = True
        suppressed |= close[rows, choice]
    return np.take_along_axis(order, picks, axis=1)


def _assign_to_centres(final_points: np.ndarray, centre_finals: np.ndarray) -> tuple:
    """Nearest centre (N, K) by final-waypoint distance, and squared distances (N, K, M)."""
    dx = final_points[:, :, None, 0] - centre_finals[:, None, :, 0]
    dy = final_points[:, :, None, 1] - centre_finals[:, None, :, 1]
    squared = dx * dx + dy * dy
    return squared.argmin(axis=2), squared


def _refill_empty_clusters(assignment: np.ndarray, distances: np.ndarray,
                           num_clusters: int) -> np.ndarray:
    """
    Give every empty cluster the mode farthest from its own centre.

    Only modes of clusters with more than one member move, so refilling one cluster
    never empties another. The mode moved is the farthest by final-waypoint distance,
    ties to the lowest index (the scikit-learn relocation rule).
    """
    assignment = assignment.copy()
    num_agents = assignment.shape[0]
    rows = np.arange(num_agents)
    counts = (assignment[:, :, None] == np.arange(num_clusters)).sum(axis=1)
    own_distance = np.take_along_axis(distances, assignment[:, :, None], axis=2)[:, :, 0]
    for cluster in range(num_clusters):
        empty = counts[:, cluster] == 0
        if not empty.any():
            continue
        movable = np.take_along_axis(counts, assignment, axis=1) > 1
        score = np.where(movable, own_distance, -np.inf)
        mover = score.argmax(axis=1)
        agents = rows[empty]
        movers = mover[empty]
        counts[agents, assignment[agents, movers]] -= 1
        counts[agents, cluster] = 1
        assignment[agents, movers] = cluster
        own_distance[agents, movers] = 0.0
    return assignment


def _cluster_weights(weights: np.ndarray, assignment: np.ndarray,
                     num_clusters: int) -> tuple:
    """
    Per-cluster normalised member weights (N, K, M) and cluster masses (N, M).

    A non-empty cluster whose members all have zero weight averages them uniformly.
    """
    membership = (assignment[:, :, None] == np.arange(num_clusters)).astype(np.float64)
    member_weights = membership * weights[:, :, None]
    mass = member_weights.sum(axis=1)
    massless = (mass <= 0.0)[:, None, :]
    member_weights = np.where(massless, membership, member_weights)
    totals = member_weights.sum(axis=1, keepdims=True)
    return member_weights / np.where(totals > 0.0, totals, 1.0), mass


def covariance_matrices(covariances: np.ndarray) -> tuple:
    """Split [sigma_x, sigma_y, rho] into the entries (xx, yy, xy) of each 2x2 matrix."""
    sigma_x = covariances[..., 0].astype(np.float64)
    sigma_y = covariances[..., 1].astype(np.float64)
    rho = covariances[..., 2].astype(np.float64)
    return sigma_x * sigma_x, sigma_y * sigma_y, rho * sigma_x * sigma_y


def covariance_parameters(xx: np.ndarray, yy: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Inverse of :func:`covariance_matrices`: (..., 3) as [sigma_x, sigma_y, rho]."""
    sigma_x = np.sqrt(np.maximum(xx, 0.0))
    sigma_y = np.sqrt(np.maximum(yy, 0.0))
    scale = sigma_x * sigma_y
    with np.errstate(invalid='ignore', divide='ignore'):
        rho = np.where(scale > 0.0, xy / np.where(scale > 0.0, scale, 1.0), 0.0)
    return np.stack([sigma_x, sigma_y, np.clip(rho, -1.0, 1.0)], axis=-1)


def _weighted_rows(member_weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sum_k w_km values_k for values (N, K, ...): (N, M, ...), one batched BLAS matmul."""
    num_agents, num_input = values.shape[:2]
    flat = values.reshape(num_agents, num_input, -1)
    merged = np.matmul(member_weights.transpose(0, 2, 1), flat)
    return merged.reshape((num_agents, member_weights.shape[2]) + values.shape[2:])


def _moment_matched_covariances(positions: np.ndarray, covariances: np.ndarray,
                                member_weights: np.ndarray,
                                centres: np.ndarray) -> np.ndarray:
    """
    Covariance of each cluster's mixture: members' covariances plus their spread.

    Sigma_m = sum_k w_km (Sigma_k + y_k y_k^T) - c_m c_m^T, per step; ``positions``
    and ``centres`` in float64.
    """
    xx, yy, xy = covariance_matrices(covariances)
    x = positions[..., 0]
    y = positions[..., 1]
    cx = centres[..., 0]
    cy = centres[..., 1]
    merged_xx = _weighted_rows(member_weights, xx + x * x) - cx * cx
    merged_yy = _weighted_rows(member_weights, yy + y * y) - cy * cy
    merged_xy = _weighted_rows(member_weights, xy + x * y) - cx * cy
    return covariance_parameters(merged_xx, merged_yy, merged_xy)


def merge_modes(positions: np.ndarray, weights: np.ndarray,
                covariances: Optional[np.ndarray], seed_indices: np.ndarray,
                max_iterations: int) -> tuple:
    """
    Probability-weighted K-means of the K modes into M = seed_indices.shape[1] modes.

    Each iteration assigns every mode to the nearest centre by final-waypoint distance
    (ties to the lower centre), refills empty clusters, and moves every centre to the
    weighted mean of its members' whole trajectories. It stops when no assignment
    changes or after ``max_iterations`` iterations; the centres returned are always
    the weighted means of the returned assignment.

    Only final points decide assignments, and a centre's final point is the weighted
    mean of its members' final points, so the iterations run on final points alone and
    whole trajectories are averaged once, for the final assignment.

    Returns (centres (N, M, T, 2), masses (N, M), covariances (N, M, T, 3) or None,
    assignment (N, K), iterations run).
    """
    num_clusters = seed_indices.shape[1]
    final_points = positions[:, :, -1, :].astype(np.float64)
    centre_finals = _gather(final_points, seed_indices)
    assignment = None
    iterations = 0
    member_weights = mass = None
    while iterations < max_iterations:
        new_assignment, distances = _assign_to_centres(final_points, centre_finals)
        new_assignment = _refill_empty_clusters(new_assignment, distances, num_clusters)
        if assignment is not None and np.array_equal(new_assignment, assignment):
            break
        assignment = new_assignment
        member_weights, mass = _cluster_weights(weights, assignment, num_clusters)
        centre_finals = _weighted_rows(member_weights, final_points)
        iterations += 1
    positions64 = positions.astype(np.float64)
    centres = _weighted_rows(member_weights, positions64)
    merged_covariances = None
    if covariances is not None:
        merged_covariances = _moment_matched_covariances(positions64, covariances,
                                                         member_weights, centres)
    return centres, mass, merged_covariances, assignment, iterations


def _check_inputs(positions, probabilities, covariances, num_modes) -> None:
    if positions.ndim != 4 or positions.shape[-1] != 2:
        raise ValueError(f'positions must have shape (N, K, T, 2), got {positions.shape}')
    num_agents, num_input, num_steps, _ = positions.shape
    if probabilities.shape != (num_agents, num_input):
        raise ValueError(f'probabilities must have shape {(num_agents, num_input)}, '
                         f'got {probabilities.shape}')
    if covariances is not None and covariances.shape != (num_agents, num_input, num_steps, 3):
        raise ValueError(f'covariances must have shape {(num_agents, num_input, num_steps, 3)}'
                         f', got {covariances.shape}')
    if num_input == 0 or num_steps == 0:
        raise ValueError(f'need at least one mode and one step, got K={num_input}, '
                         f'T={num_steps}')
    if num_modes < 1:
        raise ValueError(f'num_modes must be at least 1, got {num_modes}')
    if np.any(probabilities < 0) or not np.all(np.isfinite(probabilities)):
        raise ValueError('probabilities must be finite and non-negative')


def _gather(array: Optional[np.ndarray], indices: np.ndarray) -> Optional[np.ndarray]:
    """Rows ``indices`` (N, M) along axis 1 of ``array`` (N, K, ...): (N, M, ...)."""
    if array is None:
        return None
    # Basic-slice copies per (agent, mode); take_along_axis would index every element.
    return array[np.arange(indices.shape[0])[:, None], indices]


def select(positions: np.ndarray, probabilities: np.ndarray,
           covariances: Optional[np.ndarray] = None, *, method: str, num_modes: int,
           nms_distance: float = 2.5, merge_max_iterations: int = 10) -> Selection:
    """
    Reduce every agent's K modes to M = min(num_modes, K) with the named method.

    greedy keeps the M most probable modes; nms the NMS picks (:func:`nms_indices`);
    merge the weighted K-means clusters seeded with the NMS picks (same threshold).
    The result is sorted by probability, renormalised over the kept modes, and carries
    the kept or merged covariances. An agent with K <= M passes through sorted and
    renormalised, whatever the method. Zero-sum weights count as uniform.
    """
    if method not in METHODS:
        raise ValueError(f'unknown selection method {method!r}; expected one of {METHODS}')
    positions = np.asarray(positions)
    probabilities = np.asarray(probabilities)
    _check_inputs(positions, probabilities, covariances, num_modes)
    weights = normalize_probabilities(probabilities)
    num_input = weights.shape[1]
    assignment = None
    iterations = 0
    if num_input <= num_modes:
        kept = order_by_probability(weights)
        out_positions = _gather(positions, kept)
        out_weights = np.take_along_axis(weights, kept, axis=1)
        out_covariances = _gather(covariances, kept)
    elif method == GREEDY:
        kept = greedy_indices(weights, num_modes)
        out_positions = _gather(positions, kept)
        out_weights = np.take_along_axis(weights, kept, axis=1)
        out_covariances = _gather(covariances, kept)
    else:
        kept = nms_indices(positions, weights, num_modes, nms_distance)
        if method == NMS:
            out_positions = _gather(positions, kept)
            out_weights = np.take_along_axis(weights, kept, axis=1)
            out_covariances = _gather(covariances, kept)
        else:
            out_positions, out_weights, out_covariances, assignment, iterations = merge_modes(
                positions, weights, covariances, kept, merge_max_iterations)
    # Sort the kept modes by probability and renormalise over them.
    order = order_by_probability(out_weights)
    out_weights = normalize_probabilities(np.take_along_axis(out_weights, order, axis=1))
    if assignment is not None:
        rank = np.argsort(order, axis=1)
        assignment = np.take_along_axis(rank, assignment, axis=1)
    return Selection(
        method=method,
        positions=_gather(out_positions, order).astype(positions.dtype, copy=False),
        probabilities=out_weights,
        covariances=None if out_covariances is None else _gather(out_covariances, order),
        source_indices=np.take_along_axis(kept, order, axis=1),
        assignment=assignment,
        iterations=iterations,
    )

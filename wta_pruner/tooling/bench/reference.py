"""
Per-agent reference implementations: what the batched kernels are measured against.

The same algorithms written one agent at a time, as one would without batching; every
kernel row of the bench checks that the batched kernel gives the same answer.
"""

import numpy as np

from wta_pruner.pruner.methods import AGGREGATE, GREEDY, NMS
from wta_pruner.tooling.bench.settings import MERGE_ITERATIONS, NMS_DISTANCE_M, NUM_KEPT


def _normalized(weights: np.ndarray) -> np.ndarray:
    total = weights.sum()
    return weights / total if total > 0 else np.full_like(weights, 1.0 / weights.size)


def _sorted_output(positions, weights, covariances) -> tuple:
    order = np.argsort(-weights, kind='stable')
    return positions[order], _normalized(weights[order]), covariances[order]


def reference_nms_picks(goals: np.ndarray, weights: np.ndarray, num_modes: int,
                        threshold: float) -> np.ndarray:
    """NMS of one agent: the input modes picked, in pick order."""
    order = np.argsort(-weights, kind='stable')
    goals = goals[order].astype(np.float64)
    picked = np.zeros(len(order), dtype=bool)
    suppressed = np.zeros(len(order), dtype=bool)
    picks = []
    for _ in range(num_modes):
        free = ~picked & ~suppressed
        choice = int(np.argmax(free if free.any() else ~picked))
        picks.append(choice)
        picked[choice] = True
        offset = goals - goals[choice]
        suppressed |= offset[:, 0] * offset[:, 0] + offset[:, 1] * offset[:, 1] < threshold ** 2
    return order[picks]


def reference_coverage_seeds(goals: np.ndarray, weights: np.ndarray, num_modes: int,
                             threshold: float) -> list:
    """Pick aggregation's seeds of one agent: the most uncovered mass within the threshold."""
    units = np.rint(np.clip(weights, 0.0, 1.0) * 2.0 ** 52).astype(np.int64)  # exact sums
    goals = goals.astype(np.float64)
    offset = goals[:, None, :] - goals[None, :, :]
    near = offset[..., 0] ** 2 + offset[..., 1] ** 2 < threshold ** 2
    np.fill_diagonal(near, True)  # a mode covers itself at any threshold
    uncovered = np.ones(len(weights), dtype=bool)
    picks = []
    for _ in range(num_modes):
        if uncovered.any():
            mass = np.where(uncovered, (near * (units * uncovered)).sum(axis=1), -1)
            choice = int(np.argmax(mass))
        else:
            choice = int(np.argmax(np.where(np.isin(np.arange(len(units)), picks), -1,
                                            units)))
        picks.append(choice)
        uncovered &= ~near[choice]
        uncovered[choice] = False
    return picks


def reference_aggregate_one(positions, weights, covariances, seeds, max_iterations) -> tuple:
    """Aggregate one agent: plain K-means from ``seeds``, split refill; centres etc."""
    num_clusters = len(seeds)
    finals = positions[:, -1].astype(np.float64)
    centres = finals[seeds]
    assignment = None
    for _ in range(max_iterations):
        distances = ((finals[:, None, :] - centres[None]) ** 2).sum(axis=2)
        new = distances.argmin(axis=1)
        for cluster in range(num_clusters):
            counts = np.bincount(new, minlength=num_clusters)
            if counts[cluster] == 0:
                largest = int(np.argmax(counts))
                members = np.flatnonzero(new == largest)[:counts[largest] // 2]
                new[members] = cluster
        if assignment is not None and np.array_equal(new, assignment):
            break
        assignment = new
        for cluster in range(num_clusters):
            centres[cluster] = finals[assignment == cluster].mean(axis=0)
    uniform = np.ones_like(weights)
    merged, _, merged_covariances = reference_merge_one(
        positions, uniform, covariances, seeds, 0, assignment)
    mass = np.array([weights[assignment == c].sum() for c in range(num_clusters)])
    return merged, mass, merged_covariances


def reference_merge_one(positions, weights, covariances, seeds, max_iterations,
                        assignment=None) -> tuple:
    """
    Weighted K-means of one agent's modes, seeded with ``seeds``: centres, masses, covs.

    ``assignment`` given and ``max_iterations`` 0: the moments of that assignment.
    """
    num_clusters = len(seeds)
    finals = positions[:, -1].astype(np.float64)
    centres = finals[seeds]
    for _ in range(max_iterations):
        distances = ((finals[:, None, :] - centres[None]) ** 2).sum(axis=2)
        new = distances.argmin(axis=1)
        for cluster in range(num_clusters):
            counts = np.bincount(new, minlength=num_clusters)
            if counts[cluster] == 0:
                own = distances[np.arange(len(new)), new]
                mover = int(np.argmax(np.where(counts[new] > 1, own, -np.inf)))
                new[mover] = cluster
        if assignment is not None and np.array_equal(new, assignment):
            break
        assignment = new
        for cluster in range(num_clusters):
            members = assignment == cluster
            member_weights = _normalized(weights[members])
            centres[cluster] = member_weights @ finals[members]
    merged = np.empty((num_clusters,) + positions.shape[1:])
    mass = np.empty(num_clusters)
    merged_covariances = np.empty((num_clusters,) + covariances.shape[1:])
    for cluster in range(num_clusters):
        members = assignment == cluster
        mass[cluster] = weights[members].sum()
        member_weights = _normalized(weights[members])
        member_positions = positions[members].astype(np.float64)
        centre = np.tensordot(member_weights, member_positions, axes=1)
        spread = member_positions - centre
        sigma = covariances[members].astype(np.float64)
        xx = np.tensordot(member_weights, sigma[..., 0] ** 2 + spread[..., 0] ** 2, axes=1)
        yy = np.tensordot(member_weights, sigma[..., 1] ** 2 + spread[..., 1] ** 2, axes=1)
        xy = np.tensordot(member_weights, sigma[..., 2] * sigma[..., 0] * sigma[..., 1]
                          + spread[..., 0] * spread[..., 1], axes=1)
        sigma_x, sigma_y = np.sqrt(xx), np.sqrt(yy)
        merged[cluster] = centre
        merged_covariances[cluster] = np.stack(
            [sigma_x, sigma_y, np.clip(xy / (sigma_x * sigma_y), -1.0, 1.0)], axis=-1)
    return merged, mass, merged_covariances


def reference_select(positions, probabilities, covariances, method: str) -> tuple:
    """Select M modes agent by agent; returns stacked (positions, probabilities, covs)."""
    rows = []
    for agent in range(positions.shape[0]):
        weights = _normalized(probabilities[agent].astype(np.float64))
        if method == GREEDY:
            kept = np.argsort(-weights, kind='stable')[:NUM_KEPT]
            rows.append(_sorted_output(positions[agent][kept], weights[kept],
                                       covariances[agent][kept]))
            continue
        seeds = reference_nms_picks(positions[agent, :, -1], weights, NUM_KEPT,
                                    NMS_DISTANCE_M)
        if method == AGGREGATE:
            seeds = reference_coverage_seeds(positions[agent, :, -1], weights, NUM_KEPT,
                                             NMS_DISTANCE_M)
            rows.append(_sorted_output(*reference_aggregate_one(
                positions[agent], weights, covariances[agent], seeds, MERGE_ITERATIONS)))
            continue
        if method == NMS:
            rows.append(_sorted_output(positions[agent][seeds], weights[seeds],
                                       covariances[agent][seeds]))
        else:
            rows.append(_sorted_output(*reference_merge_one(
                positions[agent], weights, covariances[agent], seeds, MERGE_ITERATIONS)))
    return tuple(np.stack(column) for column in zip(*rows))

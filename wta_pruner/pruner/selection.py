"""
Mode selection for multi-modal forecasts: greedy, NMS and probability-weighted merging.

Every function works on a batch of agents that share K (modes) and T (steps):

- ``positions``: (N, K, T, 2) float, metres.
- ``probabilities``: (N, K) float, non-negative mixture weights (any scale).
- ``covariances``: None, or (N, K, T, 3) float as [sigma_x, sigma_y, rho] per step.

Loops run over the M output modes or over merge iterations, never over agents or the
K input modes. The methods are registered, and called, in :mod:`wta_pruner.pruner.methods`.
"""

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from wta_pruner.pruner.weights import normalize_probabilities


@dataclass(frozen=True)
class Selection:
    """
    The M kept modes of every agent, sorted by probability (highest first).

    ``source_indices`` (N, M) names the input mode each kept mode is, for greedy and
    NMS; for merge it is the input mode that seeded the cluster. ``assignment`` (N, K)
    is, for merge, the output mode (column of the result) every input mode was merged
    into, and None otherwise (also for a merge stopped before its first iteration).
    ``iterations`` counts the merge iterations (0 otherwise); ``stopped`` is true when
    ``should_stop`` ended the merge before it converged or ran out of iterations.
    """

    method: str
    positions: np.ndarray
    probabilities: np.ndarray
    covariances: Optional[np.ndarray]
    source_indices: np.ndarray
    assignment: Optional[np.ndarray]
    iterations: int
    stopped: bool = False

    @property
    def num_modes(self) -> int:
        """M, the number of kept modes per agent."""
        return self.probabilities.shape[1]


def order_by_probability(probabilities: np.ndarray) -> np.ndarray:
    """Mode indices by decreasing probability; ties keep the lower index first."""
    return np.argsort(-np.asarray(probabilities), axis=-1, kind='stable')


def greedy_indices(probabilities: np.ndarray, num_modes: int) -> np.ndarray:
    """Return the indices (N, M) of the M most probable modes of each agent, in order."""
    probabilities = np.asarray(probabilities)
    if num_modes >= probabilities.shape[1]:
        return order_by_probability(probabilities)
    # M argmax passes, not a full stable sort of K: argmax takes the first maximum, so
    # ties go to the lower index as in the stable order.
    # A C-ordered copy, so that the flat view below writes into it.
    remaining = np.array(probabilities, dtype=np.result_type(probabilities.dtype, np.float32),
                         order='C')
    flat = remaining.ravel()
    offsets = np.arange(remaining.shape[0]) * remaining.shape[1]
    picks = np.empty((remaining.shape[0], num_modes), dtype=np.int64)
    for slot in range(num_modes):
        picks[:, slot] = choice = remaining.argmax(axis=1)
        flat[choice + offsets] = -np.inf
    return picks


def final_points(positions: np.ndarray) -> tuple:
    """Return the final waypoints' x and y (N, K) as contiguous float64 arrays."""
    finals = positions[:, :, -1, :].astype(np.float64)
    return np.ascontiguousarray(finals[:, :, 0]), np.ascontiguousarray(finals[:, :, 1])


# Bounds of a merged covariance (sigma > 0, -1 < rho < 1 in float32, as inputs must be).
SIGMA_FLOOR = 1e-18  # metres; its square is still a normal float32
RHO_LIMIT = 1.0 - 1e-6  # the largest |rho| published, < 1 in float32

_SUPPRESSED = -1.0  # NMS scores: below every weight, above every picked mode
_PICKED = -2.0


def nms_indices(positions: np.ndarray, probabilities: np.ndarray, num_modes: int,
                distance_threshold, finals: Optional[tuple] = None) -> np.ndarray:
    """
    Pick (N, M) indices by non-maximum suppression on final waypoints (MTR semantics).

    Modes are visited in decreasing probability. Each pick suppresses every mode whose
    final point lies strictly closer than ``distance_threshold`` to the pick's final
    point. When no unsuppressed mode is left, the remaining picks are the suppressed
    modes in probability order, so M distinct modes come out whenever K >= M. Picks are
    in pick order; ties go to the lower index. ``distance_threshold`` is one distance,
    or one per agent (N,) (per-class thresholds). ``finals`` is :func:`final_points` of
    ``positions``, when the caller has it already.
    """
    num_agents, num_input = probabilities.shape
    weights = np.asarray(probabilities, dtype=np.float64)
    goal_x, goal_y = final_points(positions) if finals is None else finals
    threshold = np.asarray(distance_threshold, dtype=np.float64)
    squared_threshold = (threshold * threshold).reshape(-1, 1) if threshold.ndim else (
        float(threshold) ** 2)
    # One score per mode: its weight while free (>= 0), _SUPPRESSED, then _PICKED. The
    # most probable free mode is then one argmax, first of equals, with no mask rebuilt
    # per slot; an agent without a free mode shows as a negative score and falls back.
    score = weights.copy()
    unpicked = weights.copy()  # weights, and -1 once picked: where the fallback looks
    flat_score, flat_unpicked = score.ravel(), unpicked.ravel()
    flat_x, flat_y = goal_x.ravel(), goal_y.ravel()
    offsets = np.arange(num_agents) * num_input
    dx, dy = np.empty_like(goal_x), np.empty_like(goal_y)
    picks = np.empty((num_agents, num_modes), dtype=np.int64)
    for slot in range(num_modes):
        choice = score.argmax(axis=1)
        flat_choice = choice + offsets
        exhausted = flat_score[flat_choice] < 0.0
        if exhausted.any():  # no free mode left: the most probable unpicked one
            choice = np.where(exhausted, unpicked.argmax(axis=1), choice)
            flat_choice = choice + offsets
        picks[:, slot] = choice
        # Only the M picks' distance rows are needed, not all K x K; squared distances
        # against the squared threshold: the same strict test, no sqrt.
        np.subtract(goal_x, flat_x[flat_choice][:, None], out=dx)
        np.subtract(goal_y, flat_y[flat_choice][:, None], out=dy)
        dx *= dx
        dy *= dy
        dx += dy
        # Free modes within the threshold become suppressed; picked ones stay picked.
        # (putmask: a ufunc's where= runs branchy, several times slower on mixed masks.)
        np.putmask(score, (dx < squared_threshold) & (score > _SUPPRESSED), _SUPPRESSED)
        flat_score[flat_choice] = _PICKED
        flat_unpicked[flat_choice] = -1.0
    return picks


def _assign_to_centres(final_x: np.ndarray, final_y: np.ndarray,
                       centre_finals: np.ndarray) -> tuple:
    """
    Nearest centre (N, K) by final-waypoint distance, ties to the lower centre.

    Also returns the squared distances, laid out (M, N, K): the minimum over centres is
    then an elementwise pass, where an argmin over a short last axis is not.
    """
    squared = final_x - centre_finals[:, :, 0].T[:, :, None]
    dy = final_y - centre_finals[:, :, 1].T[:, :, None]
    squared *= squared
    dy *= dy
    squared += dy
    # The first centre at the minimum distance, as argmin would pick it: each centre at
    # the minimum scores M - m, and the best score is the lowest m. Minima and maxima
    # over the first axis are elementwise passes; argmin and argmax over it are not.
    num_centres = squared.shape[0]
    scores = np.arange(num_centres, 0, -1, dtype=np.min_scalar_type(num_centres))[:, None, None]
    at_minimum = (squared == squared.min(axis=0)).view(np.uint8)  # broadcasts to the dtype
    nearest = num_centres - (at_minimum * scores).max(axis=0).astype(np.int64)
    return nearest, squared


def _flat_index(indices: np.ndarray, row_length: int) -> np.ndarray:
    """
    Flat positions, in a raveled (N, ``row_length``) array, of the (N, M) ``indices``.

    For gathers by one take, and for bincount over all agents at once (an assignment's
    flat (agent, cluster) index).
    """
    return (indices + (np.arange(indices.shape[0]) * row_length)[:, None]).ravel()


def _cluster_counts(assignment: np.ndarray, num_clusters: int) -> np.ndarray:
    """Members per cluster (N, M)."""
    return np.bincount(_flat_index(assignment, num_clusters),
                       minlength=assignment.shape[0] * num_clusters).reshape(-1, num_clusters)


def _refill_empty_clusters(assignment: np.ndarray, distances: np.ndarray,
                           num_clusters: int) -> np.ndarray:
    """
    Give every empty cluster the mode farthest from its own centre; distances (M, N, K).

    Only modes of clusters with more than one member move, so refilling one cluster
    never empties another. The mode moved is the farthest by final-waypoint distance,
    ties to the lowest index (the scikit-learn relocation rule).
    """
    counts = _cluster_counts(assignment, num_clusters)
    if counts.size == 0 or counts.min() > 0:  # the usual case: nothing to refill, no copy
        return assignment
    assignment = assignment.copy()
    num_agents = assignment.shape[0]
    rows = np.arange(num_agents)
    own_distance = np.take_along_axis(distances, assignment[None], axis=0)[0]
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


def _cluster_final_means(weights: np.ndarray, assignment: np.ndarray, final_x: np.ndarray,
                         final_y: np.ndarray, num_clusters: int) -> np.ndarray:
    """
    Weighted mean final point of every cluster (N, M, 2), by bincount over all agents.

    A cluster whose members all have zero weight averages them uniformly, as
    :func:`_cluster_weights` does; no cluster is empty after the refill.
    """
    index = _flat_index(assignment, num_clusters)
    size = assignment.shape[0] * num_clusters
    flat_weights = weights.ravel()
    mass = np.bincount(index, flat_weights, minlength=size)
    sums = [np.bincount(index, flat_weights * values.ravel(), minlength=size)
            for values in (final_x, final_y)]
    massless = mass <= 0.0
    if massless.any():
        counts = np.bincount(index, minlength=size)
        uniform = [np.bincount(index, values.ravel(), minlength=size)
                   for values in (final_x, final_y)]
        sums = [np.where(massless, u, s) for u, s in zip(uniform, sums)]
        mass = np.where(massless, counts, mass)
    means = np.stack(sums, axis=-1) / np.where(mass > 0.0, mass, 1.0)[:, None]
    return means.reshape(-1, num_clusters, 2)


def _cluster_weights(weights: np.ndarray, assignment: np.ndarray, num_clusters: int,
                     dtype=np.float64) -> tuple:
    """
    Per-cluster normalised member weights (N, K, M) in ``dtype`` and cluster masses (N, M).

    A non-empty cluster whose members all have zero weight averages them uniformly.
    """
    index = _flat_index(assignment, num_clusters)
    size = assignment.shape[0] * num_clusters
    mass = np.bincount(index, weights.ravel(), minlength=size)
    counts = np.bincount(index, minlength=size)
    own_mass, own_count = mass[index], counts[index]
    massless = own_mass <= 0.0
    own = np.where(massless, 1.0 / own_count,
                   weights.ravel() / np.where(massless, 1.0, own_mass))
    member_weights = np.zeros(assignment.shape + (num_clusters,), dtype=dtype)
    np.put_along_axis(member_weights, assignment[:, :, None],
                      own.reshape(assignment.shape)[:, :, None], axis=2)
    return member_weights, mass.reshape(-1, num_clusters)


def covariance_matrices(covariances: np.ndarray) -> tuple:
    """Split [sigma_x, sigma_y, rho] into the entries (xx, yy, xy) of each 2x2 matrix."""
    sigma_x = covariances[..., 0].astype(np.float64)
    sigma_y = covariances[..., 1].astype(np.float64)
    rho = covariances[..., 2].astype(np.float64)
    return sigma_x * sigma_x, sigma_y * sigma_y, rho * sigma_x * sigma_y


def covariance_parameters(xx: np.ndarray, yy: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """
    Inverse of :func:`covariance_matrices`: (..., 3) as [sigma_x, sigma_y, rho].

    In the dtype of the inputs. The result is a valid covariance as the messages define
    it: sigma at least :data:`SIGMA_FLOOR` (a variance can underflow to 0) and |rho| at
    most :data:`RHO_LIMIT` (modes far apart give correlations that round to +-1). Each
    channel is computed whole and contiguous and interleaved once at the end: numpy is
    several times slower per element writing into one channel of an interleaved array.
    """
    sigma_x = np.sqrt(np.maximum(xx, SIGMA_FLOOR * SIGMA_FLOOR))
    sigma_y = np.sqrt(np.maximum(yy, SIGMA_FLOOR * SIGMA_FLOOR))
    scale = sigma_x * sigma_y
    rho = np.zeros_like(scale)  # where the product of the sigmas underflows
    np.divide(xy, scale, out=rho, where=scale > 0.0)
    np.clip(rho, -RHO_LIMIT, RHO_LIMIT, out=rho)
    return np.stack([sigma_x, sigma_y, rho], axis=-1)


def _weighted_rows(member_weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Sum_k w_km values_k for values (N, K, ...): (N, M, ...), one batched BLAS matmul."""
    num_agents, num_input = values.shape[:2]
    flat = values.reshape(num_agents, num_input, int(np.prod(values.shape[2:])))  # N may be 0
    merged = np.matmul(member_weights.transpose(0, 2, 1), flat)
    return merged.reshape((num_agents, member_weights.shape[2]) + values.shape[2:])


def _moment_matched_covariances(positions: np.ndarray, covariances: np.ndarray,
                                member_weights: np.ndarray, centres: np.ndarray,
                                assignment: np.ndarray) -> np.ndarray:
    """
    Covariance of each cluster's mixture: members' covariances plus their spread.

    Sigma_m = sum_k w_km Sigma_k + sum_k w_km d_k d_k^T with d_k = y_k - c_m, per step.
    Every mode belongs to one cluster, so its spread is taken about its own centre: one
    (N, K, T) pass, like sum_k w_km y_k y_k^T - c_m c_m^T, but without that form's
    cancellation, which float32 could not afford far from the origin. Computed in the
    dtype of ``member_weights`` and returned in it as [sigma_x, sigma_y, rho].
    """
    dtype = member_weights.dtype
    # numpy is fast on whole contiguous arrays and several times slower per element on
    # one channel of an interleaved one: square all channels at once ([sigma_x^2,
    # sigma_y^2, rho^2]), overwrite the third, and keep the spread terms apart, adding
    # them channel by channel only on the small (N, M, T) results, in one dtype.
    terms = np.square(covariances, dtype=dtype)
    np.multiply(covariances[..., 0], covariances[..., 1], out=terms[..., 2])
    terms[..., 2] *= covariances[..., 2]
    spread = _gather(centres, assignment)
    np.subtract(positions, spread, out=spread)
    cross = spread[..., 0] * spread[..., 1]
    np.square(spread, out=spread)
    own = _weighted_rows(member_weights, terms)
    spread = _weighted_rows(member_weights, spread)
    cross = _weighted_rows(member_weights, cross)
    return covariance_parameters(own[..., 0] + spread[..., 0], own[..., 1] + spread[..., 1],
                                 own[..., 2] + cross)


def merge_modes(positions: np.ndarray, weights: np.ndarray,
                covariances: Optional[np.ndarray], seed_indices: np.ndarray,
                max_iterations: int, should_stop: Optional[Callable[[], bool]] = None,
                finals: Optional[tuple] = None) -> tuple:
    """
    Probability-weighted K-means of the K modes into M = seed_indices.shape[1] modes.

    Each iteration assigns every mode to the nearest centre by final-waypoint distance
    (ties to the lower centre), refills empty clusters, and moves every centre to the
    weighted mean of its members' whole trajectories. It stops when no assignment
    changes or after ``max_iterations`` iterations; the centres returned are always
    the weighted means of the returned assignment.

    Anytime: ``should_stop`` (no arguments, true to stop) is asked before every
    iteration, and a stop returns the current centres, a valid M-mode set. Stopped
    before the first iteration, there is no assignment yet: the seeds come back as they
    are, with their own weights and covariances (what NMS keeps), and assignment None.

    Only final points decide assignments, and a centre's final point is the weighted
    mean of its members' final points, so the iterations run on final points alone and
    whole trajectories are averaged once, for the final assignment, in the dtype of
    ``positions`` (float32 stays float32).

    Returns (centres (N, M, T, 2), masses (N, M), covariances (N, M, T, 3) or None,
    assignment (N, K) or None, iterations run).
    """
    num_clusters = seed_indices.shape[1]
    final_x, final_y = final_points(positions) if finals is None else finals
    rows = np.arange(positions.shape[0])[:, None]
    centre_finals = np.stack([final_x[rows, seed_indices], final_y[rows, seed_indices]], -1)
    assignment = None
    iterations = 0
    # Agents whose assignment still changes. One that did not change is at a fixed
    # point (same assignment, same centres) and stays there, so it drops out.
    active = np.arange(positions.shape[0])
    active_x, active_y, active_weights = final_x, final_y, weights
    while iterations < max_iterations and not (should_stop is not None and should_stop()):
        new_assignment, distances = _assign_to_centres(active_x, active_y,
                                                       centre_finals[active])
        new_assignment = _refill_empty_clusters(new_assignment, distances, num_clusters)
        if assignment is None:
            assignment = new_assignment
        else:
            changed = (new_assignment != assignment[active]).any(axis=1)
            if not changed.any():
                break
            if not changed.all():
                active, new_assignment = active[changed], new_assignment[changed]
                active_x, active_y = active_x[changed], active_y[changed]
                active_weights = active_weights[changed]
            assignment[active] = new_assignment
        centre_finals[active] = _cluster_final_means(active_weights, new_assignment, active_x,
                                                     active_y, num_clusters)
        iterations += 1
    if assignment is None:
        seeds_covariances = _gather(covariances, seed_indices)
        dtype = np.result_type(positions.dtype, np.float32)  # as merged covariances have
        return (_gather(positions, seed_indices), _gather(weights, seed_indices),
                None if seeds_covariances is None else seeds_covariances.astype(dtype),
                None, 0)
    dtype = np.result_type(positions.dtype, np.float32)
    member_weights, mass = _cluster_weights(weights, assignment, num_clusters, dtype)
    positions = positions.astype(dtype, copy=False)
    centres = _weighted_rows(member_weights, positions)
    merged_covariances = None
    if covariances is not None:
        merged_covariances = _moment_matched_covariances(positions, covariances,
                                                         member_weights, centres, assignment)
        overflowed = ~np.isfinite(merged_covariances).all(axis=(1, 2, 3))
        if dtype != np.float64 and overflowed.any():
            # Squares of huge sigmas or spreads overflow float32 (sigma 1e20 is valid
            # input): those agents again in float64, the result in float64 for all.
            wide_weights, _ = _cluster_weights(weights[overflowed], assignment[overflowed],
                                               num_clusters, np.float64)
            wide_positions = positions[overflowed].astype(np.float64)
            merged_covariances = merged_covariances.astype(np.float64)
            merged_covariances[overflowed] = _moment_matched_covariances(
                wide_positions, covariances[overflowed].astype(np.float64), wide_weights,
                _weighted_rows(wide_weights, wide_positions), assignment[overflowed])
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
    # A NaN fails both comparisons: min and max propagate it.
    if probabilities.size and not (probabilities.min() >= 0
                                   and probabilities.max() < np.inf):
        raise ValueError('probabilities must be finite and non-negative')


def _gather(array: Optional[np.ndarray], indices: np.ndarray,
            flat_indices: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
    """
    Rows ``indices`` (N, M) along axis 1 of ``array`` (N, K, ...): (N, M, ...).

    For a 2-D ``array`` this is ``np.take_along_axis(array, indices, axis=1)``, faster.

    ``flat_indices`` is :func:`_flat_index` of ``indices``, when the caller has it.
    """
    if array is None:
        return None
    # One take of whole rows of the (N * K, ...) array by flat index: a block copy per
    # (agent, mode), several times faster than fancy indexing on two axes.
    num_agents, num_input = array.shape[:2]
    if flat_indices is None:
        flat_indices = _flat_index(indices, num_input)
    rows = array.reshape((num_agents * num_input,) + array.shape[2:])
    return rows.take(flat_indices, axis=0).reshape(indices.shape + array.shape[2:])


class _StopRecorder:
    """Pass a ``should_stop`` through and remember whether it ended the merge."""

    def __init__(self, should_stop: Callable[[], bool]) -> None:
        self._should_stop = should_stop
        self.stopped = False

    def __call__(self) -> bool:
        self.stopped = bool(self._should_stop())
        return self.stopped


@dataclass(frozen=True)
class SelectionSettings:
    """
    The settings a selection method may read: NMS threshold, merge iteration cap.

    ``nms_distance`` is one distance in metres, or one per agent (N,).
    """

    nms_distance: object = 2.5
    merge_max_iterations: int = 10


def prepare_inputs(positions, probabilities, covariances, num_modes) -> tuple:
    """
    Check shapes and weights (ValueError); return positions and C-ordered float weights.

    Floats, as bool and unsigned weights cannot be negated for sorting.
    """
    positions = np.asarray(positions)
    probabilities = np.ascontiguousarray(
        probabilities, dtype=np.result_type(np.asarray(probabilities).dtype, np.float32))
    _check_inputs(positions, probabilities, covariances, num_modes)
    return positions, probabilities


def keep_modes(method: str, positions: np.ndarray, probabilities: np.ndarray,
               covariances: Optional[np.ndarray], kept: np.ndarray) -> Selection:
    """Return the :class:`Selection` of input modes ``kept`` (N, M), in output order."""
    # One gather of the kept modes, already sorted by probability.
    flat = _flat_index(kept, probabilities.shape[1])
    return Selection(
        method=method, positions=_gather(positions, kept, flat),
        probabilities=normalize_probabilities(_gather(probabilities, kept, flat)),
        covariances=_gather(covariances, kept, flat), source_indices=kept,
        assignment=None, iterations=0)


# The methods. Each takes checked inputs with K > M and returns the M kept modes sorted
# by probability, renormalised. Picks depend only on the order of the weights and their
# ties, which scaling a row does not change (a zero row and its uniform version tie
# everywhere alike): only merge, which averages with them, normalises the weights.

def greedy_selection(positions, probabilities, covariances, num_modes: int,
                     settings: SelectionSettings, should_stop=None) -> Selection:
    """Keep the M most probable modes (ties to the lower index)."""
    kept = greedy_indices(probabilities, num_modes)  # already in the output order
    return keep_modes('greedy', positions, probabilities, covariances, kept)


def nms_selection(positions, probabilities, covariances, num_modes: int,
                  settings: SelectionSettings, should_stop=None) -> Selection:
    """Keep the NMS picks (:func:`nms_indices`) at ``settings.nms_distance``."""
    kept = nms_indices(positions, probabilities, num_modes, settings.nms_distance)
    kept_weights = _gather(probabilities, kept)
    # Picks come in decreasing weight unless NMS ran out of free modes and filled from
    # the suppressed ones: sort only then.
    if (kept_weights[:, 1:] > kept_weights[:, :-1]).any():
        kept = _gather(kept, order_by_probability(kept_weights))
    return keep_modes('nms', positions, probabilities, covariances, kept)


def merge_selection(positions, probabilities, covariances, num_modes: int,
                    settings: SelectionSettings, should_stop=None) -> Selection:
    """Merge into weighted K-means clusters (:func:`merge_modes`) seeded by NMS picks."""
    stop = None if should_stop is None else _StopRecorder(should_stop)
    finals = final_points(positions)
    kept = nms_indices(positions, probabilities, num_modes, settings.nms_distance, finals)
    out_positions, out_weights, out_covariances, assignment, iterations = merge_modes(
        positions, normalize_probabilities(probabilities), covariances, kept,
        settings.merge_max_iterations, stop, finals)
    # Sort the merged modes by probability and renormalise over them.
    order = order_by_probability(out_weights)
    out_weights = normalize_probabilities(_gather(out_weights, order))
    if assignment is not None:
        rank = np.argsort(order, axis=1)
        assignment = _gather(rank, assignment)
    return Selection(
        method='merge',
        positions=_gather(out_positions, order).astype(positions.dtype, copy=False),
        probabilities=out_weights,
        covariances=None if out_covariances is None else _gather(out_covariances, order),
        source_indices=_gather(kept, order),
        assignment=assignment,
        iterations=iterations,
        stopped=stop is not None and stop.stopped,
    )

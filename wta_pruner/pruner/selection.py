"""
Mode selection for multi-modal forecasts: greedy, NMS, merging and aggregation.

Every function works on a batch of agents that share K (modes) and T (steps):

- ``positions``: (N, K, T, 2) float, metres.
- ``probabilities``: (N, K) float, non-negative mixture weights (any scale).
- ``covariances``: None, or (N, K, T, 3) float as [sigma_x, sigma_y, rho] per step.

In numpy, loops run over the M output modes, never over agents or the K input modes;
merging's and aggregation's iterations and merged moments are vectorised over agents
(:mod:`.merge_kernels`, numpy, one implementation in every process). The methods are
registered, and called, in :mod:`wta_pruner.pruner.methods`.
"""

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from wta_pruner.pruner import merge_kernels
from wta_pruner.pruner.kernel_cache import frozen
from wta_pruner.pruner.weights import normalize_probabilities


NUMPY_KERNELS = 'numpy'  # merging's and aggregation's passes: numpy (the default)
COMPILED_KERNELS = 'compiled'  # or numba's (:mod:`.merge_compiled`), chosen explicitly
KERNEL_CHOICES = (NUMPY_KERNELS, COMPILED_KERNELS)
# The node's choice at start: compiled when it starts with an EM head (whose kernels
# load numba anyway, so compiled merging costs no memory there), numpy without.
AUTO_KERNELS = 'auto'


def resolve_merge_kernels(choice: str, with_head: bool) -> str:
    """
    Return the passes a node runs for the parameter ``choice``: numpy or compiled.

    ``auto`` is compiled when the node starts with an EM head (``with_head``), numpy
    otherwise; ``numpy`` and ``compiled`` are themselves. Decided once, at start: a head
    loaded or swapped later changes nothing. ValueError for another name.
    """
    if choice == AUTO_KERNELS:
        return COMPILED_KERNELS if with_head else NUMPY_KERNELS
    if choice not in KERNEL_CHOICES:
        raise ValueError(f'merge kernels must be one of {AUTO_KERNELS}, '
                         f'{", ".join(KERNEL_CHOICES)}; got {choice!r}')
    return choice


def merge_passes(kernels: str):
    """
    Return the module of merging's passes that ``kernels`` names: numpy or compiled.

    A choice the caller makes (the node's ``merge_kernels``, read at configure time),
    never something another import switches. ``compiled`` imports numba and compiles
    (or loads from numba's cache) on its first use in a process; the node asks for it
    when it configures, so that no message pays for it. ValueError for another name.
    """
    if kernels == NUMPY_KERNELS:
        return merge_kernels
    if kernels != COMPILED_KERNELS:
        raise ValueError(f'merge kernels must be one of {", ".join(KERNEL_CHOICES)}; '
                         f'got {kernels!r}')
    from wta_pruner.pruner import merge_compiled
    merge_compiled.compile_kernels()
    return merge_compiled


@dataclass(frozen=True)
class Selection:
    """
    The M kept modes of every agent, sorted by probability (highest first).

    ``source_indices`` (N, M) names the input mode each kept mode is, for greedy and
    NMS; for merge and aggregate it is the input mode that seeded the cluster.
    ``assignment`` (N, K) is, for merge and aggregate, the output mode (column of the
    result) every input mode was merged into, and None otherwise (also for one stopped
    before its first iteration). ``iterations`` counts their iterations (0 otherwise);
    ``stopped`` is true when ``should_stop`` ended them before they converged or ran out
    of iterations.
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


def _flat_index(indices: np.ndarray, row_length: int) -> np.ndarray:
    """
    Flat positions, in a raveled (N, ``row_length``) array, of the (N, M) ``indices``.

    For gathers of whole rows by one take (:func:`_gather`).
    """
    return (indices + (np.arange(indices.shape[0]) * row_length)[:, None]).ravel()


def covariance_matrices(covariances: np.ndarray) -> tuple:
    """Split [sigma_x, sigma_y, rho] into the entries (xx, yy, xy) of each 2x2 matrix."""
    sigma_x = covariances[..., 0].astype(np.float64)
    sigma_y = covariances[..., 1].astype(np.float64)
    rho = covariances[..., 2].astype(np.float64)
    return sigma_x * sigma_x, sigma_y * sigma_y, rho * sigma_x * sigma_y


def merge_modes(positions: np.ndarray, weights: np.ndarray,
                covariances: Optional[np.ndarray], seed_indices: np.ndarray,
                max_iterations: int, should_stop: Optional[Callable[[], bool]] = None,
                finals: Optional[tuple] = None, plain_means: bool = False,
                kernels: str = NUMPY_KERNELS) -> tuple:
    """
    Probability-weighted K-means of the K modes into M = seed_indices.shape[1] modes.

    Each iteration assigns every mode to the nearest centre by final-waypoint distance
    (ties to the lower centre), refills empty clusters, and moves every centre to the
    weighted mean of its members' whole trajectories. It stops when no assignment
    changes or after ``max_iterations`` iterations; the centres returned are always
    the weighted means of the returned assignment.

    ``plain_means`` gives aggregation's K-means instead (:func:`aggregate_selection`):
    centres and moments are the members' plain means, empty clusters are refilled by
    splitting the largest (:func:`.merge_kernels.refill_split`); the masses are still
    the members' probability mass. ``kernels`` names the passes that run
    (:func:`merge_passes`).

    Anytime: ``should_stop`` (no arguments, true to stop) is asked before every
    iteration, and a stop returns the current centres, a valid M-mode set. Stopped
    before the first iteration, there is no assignment yet: the seeds come back as they
    are, with their own weights and covariances (what NMS keeps), and assignment None.

    Only final points decide assignments, and a centre's final point is the weighted
    mean of its members' final points, so the iterations run on final points alone and
    whole trajectories are averaged once, for the final assignment. Both run over all
    agents at once (:mod:`.merge_kernels`), in float64; the results come back in the
    dtype of ``positions`` (float32 stays float32).

    Returns (centres (N, M, T, 2), masses (N, M), covariances (N, M, T, 3) or None,
    assignment (N, K) or None, iterations run).
    """
    num_agents, num_input = weights.shape
    num_clusters = seed_indices.shape[1]
    final_x, final_y = final_points(positions) if finals is None else finals
    weights = np.ascontiguousarray(weights, dtype=np.float64)
    means_of = np.ones_like(weights) if plain_means else weights
    rows = np.arange(num_agents)[:, None]
    centre_finals = np.stack([final_x[rows, seed_indices], final_y[rows, seed_indices]], -1)
    assignment = np.zeros((num_agents, num_input), dtype=np.int64)
    # Agents whose assignment still changes. One that did not change is at a fixed
    # point (same assignment, same centres) and drops out.
    active = np.ones(num_agents, dtype=bool)
    iterations = 0
    passes = merge_passes(kernels)
    while iterations < max_iterations and not (should_stop is not None and should_stop()):
        changed = passes.kmeans_step(final_x, final_y, means_of, centre_finals,
                                     assignment, active, iterations == 0, plain_means)
        if iterations > 0 and changed == 0:
            break
        iterations += 1
    dtype = np.result_type(positions.dtype, np.float32)
    if iterations == 0:
        seeds_covariances = _gather(covariances, seed_indices)
        return (_gather(positions, seed_indices), _gather(weights, seed_indices),
                None if seeds_covariances is None else _narrowed(seeds_covariances, dtype),
                None, 0)
    # Positions and covariances are read in one dtype, float32 or float64 (the wider of
    # the two: float64 covariances are not narrowed, a huge sigma would be lost).
    read_as = dtype if covariances is None else np.result_type(dtype, covariances.dtype)
    if read_as not in (np.float32, np.float64):  # longdouble: the moments are float64
        read_as = np.float64
    num_steps = positions.shape[2]
    centres = np.empty((num_agents, num_clusters, num_steps, 2), dtype=np.float64)
    mass = np.empty((num_agents, num_clusters), dtype=np.float64)
    merged = np.empty((num_agents, num_clusters, num_steps, 3), dtype=np.float64)
    passes.merged_moments(
        frozen(np.ascontiguousarray(positions, dtype=read_as)),
        frozen(np.zeros((0, 1, 1, 3), dtype=read_as) if covariances is None
               else np.ascontiguousarray(covariances, dtype=read_as)),
        means_of, assignment, centres, mass, merged, weights)
    return (centres.astype(dtype), mass,
            None if covariances is None else _narrowed(merged, dtype), assignment, iterations)


def _narrowed(covariances: np.ndarray, dtype) -> np.ndarray:
    """
    Return covariances in ``dtype`` (the positions'), unless a value does not fit it.

    A sigma beyond float32's range keeps the wider dtype, for every agent: one dtype per
    result, however early a merge stopped.
    """
    narrow = covariances.astype(dtype)
    wide = np.result_type(dtype, covariances.dtype)
    if wide == narrow.dtype or np.isfinite(narrow).all() or not np.isfinite(
            covariances).all():
        return narrow
    return covariances.astype(wide, copy=False)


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
    The settings a selection method may read: NMS threshold, merge iteration cap, kernels.

    ``nms_distance`` is one distance in metres, or one per agent (N,). ``merge_kernels``
    names the passes of merge and aggregate (:func:`merge_passes`).
    """

    nms_distance: object = 2.5
    merge_max_iterations: int = 10
    merge_kernels: str = NUMPY_KERNELS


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
    finals = final_points(positions)
    kept = nms_indices(positions, probabilities, num_modes, settings.nms_distance, finals)
    return _clustered('merge', positions, probabilities, covariances, kept, settings,
                      should_stop, finals, plain_means=False)


def aggregate_selection(positions, probabilities, covariances, num_modes: int,
                        settings: SelectionSettings, should_stop=None) -> Selection:
    """
    Aggregate as MultiPath++ and Wayformer do: coverage seeds, then plain K-means.

    Seeds: greedily the modes covering the most probability mass within
    ``settings.nms_distance`` (:func:`.merge_kernels.coverage_seeds`). Then hard K-means
    on final points whose centres are the members' plain means, empty clusters
    refilled by splitting the largest; the merged weight is the members' mass, and the
    covariances are moment-matched with the same plain weights. Anytime as merge.
    """
    finals = final_points(positions)
    weights = normalize_probabilities(np.asarray(probabilities, dtype=np.float64))
    kept = merge_passes(settings.merge_kernels).coverage_seeds(
        finals[0], finals[1], weights, num_modes, settings.nms_distance)
    return _clustered('aggregate', positions, probabilities, covariances, kept, settings,
                      should_stop, finals, plain_means=True)


def _clustered(method, positions, probabilities, covariances, kept, settings,
               should_stop, finals, plain_means) -> Selection:
    """Run :func:`merge_modes` from the seeds ``kept``; sort and renormalise the result."""
    stop = None if should_stop is None else _StopRecorder(should_stop)
    out_positions, out_weights, out_covariances, assignment, iterations = merge_modes(
        positions, normalize_probabilities(probabilities), covariances, kept,
        settings.merge_max_iterations, stop, finals, plain_means, settings.merge_kernels)
    # Sort the merged modes by probability and renormalise over them.
    order = order_by_probability(out_weights)
    out_weights = normalize_probabilities(_gather(out_weights, order))
    if assignment is not None:
        rank = np.argsort(order, axis=1)
        assignment = _gather(rank, assignment)
    return Selection(
        method=method,
        positions=_gather(out_positions, order).astype(positions.dtype, copy=False),
        probabilities=out_weights,
        covariances=None if out_covariances is None else _gather(out_covariances, order),
        source_indices=_gather(kept, order),
        assignment=assignment,
        iterations=iterations,
        stopped=stop is not None and stop.stopped,
    )

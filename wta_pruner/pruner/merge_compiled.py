"""
The numba kernels of merging and aggregation: :mod:`.merge_kernels`' passes, compiled.

Chosen explicitly, never by what else a process has loaded: ``merge_kernels:=compiled``
(the node's parameter, read at configure time; :func:`.selection.merge_passes`). The
numpy passes miss the speed target by some 3x at N = K = 64, T = 80 (docs/performance.md),
and these cost numba's ~110 MB resident. Each is one loop over agents (one thread), with
the numpy version's rules: ties to the lower centre, NaN distances never nearest (a
strict comparison), the same refills of empty clusters, a centre's final point summed in
the modes' order; ``test/test_selection.py`` holds both to a plain-loop reference: the
same assignments, centres and iteration counts bit for bit, the moments to rounding (they
decide nothing and may reassociate their sums). Cached on disk (:mod:`.kernel_cache`).
No ROS.
"""

import math
import threading

import numba
import numpy as np

from wta_pruner.pruner.kernel_cache import configure_kernel_cache, frozen
from wta_pruner.pruner.merge_kernels import mass_units, RHO_LIMIT, SIGMA_FLOOR

configure_kernel_cache()  # before the kernels: a cache numba can write (read-only installs)
# Reassociation and fused multiply-adds; no-NaN/no-inf are not assumed.
_FAST = {'reassoc', 'contract', 'nsz', 'arcp'}


@numba.njit(cache=True, nogil=True)
def kmeans_step(final_x, final_y, weights, centres, assignment, active,
                first, split=False):  # pragma: no cover (compiled)
    """
    Compiled :func:`.merge_kernels.kmeans_step`: its arguments, its results bit for bit.

    ``split``: aggregation's refill (:func:`.merge_kernels.refill_split`).
    """
    num_agents, num_input = final_x.shape
    num_clusters = centres.shape[1]
    counts = np.empty(num_clusters, dtype=np.int64)
    new = np.empty(num_input, dtype=np.int64)
    own = np.empty(num_input, dtype=np.float64)
    mass = np.empty(num_clusters, dtype=np.float64)
    sum_x = np.empty(num_clusters, dtype=np.float64)
    sum_y = np.empty(num_clusters, dtype=np.float64)
    changed_agents = 0
    for n in range(num_agents):
        if not active[n]:
            continue
        counts[:] = 0
        for k in range(num_input):
            nearest = 0
            nearest_squared = np.inf
            for m in range(num_clusters):
                dx = final_x[n, k] - centres[n, m, 0]
                dy = final_y[n, k] - centres[n, m, 1]
                squared = dx * dx + dy * dy
                if squared < nearest_squared:  # strict: ties stay with the lower centre
                    nearest_squared = squared
                    nearest = m
            new[k] = nearest
            own[k] = nearest_squared
            counts[nearest] += 1
        # Merging: an empty cluster takes the mode farthest from its own centre among
        # the modes of clusters with more than one member (ties to the lowest index), so
        # refilling one cluster never empties another. Aggregation (split): it takes the
        # first half of the members of the largest cluster (the lowest of equals).
        for m in range(num_clusters):
            if counts[m] > 0:
                continue
            if split:
                largest = 0
                for other in range(num_clusters):
                    if counts[other] > counts[largest]:
                        largest = other
                half = counts[largest] // 2
                moved = 0
                for k in range(num_input):
                    if moved == half:
                        break
                    if new[k] == largest:
                        new[k] = m
                        moved += 1
                counts[largest] -= half
                counts[m] = half
                continue
            mover = -1
            for k in range(num_input):
                if counts[new[k]] > 1 and (mover < 0 or own[k] > own[mover]):
                    mover = k
            if mover < 0:  # fewer modes than clusters (K < M): nothing to move
                continue
            counts[new[mover]] -= 1
            counts[m] = 1
            new[mover] = m
            own[mover] = 0.0
        if not first:
            changed = False
            for k in range(num_input):
                if new[k] != assignment[n, k]:
                    changed = True
                    break
            if not changed:
                active[n] = False
                continue
        changed_agents += 1
        mass[:] = 0.0
        sum_x[:] = 0.0
        sum_y[:] = 0.0
        for k in range(num_input):
            m = new[k]
            assignment[n, k] = m
            weight = weights[n, k]
            mass[m] += weight
            sum_x[m] += weight * final_x[n, k]
            sum_y[m] += weight * final_y[n, k]
        for m in range(num_clusters):
            if mass[m] > 0.0:
                centres[n, m, 0] = sum_x[m] / mass[m]
                centres[n, m, 1] = sum_y[m] / mass[m]
            elif counts[m] > 0:  # massless: the members' plain mean
                x = 0.0
                y = 0.0
                for k in range(num_input):
                    if new[k] == m:
                        x += final_x[n, k]
                        y += final_y[n, k]
                centres[n, m, 0] = x / counts[m]
                centres[n, m, 1] = y / counts[m]
    return changed_agents


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def merged_moments(positions, covariances, weights, assignment, centres, masses,
                   merged, mass_weights):  # pragma: no cover (compiled)
    """
    Compiled :func:`.merge_kernels.merged_moments`: its results to rounding.

    ``mass_weights`` is always an array here (``weights`` for merging's masses).
    """
    num_agents, num_input, num_steps = positions.shape[0], positions.shape[1], \
        positions.shape[2]
    num_clusters = centres.shape[1]
    has_covariances = covariances.shape[0] > 0
    # Each mode as one contiguous row, x y x y ... and sx sy rho sx sy rho ...: every
    # loop below then runs over consecutive elements (vectorised), the cross terms as
    # products of neighbours, read at every 2nd or 3rd element.
    num_points, num_entries = 2 * num_steps, 3 * num_steps
    points = positions.reshape(num_agents, num_input, num_points)
    entries = covariances.reshape(covariances.shape[0], covariances.shape[1],
                                  covariances.shape[2] * 3)
    counts = np.empty(num_clusters, dtype=np.int64)
    averaged = np.empty(num_clusters, dtype=np.float64)
    member = np.empty(num_input, dtype=np.float64)
    centre = np.empty((num_clusters, num_points), dtype=np.float64)
    spread = np.empty((num_clusters, num_points), dtype=np.float64)  # d_x^2, d_y^2
    cross = np.empty((num_clusters, num_points), dtype=np.float64)  # d_x d_y at 2t
    variance = np.empty((num_clusters, num_entries), dtype=np.float64)  # sx^2, sy^2
    covariance = np.empty((num_clusters, num_entries), dtype=np.float64)  # rho sx sy at 3t
    offset = np.empty(num_points, dtype=np.float64)
    floor = SIGMA_FLOOR * SIGMA_FLOOR
    for n in range(num_agents):
        counts[:] = 0
        averaged[:] = 0.0
        for m in range(num_clusters):
            masses[n, m] = 0.0
        for k in range(num_input):
            counts[assignment[n, k]] += 1
            averaged[assignment[n, k]] += weights[n, k]
            masses[n, assignment[n, k]] += mass_weights[n, k]
        for k in range(num_input):
            m = assignment[n, k]
            member[k] = (weights[n, k] / averaged[m] if averaged[m] > 0.0
                         else 1.0 / counts[m])
        centre[:] = 0.0
        for k in range(num_input):
            w = member[k]
            row = centre[assignment[n, k]]
            point = points[n, k]
            for j in range(num_points):
                row[j] += w * point[j]
        for m in range(num_clusters):
            for t in range(num_steps):
                centres[n, m, t, 0] = centre[m, 2 * t]
                centres[n, m, t, 1] = centre[m, 2 * t + 1]
        if not has_covariances:
            continue
        spread[:] = 0.0
        cross[:] = 0.0
        variance[:] = 0.0
        covariance[:] = 0.0
        for k in range(num_input):
            m = assignment[n, k]
            w = member[k]
            point = points[n, k]
            own = centre[m]
            for j in range(num_points):
                offset[j] = point[j] - own[j]
            row = spread[m]
            for j in range(num_points):
                row[j] += w * (offset[j] * offset[j])
            row = cross[m]
            for j in range(num_points - 1):
                row[j] += w * (offset[j] * offset[j + 1])
            entry = entries[n, k]
            row = variance[m]
            for j in range(num_entries):
                value = np.float64(entry[j])
                row[j] += w * (value * value)
            row = covariance[m]
            for j in range(num_entries - 2):
                row[j] += w * (np.float64(entry[j]) * entry[j + 1] * entry[j + 2])
        for m in range(num_clusters):
            for t in range(num_steps):
                sigma_x = math.sqrt(max(variance[m, 3 * t] + spread[m, 2 * t], floor))
                sigma_y = math.sqrt(max(variance[m, 3 * t + 1] + spread[m, 2 * t + 1],
                                        floor))
                scale = sigma_x * sigma_y
                rho = ((covariance[m, 3 * t] + cross[m, 2 * t]) / scale if scale > 0.0
                       else 0.0)
                merged[n, m, t, 0] = sigma_x
                merged[n, m, t, 1] = sigma_y
                merged[n, m, t, 2] = min(max(rho, -RHO_LIMIT), RHO_LIMIT)


@numba.njit(cache=True, nogil=True)
def _coverage_seeds(final_x, final_y, units, num_modes,
                    squared_threshold):  # pragma: no cover (compiled)
    # Integer masses: kept up to date by subtraction, exactly the fresh sums.
    num_agents, num_input = units.shape
    picks = np.empty((num_agents, num_modes), dtype=np.int64)
    # int64, not bool: the masses are then branch-free sums of near * units.
    near = np.empty((num_input, num_input), dtype=np.int64)
    mass = np.empty(num_input, dtype=np.int64)
    uncovered = np.empty(num_input, dtype=np.bool_)
    picked = np.empty(num_input, dtype=np.bool_)
    for n in range(num_agents):
        limit = squared_threshold[n]
        for k in range(num_input):
            x = final_x[n, k]
            y = final_y[n, k]
            for j in range(num_input):
                dx = x - final_x[n, j]
                dy = y - final_y[n, j]
                near[k, j] = (dx * dx + dy * dy < limit) | (j == k)
        for k in range(num_input):
            total = 0
            for j in range(num_input):
                total += near[k, j] * units[n, j]
            mass[k] = total
        uncovered[:] = True
        picked[:] = False
        for slot in range(num_modes):
            choice = -1
            for k in range(num_input):
                if uncovered[k] and (choice < 0 or mass[k] > mass[choice]):
                    choice = k  # strict: ties to the lower index
            if choice < 0:  # everything covered: the most probable unpicked mode
                for k in range(num_input):
                    if not picked[k] and (choice < 0 or units[n, k] > units[n, choice]):
                        choice = k
            picks[n, slot] = choice
            picked[choice] = True
            for j in range(num_input):
                if uncovered[j] and near[choice, j]:
                    uncovered[j] = False
                    unit = units[n, j]
                    # near is symmetric ((a - b)^2 == (b - a)^2 exactly): row j is
                    # column j, read contiguously.
                    for k in range(num_input):
                        mass[k] -= near[j, k] * unit
    return picks


def coverage_seeds(final_x, final_y, weights, num_modes, distance_threshold):
    """Compiled :func:`.merge_kernels.coverage_seeds`: its arguments, its seeds exactly."""
    threshold = np.asarray(distance_threshold, dtype=np.float64)
    squared = np.broadcast_to(threshold * threshold, (weights.shape[0],)).copy()
    return _coverage_seeds(np.ascontiguousarray(final_x), np.ascontiguousarray(final_y),
                           mass_units(weights), int(num_modes), squared)


_warmed = []  # true once compile_kernels has run in this process
_warm_lock = threading.Lock()


def compile_kernels() -> None:
    """
    Compile both kernels (or load them from numba's cache) for float32 and float64 input.

    Once a process; later calls return at once. The node calls this when it configures
    ``merge_kernels:=compiled``, so that no message pays for compiling. Thread-safe.
    """
    if _warmed:
        return
    with _warm_lock:
        if not _warmed:
            _warm_up()
            _warmed.append(True)


def _warm_up() -> None:
    for dtype in (np.float32, np.float64):
        positions = np.zeros((1, 2, 1, 2), dtype=dtype)
        positions[0, 1] = 1.0
        weights = np.full((1, 2), 0.5)
        centres = np.zeros((1, 1, 2))
        assignment = np.zeros((1, 2), dtype=np.int64)
        coverage_seeds(np.zeros((1, 2)), np.zeros((1, 2)), weights, 1, 1.0)
        for split in (False, True):
            kmeans_step(positions[:, :, -1, 0].astype(np.float64),
                        positions[:, :, -1, 1].astype(np.float64), weights, centres,
                        assignment, np.ones(1, dtype=bool), True, split)
        covariances = np.full((1, 2, 1, 3), 0.5, dtype=dtype)
        # Inputs read-only, as merge_modes passes them (frozen): one type per dtype.
        merged_moments(frozen(positions), frozen(covariances), weights, assignment,
                       np.empty((1, 1, 1, 2)), np.empty((1, 1)), np.empty((1, 1, 1, 3)),
                       weights)

"""
The numba kernels of merging: the same two passes as :mod:`.merge_kernels`, compiled.

Used instead of the numpy ones once numba is loaded for rescoring anyway
(:func:`.selection.use_compiled_merging`, which the EM head's kernels call): a node
with a head merges in about half the time, and a node without one loads no compiler.
Each is one loop over agents (one thread), with the numpy version's rules: ties to the
lower centre, NaN distances never nearest (a strict comparison), the same refill of
empty clusters, a centre's sums in the modes' order; ``test/test_selection.py`` checks
that both give the same assignments, centres and iteration counts bit for bit, and the
moments to rounding. The moments, which decide nothing, may reassociate their sums.
Cached on disk (:mod:`.kernel_cache`). No ROS.
"""

import math

import numba
import numpy as np

from wta_pruner.pruner.kernel_cache import configure_kernel_cache, frozen
from wta_pruner.pruner.merge_kernels import RHO_LIMIT, SIGMA_FLOOR

configure_kernel_cache()  # before the kernels: a cache numba can write (read-only installs)
# Reassociation and fused multiply-adds; no-NaN/no-inf are not assumed.
_FAST = {'reassoc', 'contract', 'nsz', 'arcp'}


@numba.njit(cache=True, nogil=True)
def kmeans_step(final_x, final_y, weights, centres, assignment, active,
                first):  # pragma: no cover (compiled)
    """Compiled :func:`.merge_kernels.kmeans_step`: its arguments, its results bit for bit."""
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
        # An empty cluster takes the mode farthest from its own centre among the modes
        # of clusters with more than one member (ties to the lowest index), so refilling
        # one cluster never empties another.
        for m in range(num_clusters):
            if counts[m] > 0:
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
                   merged):  # pragma: no cover (compiled)
    """Compiled :func:`.merge_kernels.merged_moments`: its arguments, its results to rounding."""
    num_agents, num_input, num_steps = positions.shape[0], positions.shape[1], \
        positions.shape[2]
    num_clusters = centres.shape[1]
    has_covariances = covariances.shape[0] > 0
    counts = np.empty(num_clusters, dtype=np.int64)
    member = np.empty(num_input, dtype=np.float64)
    moment_xx = np.empty((num_clusters, num_steps), dtype=np.float64)
    moment_yy = np.empty((num_clusters, num_steps), dtype=np.float64)
    moment_xy = np.empty((num_clusters, num_steps), dtype=np.float64)
    floor = SIGMA_FLOOR * SIGMA_FLOOR
    for n in range(num_agents):
        counts[:] = 0
        for m in range(num_clusters):
            masses[n, m] = 0.0
        for k in range(num_input):
            counts[assignment[n, k]] += 1
            masses[n, assignment[n, k]] += weights[n, k]
        for k in range(num_input):
            m = assignment[n, k]
            member[k] = (weights[n, k] / masses[n, m] if masses[n, m] > 0.0
                         else 1.0 / counts[m])
        centres[n] = 0.0
        for k in range(num_input):
            m = assignment[n, k]
            w = member[k]
            for t in range(num_steps):
                centres[n, m, t, 0] += w * positions[n, k, t, 0]
                centres[n, m, t, 1] += w * positions[n, k, t, 1]
        if not has_covariances:
            continue
        moment_xx[:] = 0.0
        moment_yy[:] = 0.0
        moment_xy[:] = 0.0
        for k in range(num_input):
            m = assignment[n, k]
            w = member[k]
            xx = moment_xx[m]
            yy = moment_yy[m]
            xy = moment_xy[m]
            centre = centres[n, m]
            mode = positions[n, k]
            sigma = covariances[n, k]
            for t in range(num_steps):
                sigma_x = np.float64(sigma[t, 0])
                sigma_y = np.float64(sigma[t, 1])
                dx = mode[t, 0] - centre[t, 0]
                dy = mode[t, 1] - centre[t, 1]
                xx[t] += w * (sigma_x * sigma_x + dx * dx)
                yy[t] += w * (sigma_y * sigma_y + dy * dy)
                xy[t] += w * (sigma[t, 2] * sigma_x * sigma_y + dx * dy)
        for m in range(num_clusters):
            for t in range(num_steps):
                sigma_x = math.sqrt(max(moment_xx[m, t], floor))
                sigma_y = math.sqrt(max(moment_yy[m, t], floor))
                scale = sigma_x * sigma_y
                rho = moment_xy[m, t] / scale if scale > 0.0 else 0.0
                merged[n, m, t, 0] = sigma_x
                merged[n, m, t, 1] = sigma_y
                merged[n, m, t, 2] = min(max(rho, -RHO_LIMIT), RHO_LIMIT)


def compile_kernels() -> None:
    """
    Compile both kernels (or load them from numba's cache) for float32 and float64 input.

    The node calls this when it starts, so that no message pays for compiling.
    """
    for dtype in (np.float32, np.float64):
        positions = np.zeros((1, 2, 1, 2), dtype=dtype)
        positions[0, 1] = 1.0
        weights = np.full((1, 2), 0.5)
        centres = np.zeros((1, 1, 2))
        assignment = np.zeros((1, 2), dtype=np.int64)
        kmeans_step(positions[:, :, -1, 0].astype(np.float64),
                    positions[:, :, -1, 1].astype(np.float64), weights, centres, assignment,
                    np.ones(1, dtype=bool), True)
        covariances = np.full((1, 2, 1, 3), 0.5, dtype=dtype)
        for read in (lambda array: array, frozen):  # writable, and read-only (decoded)
            for given in (read(covariances), np.zeros((0, 1, 1, 3), dtype=dtype)):
                merged_moments(read(positions), given, weights, assignment,
                               np.empty((1, 1, 1, 2)), np.empty((1, 1)),
                               np.empty((1, 1, 1, 3)))

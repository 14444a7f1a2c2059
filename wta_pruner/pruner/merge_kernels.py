"""
The two passes of probability-weighted merging (:func:`.selection.merge_modes`), in numpy.

Both run over all agents at once, with no Python loop over agents or input modes:

- :func:`kmeans_step`: one K-means iteration on final points: assign every mode to the
  nearest centre (ties to the lower centre), refill empty clusters (the scikit-learn
  relocation rule), and move the centres to their members' weighted mean final point.
- :func:`merged_moments`: the merged trajectories and their moment-matched covariances
  for the final assignment (the centres, then the spread about them with the
  covariances), in float64.

Assignments follow exact comparisons of float64 distances, ties to the lower centre, and
a centre's weighted sums are accumulated in the modes' order (``np.bincount``): the
iterations give the same assignments, bit for bit, as the compiled loops these replaced.
numpy, not numba: the node without an EM head loads no compiler (some 110 MB resident,
docs/performance.md). Once numba is loaded for rescoring anyway, merging switches to the
same passes compiled (:mod:`.merge_compiled`,
:func:`.selection.use_compiled_merging`). No ROS.
"""

import numpy as np

# Bounds of a merged covariance (sigma > 0, -1 < rho < 1 in float32, as inputs must be).
SIGMA_FLOOR = 1e-18  # metres; its square is still a normal float32
RHO_LIMIT = 1.0 - 1e-6  # the largest |rho| published, < 1 in float32


def _cluster_sums(cells: np.ndarray, values, num_cells: int) -> np.ndarray:
    """Return the sums of ``values`` per flat (agent, cluster) cell, in the modes' order."""
    return np.bincount(cells.ravel(), None if values is None else values.ravel(),
                       minlength=num_cells)


def _member_sums(share: np.ndarray, assignment: np.ndarray, member: np.ndarray,
                 term: np.ndarray) -> np.ndarray:
    """
    Return each cluster's weighted sum of ``term`` (N, K, T) over its members: (N, M, T).

    One product of the (N, M, K) member weights ``share`` with the terms, by einsum's
    own loops rather than BLAS, whose order of summation (and so the last bit) depends
    on its threads: a run gives the same bytes on one thread or on several. Where a term
    is not finite (a float64 sigma of 1e200 squares to inf), that agent's sums again
    over its members alone, since the product's 0 * inf would spoil the other clusters.
    """
    sums = np.einsum('nmk,nkt->nmt', share, term)
    spoiled = np.flatnonzero(~np.isfinite(sums).all(axis=(1, 2)))
    if spoiled.size:
        num_clusters, num_steps = share.shape[1], term.shape[2]
        cells = assignment[spoiled] + (np.arange(spoiled.size) * num_clusters)[:, None]
        steps = (cells[:, :, None] * num_steps + np.arange(num_steps)).ravel()
        sums[spoiled] = np.bincount(
            steps, (member[spoiled, :, None] * term[spoiled]).ravel(),
            minlength=spoiled.size * num_clusters * num_steps).reshape(
                spoiled.size, num_clusters, num_steps)
    return sums


def _refill_empty(new: np.ndarray, own: np.ndarray, counts: np.ndarray) -> None:
    """
    Give every empty cluster a mode, in place: the scikit-learn relocation rule.

    An empty cluster takes the mode farthest from its own centre among the modes of
    clusters with more than one member (first of equals), so refilling one cluster never
    empties another; clusters are refilled in order. With fewer modes than clusters
    (K < M: the methods never merge those) the ones left empty keep their centres.
    Loops over the clusters that are empty in some agent, never over agents or modes.
    """
    for cluster in np.flatnonzero((counts == 0).any(axis=0)):
        agents = np.flatnonzero(counts[:, cluster] == 0)
        members = new[agents]
        donors = np.take_along_axis(counts[agents], members, axis=1) > 1
        can_move = donors.any(axis=1)
        agents, members, donors = agents[can_move], members[can_move], donors[can_move]
        if agents.size == 0:
            continue
        mover = np.where(donors, own[agents], -np.inf).argmax(axis=1)
        counts[agents, members[np.arange(agents.size), mover]] -= 1
        counts[agents, cluster] = 1
        new[agents, mover] = cluster
        own[agents, mover] = 0.0


def kmeans_step(final_x, final_y, weights, centres, assignment, active, first) -> int:
    """
    Run one iteration for every ``active`` agent; return how many agents changed.

    ``final_x``, ``final_y``, ``weights`` (N, K) float64 (weights normalised);
    ``centres`` (N, M, 2) float64 and ``assignment`` (N, K) int64 are updated in place
    for the agents whose assignment changed (all active ones on the ``first``
    iteration); an agent whose assignment did not change is at a fixed point and is
    marked inactive. A cluster whose members all have zero weight averages them
    uniformly. With K >= M no cluster stays empty; with fewer modes than clusters
    (which the methods never merge) the empty ones keep their centres.
    """
    rows = np.flatnonzero(active)
    if rows.size == 0:
        return 0
    num_clusters = centres.shape[1]
    x, y = final_x[rows], final_y[rows]
    dx = x[:, :, None] - centres[rows, None, :, 0]
    dy = y[:, :, None] - centres[rows, None, :, 1]
    squared = dx * dx + dy * dy  # (n, K, M), as exact as the scalar sum
    unknown = np.isnan(squared)
    if unknown.any():  # never nearest, as a strict comparison skips NaN
        squared[unknown] = np.inf
    new = squared.argmin(axis=2)  # first of equals: ties stay with the lower centre
    own = np.take_along_axis(squared, new[:, :, None], axis=2)[:, :, 0]
    base = (np.arange(rows.size) * num_clusters)[:, None]
    counts = _cluster_sums(new + base, None, rows.size * num_clusters).reshape(
        rows.size, num_clusters)
    if (counts == 0).any():
        _refill_empty(new, own, counts)
    if not first:
        moved = (new != assignment[rows]).any(axis=1)
        active[rows[~moved]] = False
        rows, new, x, y, counts = rows[moved], new[moved], x[moved], y[moved], counts[moved]
        if rows.size == 0:
            return 0
        base = (np.arange(rows.size) * num_clusters)[:, None]
    assignment[rows] = new
    cells, size = new + base, rows.size * num_clusters
    weight = weights[rows]
    mass = _cluster_sums(cells, weight, size).reshape(counts.shape)
    sum_x = _cluster_sums(cells, weight * x, size).reshape(counts.shape)
    sum_y = _cluster_sums(cells, weight * y, size).reshape(counts.shape)
    heavy = mass > 0.0
    massless = ~heavy & (counts > 0)  # members of zero weight: their plain mean
    with np.errstate(invalid='ignore', divide='ignore'):
        mean_x = np.where(heavy, sum_x / mass, 0.0)
        mean_y = np.where(heavy, sum_y / mass, 0.0)
        if massless.any():
            plain_x = _cluster_sums(cells, x, size).reshape(counts.shape) / counts
            plain_y = _cluster_sums(cells, y, size).reshape(counts.shape) / counts
            mean_x = np.where(massless, plain_x, mean_x)
            mean_y = np.where(massless, plain_y, mean_y)
    moved_centres = heavy | massless
    old = centres[rows]
    centres[rows, :, 0] = np.where(moved_centres, mean_x, old[:, :, 0])
    centres[rows, :, 1] = np.where(moved_centres, mean_y, old[:, :, 1])
    return int(rows.size)


def merged_moments(positions, covariances, weights, assignment, centres, masses,
                   merged) -> None:
    """
    Fill the merged trajectories, masses and (with covariances) their covariances.

    ``positions`` (N, K, T, 2), ``covariances`` (N, K, T, 3) [sigma_x, sigma_y, rho] or
    an empty (0, 1, 1, 3) array, ``weights`` (N, K) normalised, ``assignment`` (N, K)
    with no empty cluster. Out: ``centres`` (N, M, T, 2) float64, ``masses`` (N, M),
    ``merged`` (N, M, T, 3) float64 (untouched without covariances).

    Sigma_m = sum_k w_km (Sigma_k + d_k d_k^T) with d_k = y_k - c_m, per step: the spread
    about the centre itself, not sum w y y^T - c c^T, which cancels far from the origin
    (map coordinates). The result is a valid covariance as the messages
    define it: sigma at least :data:`SIGMA_FLOOR` (a variance can underflow to 0) and
    |rho| at most :data:`RHO_LIMIT` (modes far apart give correlations that round to 1).
    """
    num_agents, num_input = positions.shape[:2]
    num_clusters = centres.shape[1]
    rows = np.arange(num_agents)[:, None]
    cells, size = assignment + rows * num_clusters, num_agents * num_clusters
    counts = _cluster_sums(cells, None, size).reshape(num_agents, num_clusters)
    masses[:] = _cluster_sums(cells, weights, size).reshape(num_agents, num_clusters)
    mass = np.take_along_axis(masses, assignment, axis=1)
    member = np.where(mass > 0.0, weights / np.where(mass > 0.0, mass, 1.0),
                      1.0 / np.take_along_axis(counts, assignment, axis=1))
    # (N, M, K): each cluster's member weights, so that one matmul sums its members.
    share = np.zeros((num_agents, num_clusters, num_input))
    share[rows, assignment, np.arange(num_input)] = member
    # x and y planes (N, K, T) in float64, then in place: each mode's offset from its
    # own centre, and the moments' terms.
    x = positions[..., 0].astype(np.float64)
    y = positions[..., 1].astype(np.float64)
    centre_x = _member_sums(share, assignment, member, x)
    centre_y = _member_sums(share, assignment, member, y)
    centres[..., 0] = centre_x
    centres[..., 1] = centre_y
    if covariances.shape[0] == 0:
        return
    x -= centre_x[rows, assignment]
    y -= centre_y[rows, assignment]
    sigma_x = covariances[..., 0].astype(np.float64)
    sigma_y = covariances[..., 1].astype(np.float64)
    cross = covariances[..., 2].astype(np.float64)
    cross *= sigma_x
    cross *= sigma_y  # rho sigma_x sigma_y
    cross += x * y
    x *= x
    sigma_x *= sigma_x
    x += sigma_x
    y *= y
    sigma_y *= sigma_y
    y += sigma_y
    moment_xx = _member_sums(share, assignment, member, x)
    moment_yy = _member_sums(share, assignment, member, y)
    moment_xy = _member_sums(share, assignment, member, cross)
    floor = SIGMA_FLOOR * SIGMA_FLOOR
    merged_x = np.sqrt(np.maximum(moment_xx, floor))
    merged_y = np.sqrt(np.maximum(moment_yy, floor))
    scale = merged_x * merged_y
    rho = np.divide(moment_xy, scale, out=np.zeros_like(moment_xy), where=scale > 0.0)
    merged[..., 0] = merged_x
    merged[..., 1] = merged_y
    merged[..., 2] = np.clip(rho, -RHO_LIMIT, RHO_LIMIT)

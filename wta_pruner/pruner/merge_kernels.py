"""
The passes of merging and aggregation (:mod:`.selection`): one implementation, numpy.

All run over all agents at once, with Python loops over the M clusters only, never
over agents, input modes or steps:

- :func:`kmeans_step`: one K-means iteration on final points: assign every mode to the
  nearest centre (ties to the lower centre), refill empty clusters (merging's rule,
  :func:`refill_farthest`, or aggregation's, :func:`refill_split`), and move the
  centres to their members' weighted mean final point.
- :func:`merged_moments`: the merged trajectories and their moment-matched covariances
  for the final assignment (the centres, then the spread about them with the
  covariances), in float64.
- :func:`coverage_seeds`: aggregation's seeds, greedily by the probability mass each
  mode covers.

Fixed order of summation, whatever the threads: a centre's final point is summed in
the modes' order (``np.bincount``), so the iterations' assignments and centres are those
of a plain loop bit for bit; the whole-path sums are ``np.einsum`` products without
``optimize`` (numpy's own loops, never BLAS, whose order follows its thread count).
No numba (a node without an EM head loads no compiler), no ROS.
"""

import numpy as np

# Bounds of a merged covariance (sigma > 0, -1 < rho < 1 in float32, as inputs must be).
SIGMA_FLOOR = 1e-18  # metres; its square is still a normal float32
RHO_LIMIT = 1.0 - 1e-6  # the largest |rho| published, < 1 in float32

# Agents per block of the whole-path moments: fewer agents add numpy's per-call cost,
# more leave the cache (at K = 64, T = 80 on a 2-core EPYC: 8 agents 7.2 ms, 16 6.7 ms,
# 32 7.1 ms for 64 agents).
BLOCK_AGENTS = 16


def _cluster_sums(cells: np.ndarray, values, num_cells: int) -> np.ndarray:
    """Return the sums of ``values`` per flat (agent, cluster) cell, in the modes' order."""
    return np.bincount(cells.ravel(), None if values is None else values.ravel(),
                       minlength=num_cells)


def _member_sums(share: np.ndarray, assignment: np.ndarray, member: np.ndarray,
                 planes: np.ndarray) -> np.ndarray:
    """
    Return each cluster's weighted sum of ``planes`` (J, N, K, T) over its members.

    The result is (J, N, M, T). One product of the (N, M, K) member weights ``share``
    with the planes by einsum's own loops (``optimize`` off: no BLAS, whose order of
    summation, and so the last bit, depends on its threads). Where a term is not
    finite (a float64 sigma of 1e200 squares to inf), that agent sums again over its
    members alone, in the modes' order, since the product's 0 * inf would spoil its
    other clusters.
    """
    sums = np.einsum('nmk,jnkt->jnmt', share, planes, optimize=False)
    spoiled = np.flatnonzero(~np.isfinite(sums).all(axis=(0, 2, 3)))
    if spoiled.size:  # all spoiled agents at once, a plane at a time
        num_clusters, num_steps = share.shape[1], planes.shape[3]
        cells = assignment[spoiled] + (np.arange(spoiled.size) * num_clusters)[:, None]
        steps = (cells[:, :, None] * num_steps + np.arange(num_steps)).ravel()
        for plane in range(planes.shape[0]):
            sums[plane, spoiled] = np.bincount(
                steps, (member[spoiled, :, None] * planes[plane, spoiled]).ravel(),
                minlength=spoiled.size * num_clusters * num_steps).reshape(
                    spoiled.size, num_clusters, num_steps)
    return sums


def nearest_centres(x: np.ndarray, y: np.ndarray, centre_x: np.ndarray,
                    centre_y: np.ndarray) -> tuple:
    """
    Return every mode's nearest centre (n, K) and its squared distance (n, K).

    ``x``, ``y`` (n, K) and ``centre_x``, ``centre_y`` (n, M) float64. Squared distances
    are ``dx * dx + dy * dy``; a strict comparison keeps ties with the lower centre and
    never takes a NaN distance (a mode with no finite distance goes to centre 0 at inf).
    """
    best = np.full(x.shape, np.inf)
    nearest = np.zeros(x.shape, dtype=np.int64)
    squared, other = np.empty_like(best), np.empty_like(best)
    closer = np.empty(x.shape, dtype=bool)
    for cluster in range(centre_x.shape[1]):
        np.subtract(x, centre_x[:, cluster, None], out=squared)
        squared *= squared
        np.subtract(y, centre_y[:, cluster, None], out=other)
        other *= other
        squared += other
        np.less(squared, best, out=closer)
        np.copyto(best, squared, where=closer)
        np.putmask(nearest, closer, cluster)
    return nearest, best


def refill_farthest(new: np.ndarray, own: np.ndarray, counts: np.ndarray) -> None:
    """
    Give every empty cluster a mode, in place: the scikit-learn relocation rule.

    An empty cluster takes the mode farthest from its own centre among the modes of
    clusters with more than one member (first of equals), so refilling one cluster never
    empties another; clusters are refilled in order. With fewer modes than clusters
    (K < M: the methods never merge those) the ones left empty keep their centres.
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


def refill_split(new: np.ndarray, own: np.ndarray, counts: np.ndarray) -> None:
    """
    Give every empty cluster modes, in place, by splitting the largest cluster.

    Clusters in order: an empty one takes the first half (rounded down, in the modes'
    order) of the members of the cluster with the most members (the lower cluster of
    equals). A cluster of one member has nothing to give (K < M only).
    """
    for cluster in np.flatnonzero((counts == 0).any(axis=0)):
        agents = np.flatnonzero(counts[:, cluster] == 0)
        largest = counts[agents].argmax(axis=1)
        half = counts[agents, largest] // 2
        keep = half > 0
        agents, largest, half = agents[keep], largest[keep], half[keep]
        if agents.size == 0:
            continue
        members = new[agents] == largest[:, None]
        moving = members & (np.cumsum(members, axis=1) <= half[:, None])
        rows = new[agents]
        rows[moving] = cluster
        new[agents] = rows
        counts[agents, largest] -= half
        counts[agents, cluster] = half


def kmeans_step(final_x, final_y, weights, centres, assignment, active, first,
                split: bool = False) -> int:
    """
    Run one iteration for every ``active`` agent; return how many agents changed.

    ``final_x``, ``final_y``, ``weights`` (N, K) float64 (weights normalised, or all
    ones for plain means); ``centres`` (N, M, 2) float64 and ``assignment`` (N, K) int64
    are updated in place for the agents whose assignment changed (all active ones on
    the ``first`` iteration); an agent whose assignment did not change is at a fixed
    point and is marked inactive. Empty clusters are refilled by
    :func:`refill_farthest` (merging), or with ``split`` by :func:`refill_split`. A
    cluster whose members all have zero weight averages them uniformly. With K >= M no
    cluster stays empty; with fewer modes than clusters the empty ones keep their
    centres.
    """
    rows = np.flatnonzero(active)
    if rows.size == 0:
        return 0
    num_clusters = centres.shape[1]
    all_rows = rows.size == final_x.shape[0]
    x = final_x if all_rows else final_x[rows]
    y = final_y if all_rows else final_y[rows]
    old = centres if all_rows else centres[rows]
    new, own = nearest_centres(x, y, old[:, :, 0], old[:, :, 1])
    base = (np.arange(rows.size) * num_clusters)[:, None]
    counts = _cluster_sums(new + base, None, rows.size * num_clusters).reshape(
        rows.size, num_clusters)
    if (counts == 0).any():
        (refill_split if split else refill_farthest)(new, own, counts)
    if not first:
        moved = (new != (assignment if all_rows else assignment[rows])).any(axis=1)
        if not moved.all():
            active[rows[~moved]] = False
            rows, new, x, y, counts, old = (rows[moved], new[moved], x[moved], y[moved],
                                            counts[moved], old[moved])
            if rows.size == 0:
                return 0
            base = base[:rows.size]
    assignment[rows] = new
    cells, size = new + base, rows.size * num_clusters
    weight = weights[rows] if rows.size != weights.shape[0] else weights
    mass = _cluster_sums(cells, weight, size).reshape(counts.shape)
    sum_x = _cluster_sums(cells, weight * x, size).reshape(counts.shape)
    sum_y = _cluster_sums(cells, weight * y, size).reshape(counts.shape)
    heavy = mass > 0.0
    massless = ~heavy & (counts > 0)  # members of zero weight: their plain mean
    with np.errstate(invalid='ignore', divide='ignore'):
        mean_x = np.where(heavy, sum_x / mass, old[:, :, 0])
        mean_y = np.where(heavy, sum_y / mass, old[:, :, 1])
        if massless.any():
            plain_x = _cluster_sums(cells, x, size).reshape(counts.shape) / counts
            plain_y = _cluster_sums(cells, y, size).reshape(counts.shape) / counts
            mean_x = np.where(massless, plain_x, mean_x)
            mean_y = np.where(massless, plain_y, mean_y)
    centres[rows, :, 0] = mean_x
    centres[rows, :, 1] = mean_y
    return int(rows.size)


def merged_moments(positions, covariances, weights, assignment, centres, masses,
                   merged, mass_weights) -> None:
    """
    Fill the merged trajectories, masses and (with covariances) their covariances.

    ``positions`` (N, K, T, 2), ``covariances`` (N, K, T, 3) [sigma_x, sigma_y, rho] or
    an empty (0, 1, 1, 3) array, ``weights`` (N, K) normalised (the members' weights of
    the averages), ``assignment`` (N, K) with no empty cluster. Out: ``centres``
    (N, M, T, 2) float64, ``masses`` (N, M): each cluster's sum of ``mass_weights``
    (N, K) (``weights`` for merging), ``merged`` (N, M, T, 3) float64 (untouched
    without covariances). Runs in blocks of :data:`BLOCK_AGENTS` agents, each
    vectorised over its agents, modes and steps.

    Sigma_m = sum_k w_km (Sigma_k + d_k d_k^T) with d_k = y_k - c_m, per step: the spread
    about the centre itself, not sum w y y^T - c c^T, which cancels far from the origin
    (map coordinates). The result is a valid covariance as the messages
    define it: sigma at least :data:`SIGMA_FLOOR` (a variance can underflow to 0) and
    |rho| at most :data:`RHO_LIMIT` (modes far apart give correlations that round to 1).
    """
    num_agents = positions.shape[0]
    for start in range(0, num_agents, BLOCK_AGENTS):
        block = slice(start, start + BLOCK_AGENTS)
        _block_moments(positions[block], covariances[block] if covariances.shape[0] else
                       covariances, weights[block], assignment[block], centres[block],
                       masses[block], merged[block], mass_weights[block])


def _block_moments(positions, covariances, weights, assignment, centres, masses, merged,
                   mass_weights) -> None:
    """:func:`merged_moments` of one block of agents."""
    num_agents, num_input, num_steps = positions.shape[:3]
    num_clusters = centres.shape[1]
    rows = np.arange(num_agents)[:, None]
    cells, size = assignment + rows * num_clusters, num_agents * num_clusters
    counts = _cluster_sums(cells, None, size).reshape(num_agents, num_clusters)
    averaged = _cluster_sums(cells, weights, size).reshape(num_agents, num_clusters)
    masses[:] = _cluster_sums(cells, mass_weights, size).reshape(num_agents, num_clusters)
    mass = averaged[rows, assignment]
    member = np.where(mass > 0.0, weights / np.where(mass > 0.0, mass, 1.0),
                      1.0 / counts[rows, assignment])
    # (N, M, K): each cluster's member weights, so that one product sums its members.
    share = np.zeros((num_agents, num_clusters, num_input))
    share[rows, assignment, np.arange(num_input)] = member
    # Positions as planes (2, N, K, T) float64, x then y: one casting copy, and then
    # every pass below runs on whole contiguous planes (numpy's strided, casting loops
    # and short inner loops cost several times more); one product sums both.
    planes = np.empty((2, num_agents, num_input, num_steps))
    planes[...] = np.moveaxis(positions, 3, 0)
    sums = _member_sums(share, assignment, member, planes)
    centres[:] = np.moveaxis(sums, 0, 3)
    if covariances.shape[0] == 0:
        return
    # In place: each mode's offset from its own centre; then the moments' terms in the
    # covariances' own planes (3, N, K, T), float64.
    planes -= sums[:, rows, assignment]
    dx, dy = planes
    terms = np.empty((3, num_agents, num_input, num_steps))
    terms[...] = np.moveaxis(covariances, 3, 0)
    xx, yy, xy = terms
    xy *= xx
    xy *= yy  # rho sigma_x sigma_y
    xx *= xx
    yy *= yy
    term = np.multiply(dx, dy)
    xy += term
    np.multiply(dx, dx, out=term)
    xx += term
    np.multiply(dy, dy, out=term)
    yy += term
    moments = np.moveaxis(_member_sums(share, assignment, member, terms), 0, 3)
    floor = SIGMA_FLOOR * SIGMA_FLOOR
    merged_x = np.sqrt(np.maximum(moments[..., 0], floor))
    merged_y = np.sqrt(np.maximum(moments[..., 1], floor))
    scale = merged_x * merged_y
    rho = np.divide(moments[..., 2], scale, out=np.zeros_like(scale), where=scale > 0.0)
    merged[..., 0] = merged_x
    merged[..., 1] = merged_y
    merged[..., 2] = np.clip(rho, -RHO_LIMIT, RHO_LIMIT)


# Aggregation's seeds weigh modes in fixed point: units of 2^-52 of an agent's mass.
MASS_UNITS = float(2 ** 52)


def mass_units(weights: np.ndarray) -> np.ndarray:
    """
    Return normalised ``weights`` (N, K) as int64 units of 2^-52: exact sums in any order.

    A covered mass is then the same integer however its sum is ordered (numpy's
    loops, numba's, a plain loop), so equal masses tie exactly and the seeds agree
    everywhere. At most 2^52 per agent: no overflow.
    """
    return np.rint(np.clip(weights, 0.0, 1.0) * MASS_UNITS).astype(np.int64)


def coverage_seeds(final_x: np.ndarray, final_y: np.ndarray, weights: np.ndarray,
                   num_modes: int, distance_threshold) -> np.ndarray:
    """
    Return aggregation's seeds (N, M): greedily, the modes covering the most mass.

    A mode covers the modes whose final points lie strictly closer than
    ``distance_threshold`` (one distance, or one per agent (N,)), itself included. M
    times, among the modes not yet covered, the one whose uncovered neighbours hold
    the most mass (:func:`mass_units` of the normalised ``weights``) is picked, ties to
    the lower index, and it and its neighbours become covered. When every mode is
    covered, the remaining seeds are the most probable modes not yet picked (ties to
    the lower index), so M distinct seeds come out whenever K >= M.
    """
    num_agents, num_input = weights.shape
    threshold = np.asarray(distance_threshold, dtype=np.float64)
    squared_threshold = (threshold * threshold).reshape(-1, 1, 1) if threshold.ndim else (
        float(threshold) ** 2)
    dx = final_x[:, :, None] - final_x[:, None, :]
    dy = final_y[:, :, None] - final_y[:, None, :]
    dx *= dx
    dy *= dy
    dx += dy
    within = dx < squared_threshold  # (N, K, K), symmetric
    within[:, np.arange(num_input), np.arange(num_input)] = True  # itself, at any threshold
    near = within.astype(np.int64)  # einsum of int64 with int64: its fastest loop here
    units = mass_units(weights)
    agents = np.arange(num_agents)
    uncovered = np.ones((num_agents, num_input), dtype=bool)
    unpicked = units.copy()  # -1 once picked: where the fallback looks
    picks = np.empty((num_agents, num_modes), dtype=np.int64)
    free = np.empty_like(units)
    for slot in range(num_modes):
        np.multiply(units, uncovered, out=free)
        covered = np.einsum('nkj,nj->nk', near, free, optimize=False)  # exact integers
        covered[~uncovered] = -1
        choice = covered.argmax(axis=1)
        exhausted = ~uncovered.any(axis=1)
        if exhausted.any():
            choice = np.where(exhausted, unpicked.argmax(axis=1), choice)
        picks[:, slot] = choice
        uncovered &= ~within[agents, choice]
        uncovered[agents, choice] = False
        unpicked[agents, choice] = -1
    return picks

"""
Plain-loop references of merging's and aggregation's passes: one agent, Python scalars.

Written from the documented rules (docs/selection.md), not from the kernels: every sum
runs over the modes in their order, one float at a time, so the final-point centres
are exactly what the kernels' ordered sums give, and the whole-path moments agree to
rounding (the kernels may order those sums otherwise; they decide nothing).
"""

import math

MASS_UNITS = 2 ** 52  # the seeds' fixed point, as the method documents it


def nearest(x, y, centres):
    """Each mode's nearest centre (strictly closer wins: ties to the lower), and its d^2."""
    new, own = [], []
    for k in range(len(x)):
        best, choice = math.inf, 0
        for m, (cx, cy) in enumerate(centres):
            dx, dy = x[k] - cx, y[k] - cy
            squared = dx * dx + dy * dy
            if squared < best:  # NaN never wins
                best, choice = squared, m
        new.append(choice)
        own.append(best)
    return new, own


def refill(new, own, num_clusters, split):
    """Refill empty clusters in order: farthest mover (merge) or half the largest (split)."""
    counts = [new.count(m) for m in range(num_clusters)]
    for m in range(num_clusters):
        if counts[m]:
            continue
        if split:
            largest = max(range(num_clusters), key=lambda c: (counts[c], -c))
            half = counts[largest] // 2
            moved = 0
            for k in range(len(new)):
                if moved < half and new[k] == largest:
                    new[k] = m
                    moved += 1
            counts[largest] -= half
            counts[m] = half
            continue
        mover = None
        for k in range(len(new)):
            if counts[new[k]] > 1 and (mover is None or own[k] > own[mover]):
                mover = k
        if mover is None:
            continue
        counts[new[mover]] -= 1
        counts[m] = 1
        new[mover] = m
        own[mover] = 0.0
    return counts


def kmeans(x, y, weights, centres, max_iterations, split=False):
    """Iterate to a fixed point or the cap; return (centres, assignment, iterations)."""
    centres = [list(c) for c in centres]
    assignment, iterations = None, 0
    while iterations < max_iterations:
        new, own = nearest(x, y, centres)
        counts = refill(new, own, len(centres), split)
        if assignment is not None and new == assignment:
            break
        assignment = new
        iterations += 1
        for m in range(len(centres)):
            mass = sx = sy = 0.0
            for k in range(len(x)):
                if new[k] == m:
                    mass += weights[k]
                    sx += weights[k] * x[k]
                    sy += weights[k] * y[k]
            if mass > 0.0:
                centres[m] = [sx / mass, sy / mass]
            elif counts[m]:
                px = py = 0.0
                for k in range(len(x)):
                    if new[k] == m:
                        px += x[k]
                        py += y[k]
                centres[m] = [px / counts[m], py / counts[m]]
    return centres, assignment, iterations


def moments(path, sigmas, weights, assignment, num_clusters):
    """Members' weighted mean path and moment-matched [sigma_x, sigma_y, rho] per step."""
    out = []
    for m in range(num_clusters):
        members = [k for k in range(len(path)) if assignment[k] == m]
        mass = sum(weights[k] for k in members)
        share = {k: weights[k] / mass if mass > 0 else 1.0 / len(members) for k in members}
        centre, cov = [], []
        for t in range(len(path[0])):
            cx = cy = 0.0
            for k in members:
                cx += share[k] * path[k][t][0]
                cy += share[k] * path[k][t][1]
            xx = yy = xy = 0.0
            for k in members:
                dx, dy = path[k][t][0] - cx, path[k][t][1] - cy
                sx, sy, rho = sigmas[k][t]
                xx += share[k] * (sx * sx + dx * dx)
                yy += share[k] * (sy * sy + dy * dy)
                xy += share[k] * (rho * sx * sy + dx * dy)
            sx, sy = math.sqrt(xx), math.sqrt(yy)
            centre.append((cx, cy))
            cov.append((sx, sy, xy / (sx * sy)))
        out.append((centre, cov))
    return out


def coverage_seeds(x, y, weights, num_modes, threshold):
    """Pick aggregation's seeds: most uncovered mass within the threshold, then weight."""
    units = [round(min(max(w, 0.0), 1.0) * MASS_UNITS) for w in weights]
    near = [[(x[k] - x[j]) ** 2 + (y[k] - y[j]) ** 2 < threshold ** 2 or j == k
             for j in range(len(x))] for k in range(len(x))]
    uncovered = [True] * len(x)
    picks = []
    for _ in range(num_modes):
        candidates = [k for k in range(len(x)) if uncovered[k]]
        if candidates:
            masses = {k: sum(units[j] for j in range(len(x)) if uncovered[j] and near[k][j])
                      for k in candidates}
            choice = max(candidates, key=lambda k: (masses[k], -k))
        else:
            choice = max((k for k in range(len(x)) if k not in picks),
                         key=lambda k: (units[k], -k))
        picks.append(choice)
        for j in range(len(x)):
            if near[choice][j] or j == choice:
                uncovered[j] = False
    return picks

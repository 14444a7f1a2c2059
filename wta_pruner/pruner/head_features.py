"""
What the EM head sees of each mode: message-only features, in one compiled pass.

Everything comes from what a forecast message carries, per agent: the modes'
positions and weights, their covariances when present, ``current_pose``, ``agent_type``
and the time step. Columns come in groups (:data:`~.feature_layout.GROUPS`), in this order:

- ``trajectory``: the mode at :data:`TRAJECTORY_SAMPLES` evenly spaced steps (always the
  last) in the agent's frame (``current_pose``), divided by the head's position scale;
- ``weight``: its log-weight centred over the agent's modes, and its rank / K;
- ``density``: per radius r, the weight within r of its final point,
  sum_j K w_j (1 - d_ij^2 / r^2)_+^2 (the biweight kernel: exactly zero beyond r, so
  "within r" means what it says), in units of a uniform mode's weight;
- ``set``: the same sum over the heavier modes only (those ranked before it), and the
  final-point distance d to the nearest heavier mode as d / (d + scale) (1 for the top
  mode): what greedy needs to stop keeping duplicates;
- ``uncertainty``: whether the message has covariances, the log of sigma =
  sqrt(sigma_x sigma_y) at the final step over the scale, and its growth
  log(sigma_T / sigma_1) (zeros without covariances);
- ``motion``: the agent's speed (the weighted mean first step of its modes from
  ``current_pose``, over the time step) as log(1 + m/s), the direction of that velocity
  in the agent's frame (sin, cos: how far the trajectory disagrees with the pose's
  heading), the mode's first and last speeds as log(1 + m/s), and the direction of its
  last step in the agent's frame (sin, cos);
- ``agent_type``: one-hot UNKNOWN, VEHICLE, PEDESTRIAN, CYCLIST (others as UNKNOWN).

The time step of a head is fixed (a head only runs on forecasts with its own, see
:func:`wta_pruner.pruner.em_head.fits`), so it enters as the unit of the speeds rather
than as a column. The kernel is compiled once by numba (cached on disk,
:mod:`.kernel_cache`): one loop over agents, vectorised over modes, with no K x K
temporaries. No ROS.
"""

import functools
import math

import numba
import numpy as np

from wta_pruner.pruner.feature_layout import (group_widths, MOTION_WIDTH, NUM_AGENT_TYPES,
                                              TRAJECTORY_SAMPLES, UNCERTAINTY_WIDTH)
from wta_pruner.pruner.kernel_cache import configure_kernel_cache, frozen
from wta_pruner.pruner.weights import normalize_probabilities

configure_kernel_cache()  # before the kernels: a cache numba can write (read-only installs)

# A zero weight is legal input (a float32 softmax gives it) and its log is -inf; the
# features take log-weights from this floor up, so that centring them stays finite.
LOG_WEIGHT_FLOOR = -69.0  # log(1e-30)


@functools.lru_cache(maxsize=64)
def sample_steps(num_steps: int) -> np.ndarray:
    """Return the step indices the head looks at: evenly spaced, always the last."""
    # Cached (read-only): every rescoring asks, and building it costs as much as 30 us.
    steps = np.unique(np.linspace(0, num_steps - 1, TRAJECTORY_SAMPLES).round().astype(int))
    steps.setflags(write=False)
    return steps


def mode_features(positions: np.ndarray, probabilities: np.ndarray, current: np.ndarray,
                  headings: np.ndarray, radii_m, position_scale: float, step_s: float,
                  covariances=None, agent_types=None) -> np.ndarray:
    """Return the full (N, K, F) float32 features (:func:`features_and_log_weights`)."""
    return features_and_log_weights(positions, probabilities, current, headings, radii_m,
                                    position_scale, step_s, covariances, agent_types)[0]


def features_and_log_weights(positions: np.ndarray, probabilities: np.ndarray,
                             current: np.ndarray, headings: np.ndarray, radii_m,
                             position_scale: float, step_s: float, covariances=None,
                             agent_types=None, bias_column: bool = False) -> tuple:
    """
    Return the full (N, K, F) float32 features of forecasts (N, K, T, 2) (all groups).

    Also the log of the normalised weights (N, K), float64 (-inf for a zero weight), which
    the head's logits start from. ``probabilities`` (N, K) need not be normalised
    (all-zero rows count as uniform); ``current`` (N, 2) and ``headings`` (N,) are the
    agents' poses; ``covariances`` is (N, K, T, 3) [sigma_x, sigma_y, rho] or None;
    ``agent_types`` (N,) or None (UNKNOWN).
    Positions far from the origin (map coordinates) keep their precision: the offsets
    from ``current`` are taken in float64. With ``bias_column`` the features get one more
    column of ones at the end (F + 1), so that a layer's bias rides in its matrix product.
    """
    positions = np.asarray(positions)
    if positions.dtype not in (np.float32, np.float64):
        positions = positions.astype(np.float64)
    num_agents, num_modes, num_steps = positions.shape[:3]
    if covariances is None:
        covariances = np.zeros((0, 1, 1, 3), dtype=positions.dtype)
    else:
        covariances = np.asarray(covariances)
        if covariances.dtype != positions.dtype:
            covariances = covariances.astype(positions.dtype)
    types = (np.zeros(num_agents, dtype=np.int64) if agent_types is None
             else np.array(agent_types, dtype=np.int64).reshape(num_agents))
    weights = normalize_probabilities(probabilities)
    widths = group_widths(len(radii_m))
    out = np.empty((num_agents, num_modes, sum(widths.values()) + bool(bias_column)),
                   dtype=np.float32)
    logs = np.empty((num_agents, num_modes), dtype=np.float64)
    # Inputs read-only (no copy): the one type the kernel is compiled for (frozen);
    # the small arrays copied, writable.
    positions, covariances = (frozen(np.ascontiguousarray(positions)),
                              frozen(np.ascontiguousarray(covariances)))
    _features(positions, np.array(weights, dtype=np.float64, order='C'),
              np.array(current, dtype=np.float64, order='C').reshape(num_agents, 2),
              np.array(headings, dtype=np.float64, order='C').reshape(num_agents),
              covariances, types, sample_steps(num_steps),
              np.array([1.0 / (r * r) for r in radii_m], dtype=np.float32),
              float(position_scale), float(step_s), out, logs)
    return out, logs


def compile_kernels() -> None:
    """
    Compile the kernels (or load them from numba's cache): features, the MLP's last layer.

    The node calls this when it starts, so that neither a message nor a head swap pays for
    compiling (a few seconds the first time, then some 20 ms to load from the cache).
    """
    for dtype in (np.float32, np.float64):
        positions = np.zeros((1, 2, 2, 2), dtype=dtype)
        covariances = np.ones((1, 2, 2, 3), dtype=dtype) * 0.5
        for given in (covariances, None):  # both read-only in the kernel (frozen)
            features = mode_features(positions, np.ones((1, 2)), np.zeros((1, 2)),
                                     np.zeros(1), (1.0,), 1.0, 0.1, given)
    mlp_corrections(features, np.zeros((features.shape[-1], 1), dtype=np.float32),
                    np.zeros(1, dtype=np.float32), 0.0)


# Reassociation lets the sums over modes vectorise; no-NaN/no-inf are not assumed.
_FAST = {'reassoc', 'contract', 'nsz', 'arcp'}


@numba.njit(cache=True, nogil=True, inline='always')
def _log_product(a, b):  # pragma: no cover (compiled)
    """Return log(a b) in float64: one logarithm, two where the product over- or underflows."""
    # (numba's float() keeps a float32 a float32: np.float64 widens it.)
    product = np.float64(a) * np.float64(b)
    if 0.0 < product < np.inf:  # always for float32 input
        return math.log(product)
    return math.log(np.float64(a)) + math.log(np.float64(b))


@numba.njit(cache=True, nogil=True, fastmath=_FAST)
def _features(positions, weights, current, headings, covariances, agent_types, steps,
              inverse_squared_radii, scale, step_s, out, logs):  # pragma: no cover (compiled)
    """
    Fill ``out`` (N, K, F) and the log-weights ``logs`` (N, K) (-inf for a zero weight).

    The pairs of modes run in float32, in decreasing-weight order, each pair once, in
    loops over the heavier modes that vectorise. One thread:
    numba's parallel loop over agents made rescoring 5x slower in the bench, its threads
    competing with BLAS's.
    """
    num_agents, num_modes, num_steps = positions.shape[0], positions.shape[1], \
        positions.shape[2]
    num_radii = inverse_squared_radii.shape[0]
    has_covariances = covariances.shape[0] > 0
    weight_column = 2 * TRAJECTORY_SAMPLES
    density_column = weight_column + 2
    set_column = density_column + num_radii
    uncertainty_column = set_column + num_radii + 1
    motion_column = uncertainty_column + UNCERTAINTY_WIDTH
    type_column = motion_column + MOTION_WIDTH
    zero = np.float32(0.0)
    one = np.float32(1.0)
    log_scale = math.log(scale)
    sorted_x = np.empty(num_modes, dtype=np.float32)
    sorted_y = np.empty(num_modes, dtype=np.float32)
    sorted_w = np.empty(num_modes, dtype=np.float32)
    squared = np.empty(num_modes, dtype=np.float32)
    lighter = np.empty((num_radii, num_modes), dtype=np.float32)
    heavier = np.empty((num_radii, num_modes), dtype=np.float32)
    ranks = np.empty(num_modes, dtype=np.int64)
    order = np.empty(num_modes, dtype=np.int64)
    last = num_steps - 1
    for n in range(num_agents):
        cos = math.cos(headings[n])
        sin = math.sin(headings[n])
        cx = current[n, 0]
        cy = current[n, 1]
        kind = agent_types[n] if 0 <= agent_types[n] < NUM_AGENT_TYPES else 0
        # A mode's rank: the modes heavier than it, and those as heavy before it. K^2
        # comparisons, vectorised (int32 counts: twice the lanes), beat sorting 64 values.
        for k in range(num_modes):
            weight = weights[n, k]
            count = np.int32(0)
            for j in range(num_modes):
                count += np.int32((weights[n, j] > weight)
                                  | ((weights[n, j] == weight) & (j < k)))
            ranks[k] = count
            order[count] = k
        velocity_x = 0.0
        velocity_y = 0.0
        floored_sum = 0.0
        for k in range(num_modes):  # in memory order
            i = ranks[k]
            for index in range(TRAJECTORY_SAMPLES):
                if index < steps.shape[0]:
                    dx = positions[n, k, steps[index], 0] - cx
                    dy = positions[n, k, steps[index], 1] - cy
                    out[n, k, 2 * index] = (cos * dx + sin * dy) / scale
                    out[n, k, 2 * index + 1] = (-sin * dx + cos * dy) / scale
                else:  # fewer steps than samples
                    out[n, k, 2 * index] = 0.0
                    out[n, k, 2 * index + 1] = 0.0
            dx = positions[n, k, last, 0] - cx
            dy = positions[n, k, last, 1] - cy
            sorted_x[i] = cos * dx + sin * dy
            sorted_y[i] = -sin * dx + cos * dy
            sorted_w[i] = weights[n, k] * num_modes
            dx = positions[n, k, 0, 0] - cx
            dy = positions[n, k, 0, 1] - cy
            first_x = cos * dx + sin * dy
            first_y = -sin * dx + cos * dy
            velocity_x += weights[n, k] * first_x
            velocity_y += weights[n, k] * first_y
            logs[n, k] = math.log(weights[n, k]) if weights[n, k] > 0.0 else -np.inf
            floored_sum += max(logs[n, k], LOG_WEIGHT_FLOOR)
            out[n, k, weight_column + 1] = i / num_modes
            if num_steps > 1:
                dx = positions[n, k, last, 0] - positions[n, k, last - 1, 0]
                dy = positions[n, k, last, 1] - positions[n, k, last - 1, 1]
                end_x = cos * dx + sin * dy
                end_y = -sin * dx + cos * dy
            else:
                end_x = first_x
                end_y = first_y
            end = math.sqrt(end_x * end_x + end_y * end_y)
            # log(1 + s), not log1p: half the cost, off by at most 1e-16 (the rounding of 1 + s).
            out[n, k, motion_column + 3] = math.log(
                1.0 + math.sqrt(first_x * first_x + first_y * first_y) / step_s)
            out[n, k, motion_column + 4] = math.log(1.0 + end / step_s)
            out[n, k, motion_column + 5] = end_y / end if end > 0 else 0.0
            out[n, k, motion_column + 6] = end_x / end if end > 0 else 1.0
            out[n, k, uncertainty_column] = 1.0 if has_covariances else 0.0
            if has_covariances:
                final_log = 0.5 * _log_product(covariances[n, k, last, 0],
                                               covariances[n, k, last, 1])
                first_log = 0.5 * _log_product(covariances[n, k, 0, 0],
                                               covariances[n, k, 0, 1])
                out[n, k, uncertainty_column + 1] = final_log - log_scale
                out[n, k, uncertainty_column + 2] = final_log - first_log
            else:
                out[n, k, uncertainty_column + 1] = 0.0
                out[n, k, uncertainty_column + 2] = 0.0
            for index in range(NUM_AGENT_TYPES):
                out[n, k, type_column + index] = 1.0 if index == kind else 0.0
            for column in range(type_column + NUM_AGENT_TYPES, out.shape[2]):
                out[n, k, column] = 1.0  # the bias column, when asked for
        speed = math.sqrt(velocity_x * velocity_x + velocity_y * velocity_y)
        offset_sin = velocity_y / speed if speed > 0 else 0.0
        offset_cos = velocity_x / speed if speed > 0 else 1.0
        speed = math.log1p(speed / step_s)
        # The log-weights, floored so that a zero weight stays finite, centred per agent.
        floored_mean = floored_sum / num_modes
        for k in range(num_modes):
            out[n, k, weight_column] = max(logs[n, k], LOG_WEIGHT_FLOOR) - floored_mean
        # Modes in decreasing weight: the heavier modes of the i-th are those before it.
        # Each pair once (j < i): its kernel value adds to i's heavier sum and to j's
        # sum over lighter modes; the density is heavier + own + lighter.
        for r in range(num_radii):
            for j in range(num_modes):
                lighter[r, j] = zero
        for i in range(num_modes):
            k = order[i]
            out[n, k, motion_column] = speed
            out[n, k, motion_column + 1] = offset_sin
            out[n, k, motion_column + 2] = offset_cos
            x = sorted_x[i]
            y = sorted_y[i]
            w_i = sorted_w[i]
            closest = np.float32(np.inf)
            for j in range(i):
                squared[j] = (sorted_x[j] - x) ** 2 + (sorted_y[j] - y) ** 2
            for j in range(i):
                closest = min(closest, squared[j])
            for r in range(num_radii):
                c = inverse_squared_radii[r]
                near_heavier = zero
                for j in range(i):
                    t = one - squared[j] * c
                    t = t if t > zero else zero
                    t = t * t
                    near_heavier += sorted_w[j] * t
                    lighter[r, j] += w_i * t
                heavier[r, i] = near_heavier
                out[n, k, set_column + r] = near_heavier
            if i == 0:
                out[n, k, set_column + num_radii] = 1.0
            else:
                distance = math.sqrt(closest)
                out[n, k, set_column + num_radii] = distance / (distance + scale)
        for i in range(num_modes):
            k = order[i]
            for r in range(num_radii):
                out[n, k, density_column + r] = heavier[r, i] + sorted_w[i] + lighter[r, i]


def mlp_corrections(features: np.ndarray, first_layer: np.ndarray, second_weight: np.ndarray,
                    second_bias: float) -> np.ndarray:
    """
    Return the two-layer MLP's output relu(x W1^T + b1) w2 + b2 per mode (N, K), float32.

    One compiled pass, a row at a time in a fixed order of sums and without fast-math,
    so that a mode's output is the same whatever the batch it comes in (a BLAS product's
    rows are not: its kernels block the rows by their count) and on every CPU (no fused
    multiply-add, no reassociation), and no BLAS thread waits between messages.

    Parameters
    ----------
    features : (N, K, F + 1) array
        The head's features, ending in the column of ones (``bias_column`` of
        :func:`features_and_log_weights`).
    first_layer : (F + 1, H) float32 array
        :func:`~.feature_layout.first_layer_matrix`: the first bias comes with the
        product instead of a pass of its own.
    second_weight : (H,) array
        The last layer's weights.
    second_bias : float
        The last layer's bias.

    Returns
    -------
    (N, K) float32 array
        The torch module's numbers to float32 rounding.

    """
    rows = np.ascontiguousarray(features, dtype=np.float32).reshape(-1, features.shape[-1])
    out = np.empty(rows.shape[0], dtype=np.float32)
    # The weights read-only (a served head's are): one compiled type (frozen).
    _mlp(frozen(rows), frozen(np.ascontiguousarray(first_layer, dtype=np.float32)),
         frozen(np.ascontiguousarray(second_weight, dtype=np.float32).reshape(-1)),
         np.float32(second_bias), out)
    return out.reshape(features.shape[:-1])


@numba.njit(cache=True, nogil=True)  # strict IEEE float32: the same sums on any CPU
def _mlp(rows, first_layer, weight, bias, out):  # pragma: no cover (compiled)
    """Set out_i = sum_h relu(sum_f rows_if first_layer_fh) weight_h + bias, in order."""
    zero = np.float32(0.0)
    units = np.empty(first_layer.shape[1], dtype=np.float32)
    for i in range(rows.shape[0]):
        units[:] = zero
        for f in range(first_layer.shape[0]):
            value = rows[i, f]
            for h in range(first_layer.shape[1]):
                units[h] += value * first_layer[f, h]
        total = zero
        for h in range(first_layer.shape[1]):
            unit = units[h]
            total += (zero if unit <= zero else unit) * weight[h]  # NaN stays NaN
        out[i] = total + bias

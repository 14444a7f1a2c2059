"""
Evaluation of kept modes against the ground truth: the columns of the paper's tables.

The one evaluation module of the workbench: metrics, the WTA diagnostics, the
ground-truth speed and heading the Waymo miss rate needs, bootstrap intervals, rows.

Shapes: ``modes`` (N, M, T, 2), ``probabilities``
(N, M) (any non-negative scale; normalised here over the M kept modes, all-zero rows
count as uniform), ``covariances`` None or (N, M, T, 3) as [sigma_x, sigma_y, rho],
``truth`` (N, T, 2), ``valid`` (N, T) bool. Steps that are not valid are ignored; an
agent without a valid step gets NaN in every column and is left out of the summaries.

Columns (per agent):

- ``brier_min_fde``, ``min_ade``, ``min_fde``: :func:`evaluate`.
- ``miss``: 1.0 / 0.0 by one of :data:`MISS_RATES` (:func:`miss`).
- ``nll``: -log sum_m p_m prod_t N(y_t | mu_mt, S_mt) over the valid steps, the
  trajectory-level mixture of the kept modes (nats per trajectory); ``nll_top1``: the
  same under the most probable kept mode alone.
- ``mass_within``: the weight of the kept modes whose point at the last valid step lies
  within 2 m (<=) of the truth there ("probability concentration").

Summaries: :func:`bootstrap_ci` resamples tracks (groups of agents), not agents, and
:func:`table_row` gives a method's row (mean and CI per column, median NLL). Numpy only.
"""

from dataclasses import dataclass
from typing import Optional

import numpy as np

from wta_pruner.pruner.weights import log_weights, logsumexp, normalize_probabilities
from wta_pruner.workbench.em import trajectory_log_likelihood

ARGOVERSE = 'argoverse'
NUSCENES = 'nuscenes'
WAYMO = 'waymo'
MISS_RATES = (ARGOVERSE, NUSCENES, WAYMO)
MISS_RATE_DEFINITIONS = {
    ARGOVERSE: 'argoverse: miss when minFDE_M > 2 m (final = last valid step)',
    NUSCENES: ('nuscenes (devkit MissRateTopK_2): miss when every kept mode has a '
               'pointwise L2 >= 2 m at some valid step'),
    WAYMO: ('waymo: miss when no kept mode is within the lateral and longitudinal '
            'thresholds at the last valid step (ground-truth heading there; 1.0/2.0 m at '
            '3 s, 1.8/3.6 m at 5 s, 3.0/6.0 m at 8 s, linear in time, clamped; times '
            '0.5..1.0 for speeds 1.4..11 m/s)'),
}

WAYMO_TIMES_S = (3.0, 5.0, 8.0)
WAYMO_LATERAL_M = (1.0, 1.8, 3.0)
WAYMO_LONGITUDINAL_M = (2.0, 3.6, 6.0)
WAYMO_SPEEDS_MPS = (1.4, 11.0)
WAYMO_SPEED_SCALES = (0.5, 1.0)

# (key, table heading); ``{m}`` is replaced by M.
COLUMNS = (
    ('brier_min_fde', 'brier-minFDE_{m}'),
    ('min_ade', 'minADE_{m}'),
    ('min_fde', 'minFDE_{m}'),
    ('miss', 'miss rate'),
    ('nll', 'NLL top-{m}'),
    ('nll_top1', 'NLL top-1'),
    ('mass_within', 'mass <2 m'),
)
COLUMN_KEYS = tuple(key for key, _ in COLUMNS)
# Columns of a whole row, not means of per-agent values: the calibration of the kept
# modes' probabilities (:func:`expected_calibration_error`).
SET_COLUMNS = (('ece', 'ECE'),)
TABLE_COLUMNS = COLUMNS + SET_COLUMNS
CALIBRATION_BINS = 10

MISS_THRESHOLD_M = 2.0
MIN_HEADING_BASELINE_M = 0.1  # truth_headings: closer points give no heading

# Cap on the (resamples x tracks) draw matrix held at once by bootstrap_ci.
_BOOTSTRAP_CELLS = 4_000_000


@dataclass
class TruthBatch:
    """
    Agent forecasts of one instant with their ground truth: what evaluation reads.

    Every agent has at least one valid future step. ``groups`` (N,) are track ids
    (the bootstrap's unit), unique across the logs read together; ``tracks`` is the
    :class:`~wta_pruner.tooling.tracks.TrackHistory` the truth came from (speeds
    need the observation before the forecast).
    """

    stamp_ns: int
    step_ns: int
    agent_ids: list
    groups: np.ndarray
    positions: np.ndarray  # (N, K, T, 2)
    probabilities: np.ndarray  # (N, K)
    covariances: Optional[np.ndarray]  # (N, K, T, 3)
    current: np.ndarray  # (N, 2)
    headings: np.ndarray  # (N,) yaw of current_pose
    truth: np.ndarray  # (N, T, 2)
    valid: np.ndarray  # (N, T) bool
    tracks: object
    agent_types: Optional[np.ndarray] = None  # (N,) AgentForecast constants; None: UNKNOWN

    def speeds(self) -> np.ndarray:
        """Return each agent's speed (N,) at the forecast stamp (:func:`agent_speeds`)."""
        return agent_speeds(self.tracks, self.agent_ids, self.stamp_ns, self.step_ns,
                            self.current, self.truth, self.valid)


def usable_truth(truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """
    Return which agents (N,) have ground truth to be scored against.

    At least one valid step, and a finite (x, y) at every valid step: a NaN or an
    infinity where the track was observed is a broken track, not a miss, and the whole
    forecast is left out rather than scored on the steps that remain.
    """
    valid = np.asarray(valid, dtype=bool)
    finite = np.isfinite(truth).all(axis=-1) | ~valid
    return valid.any(axis=1) & finite.all(axis=1)


def describe_counts(counts: dict) -> str:
    """
    Say what a log reader read and left out, from the ``counts`` it filled.

    The keys are those of :func:`wta_pruner.workbench.log_truth.batches_with_truth`; missing
    ones count as 0.
    """
    parts = [f'{counts.get("messages", 0)} forecast messages, '
             f'{counts.get("forecasts", 0)} agent forecasts with valid values']
    skipped = [(counts.get('skipped_no_truth', 0), 'without a ground-truth future'),
               (counts.get('skipped_invalid_truth', 0), 'with non-finite ground truth')]
    reasons = counts.get('skipped_reasons') or {}
    if counts.get('skipped_invalid', 0):
        listed = ', '.join(f'{reason} {count}' for reason, count in sorted(reasons.items()))
        skipped.append((counts['skipped_invalid'], 'that the node would reject'
                        + (f' ({listed})' if listed else '')))
    if counts.get('skipped_chunks', 0):
        skipped.append((counts['skipped_chunks'], 'log chunks too large to decompress '
                        '(messages unknown)'))
    parts += [f'{number} {what} skipped' for number, what in skipped if number]
    return '; '.join(parts)


def last_valid_step(valid: np.ndarray) -> tuple:
    """Return each agent's last valid step index (N,) and whether it has one (N,)."""
    valid = np.asarray(valid, dtype=bool)
    has_valid = valid.any(axis=1)
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    return last, has_valid


@dataclass(frozen=True)
class AgentMetrics:
    """Per-agent metrics (N,) of one selection against the ground truth."""

    min_ade: np.ndarray
    min_fde: np.ndarray
    brier_min_fde: np.ndarray
    miss: np.ndarray

    def means(self) -> dict:
        """Mean of each metric over the agents that have a valid step."""
        keep = np.isfinite(self.min_fde)
        if not keep.any():
            return {name: float('nan') for name in ('min_ade', 'min_fde', 'brier_min_fde',
                                                    'miss_rate')}
        return {
            'min_ade': float(self.min_ade[keep].mean()),
            'min_fde': float(self.min_fde[keep].mean()),
            'brier_min_fde': float(self.brier_min_fde[keep].mean()),
            'miss_rate': float(self.miss[keep].mean()),
        }


def displacement_errors(modes: np.ndarray, ground_truth: np.ndarray,
                        valid: np.ndarray) -> tuple:
    """
    Average and final displacement (N, M) of every mode over the valid steps.

    The final displacement is taken at each agent's last valid step.
    """
    distances = np.linalg.norm(modes - ground_truth[:, None, :, :], axis=-1)
    mask = valid[:, None, :].astype(np.float64)
    counts = mask.sum(axis=-1)
    with np.errstate(invalid='ignore', divide='ignore'):
        ade = (distances * mask).sum(axis=-1) / counts
    last, has_valid = last_valid_step(valid)
    fde = np.take_along_axis(distances, last[:, None, None], axis=2)[:, :, 0]
    ade = np.where(has_valid[:, None], ade, np.nan)
    fde = np.where(has_valid[:, None], fde, np.nan)
    return ade, fde


def closest_by_fde(fde: np.ndarray) -> np.ndarray:
    """Return the index (N,) of the mode closest to the truth at its end, ties to the first."""
    return np.argmin(np.where(np.isfinite(fde), fde, np.inf), axis=1)


def evaluate(modes: np.ndarray, probabilities: np.ndarray, ground_truth: np.ndarray,
             valid: np.ndarray, miss_threshold: float = MISS_THRESHOLD_M) -> AgentMetrics:
    """minADE_M, minFDE_M, brier-minFDE_M and miss (minFDE_M > threshold) per agent."""
    ade, fde = displacement_errors(modes, ground_truth, valid)
    has_valid = valid.any(axis=1)
    best = closest_by_fde(fde)
    min_fde = np.take_along_axis(fde, best[:, None], axis=1)[:, 0]
    best_probability = np.take_along_axis(probabilities, best[:, None], axis=1)[:, 0]
    min_ade = np.where(has_valid, np.nanmin(np.where(has_valid[:, None], ade, 0.0), axis=1),
                       np.nan)
    return AgentMetrics(
        min_ade=min_ade,
        min_fde=min_fde,
        brier_min_fde=min_fde + (1.0 - best_probability) ** 2,
        miss=np.where(has_valid, min_fde > miss_threshold, False),
    )


def last_valid_points(modes: np.ndarray, ground_truth: np.ndarray, valid: np.ndarray) -> tuple:
    """Return the modes' (N, K, 2) and the truth's (N, 2) points at the last valid step."""
    last, _ = last_valid_step(valid)
    rows = np.arange(len(last))
    return modes[rows, :, last], ground_truth[rows, last]


def redundant_modes(final_points: np.ndarray, probabilities: np.ndarray,
                    radius_m: float) -> np.ndarray:
    """Count per agent (N,) the modes ending within ``radius_m`` of a higher-weighted one."""
    dx = final_points[:, :, None, 0] - final_points[:, None, :, 0]
    dy = final_points[:, :, None, 1] - final_points[:, None, :, 1]
    near = dx * dx + dy * dy < radius_m * radius_m
    # Mode k is redundant if some mode j outranks it (higher weight, or equal and lower
    # index) and ends near it.
    p = probabilities
    index = np.arange(p.shape[1])
    outranks = (p[:, None, :] > p[:, :, None]) | (
        (p[:, None, :] == p[:, :, None]) & (index[None, None, :] < index[None, :, None]))
    return (near & outranks).any(axis=2).sum(axis=1)


def mass_near_truth(final_points: np.ndarray, truth: np.ndarray, probabilities: np.ndarray,
                    radius_m: float) -> np.ndarray:
    """Return per agent (N,) the weight of the modes ending within ``radius_m`` of the truth."""
    distance = np.linalg.norm(final_points - truth[:, None, :], axis=-1)
    return (normalize_probabilities(probabilities) * (distance < radius_m)).sum(axis=1)


def wta_diagnostics(modes: np.ndarray, probabilities: np.ndarray, ground_truth: np.ndarray,
                    valid: np.ndarray, redundant_radius_m: float = 1.0,
                    truth_radius_m: float = 2.0) -> dict:
    """Per-agent redundancy and mass near the truth, for agents with a valid step."""
    keep = valid.any(axis=1)
    finals, truth = last_valid_points(modes[keep], ground_truth[keep], valid[keep])
    return {
        'redundant_modes': redundant_modes(finals, probabilities[keep], redundant_radius_m),
        'mass_near_truth': mass_near_truth(finals, truth, probabilities[keep], truth_radius_m),
    }


def agent_speeds(tracks, agent_ids, stamp_ns: int, step_ns: int, current: np.ndarray,
                 truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """
    Return each agent's speed (N,) in m/s at ``stamp_ns``.

    The distance from the track position one step (``step_ns``) earlier to ``current``,
    over that step; where the track has no observation then, the distance from
    ``current`` to the first valid future position over its time.
    """
    step_s = step_ns * 1e-9
    before, seen = tracks.futures(agent_ids, stamp_ns - 2 * step_ns, step_ns, 1)
    observed = np.linalg.norm(current - before[:, 0], axis=1) / step_s
    first = np.argmax(valid, axis=1)
    rows = np.arange(len(first))
    ahead = np.linalg.norm(truth[rows, first] - current, axis=1) / ((first + 1) * step_s)
    return np.where(seen[:, 0], observed, ahead)


def truth_headings(current: np.ndarray, truth: np.ndarray, valid: np.ndarray,
                   fallback: np.ndarray) -> np.ndarray:
    """
    Return the ground-truth heading (N,) at each agent's last valid step.

    From the last valid point and the valid point before it (the current position when
    there is none); ``fallback`` where those are less than 0.1 m apart.
    """
    num_agents, num_steps = valid.shape
    steps = np.arange(num_steps)
    last, _ = last_valid_step(valid)
    earlier = valid & (steps[None, :] < last[:, None])
    previous = np.max(np.where(earlier, steps[None, :], -1), axis=1)
    rows = np.arange(num_agents)
    start = np.where((previous >= 0)[:, None], truth[rows, np.maximum(previous, 0)], current)
    delta = truth[rows, last] - start
    moved = np.linalg.norm(delta, axis=1) >= MIN_HEADING_BASELINE_M
    return np.where(moved, np.arctan2(delta[:, 1], delta[:, 0]), fallback)


def _as_float_flags(flags: np.ndarray, has_valid: np.ndarray) -> np.ndarray:
    return np.where(has_valid, flags.astype(np.float64), np.nan)


def argoverse_miss(modes: np.ndarray, truth: np.ndarray, valid: np.ndarray,
                   threshold: float = MISS_THRESHOLD_M) -> np.ndarray:
    """Return 1.0 where minFDE_M > ``threshold`` (Argoverse 2, UniTraj), else 0.0; (N,)."""
    _, fde = displacement_errors(modes, truth, valid)
    has_valid = np.asarray(valid, dtype=bool).any(axis=1)
    min_fde = np.min(np.where(has_valid[:, None], fde, 0.0), axis=1)
    return _as_float_flags(min_fde > threshold, has_valid)


def nuscenes_miss(modes: np.ndarray, truth: np.ndarray, valid: np.ndarray,
                  threshold: float = MISS_THRESHOLD_M) -> np.ndarray:
    """
    Return 1.0 where the nuScenes MissRateTopK (2 m) counts a miss, else 0.0; (N,).

    As the devkit does it (``nuscenes/eval/prediction/metrics.py``: ``miss_max_distances``
    then ``rank_metric_over_top_k_modes(..., 'min')``): a mode misses when its maximum
    pointwise L2 distance over the horizon is >= ``threshold``, and the agent misses when
    every kept mode misses. The "best" mode is thus the one with the smallest maximum
    distance, not the min-ADE mode: a mode with a small ADE but one far step does not
    save an agent that another mode, uniformly 1.5 m off, does. The maximum is taken
    over the valid steps only.
    """
    valid = np.asarray(valid, dtype=bool)
    distances = np.linalg.norm(modes - truth[:, None, :, :], axis=-1)  # (N, M, T)
    worst = np.max(np.where(valid[:, None, :], distances, -np.inf), axis=-1)  # (N, M)
    has_valid = valid.any(axis=1)
    return _as_float_flags(np.min(worst, axis=1) >= threshold, has_valid)


def waymo_speed_scale(speeds: np.ndarray) -> np.ndarray:
    """Return Waymo's threshold factor: 0.5 below 1.4 m/s, 1.0 above 11 m/s, linear between."""
    return np.interp(np.asarray(speeds, dtype=np.float64), WAYMO_SPEEDS_MPS, WAYMO_SPEED_SCALES)


def waymo_thresholds(time_s: np.ndarray, speeds: np.ndarray) -> tuple:
    """
    Return the Waymo (lateral, longitudinal) miss thresholds in metres at ``time_s``.

    Linear in time between the 3 s, 5 s and 8 s values and clamped outside them, then
    scaled by :func:`waymo_speed_scale` of ``speeds``; arrays broadcast.
    """
    time_s = np.asarray(time_s, dtype=np.float64)
    scale = waymo_speed_scale(speeds)
    lateral = np.interp(time_s, WAYMO_TIMES_S, WAYMO_LATERAL_M) * scale
    longitudinal = np.interp(time_s, WAYMO_TIMES_S, WAYMO_LONGITUDINAL_M) * scale
    return lateral, longitudinal


def waymo_miss(modes: np.ndarray, truth: np.ndarray, valid: np.ndarray, headings: np.ndarray,
               speeds: np.ndarray, step_s: float) -> np.ndarray:
    """
    Return 1.0 where no kept mode is within both Waymo thresholds, else 0.0; (N,).

    Evaluated at each agent's last valid step s (time (s + 1) * ``step_s``): the error
    of each mode there is split into longitudinal (along ``headings`` (N,), radians)
    and lateral parts, and a mode hits when |lateral| <= the lateral threshold and
    |longitudinal| <= the longitudinal one (:func:`waymo_thresholds` with ``speeds``
    (N,), m/s). Waymo rotates by the ground-truth heading at the evaluated step and
    scales by the speed at the current time; the caller passes those.
    """
    valid = np.asarray(valid, dtype=bool)
    last, has_valid = last_valid_step(valid)
    rows = np.arange(valid.shape[0])
    error = modes[rows, :, last, :] - truth[rows, last, :][:, None, :]  # (N, M, 2)
    c = np.cos(headings)[:, None]
    s = np.sin(headings)[:, None]
    longitudinal = c * error[..., 0] + s * error[..., 1]
    lateral = -s * error[..., 0] + c * error[..., 1]
    lateral_limit, longitudinal_limit = waymo_thresholds((last + 1) * float(step_s), speeds)
    hit = ((np.abs(lateral) <= lateral_limit[:, None])
           & (np.abs(longitudinal) <= longitudinal_limit[:, None]))
    return _as_float_flags(~hit.any(axis=1), has_valid)


def miss(name: str, modes: np.ndarray, truth: np.ndarray, valid: np.ndarray, *,
         headings: Optional[np.ndarray] = None, speeds: Optional[np.ndarray] = None,
         step_s: Optional[float] = None) -> np.ndarray:
    """
    Return 1.0 / 0.0 per agent (N,): a miss by the definition ``name`` (of MISS_RATES).

    ``waymo`` needs ``headings``, ``speeds`` and ``step_s``; the others ignore them.
    """
    check_miss_rate(name)
    if name == ARGOVERSE:
        return argoverse_miss(modes, truth, valid)
    if name == NUSCENES:
        return nuscenes_miss(modes, truth, valid)
    if headings is None or speeds is None or step_s is None:
        raise ValueError('the waymo miss rate needs headings, speeds and step_s')
    return waymo_miss(modes, truth, valid, np.asarray(headings, dtype=np.float64),
                      np.asarray(speeds, dtype=np.float64), step_s)


def check_miss_rate(name: str) -> None:
    """Raise ValueError naming the choices when ``name`` is not a miss-rate definition."""
    if name not in MISS_RATES:
        raise ValueError(f'unknown miss rate {name!r}; expected one of {", ".join(MISS_RATES)}')


def mode_log_likelihoods(modes: np.ndarray, covariances: Optional[np.ndarray],
                         truth: np.ndarray, valid: np.ndarray,
                         sigma_m: float = 1.0) -> np.ndarray:
    """Return log prod_t N(y_t | mu_mt, S_mt) (N, M) over the valid steps."""
    return trajectory_log_likelihood(modes, covariances, truth, np.asarray(valid, dtype=bool),
                                     sigma_m)


def gmm_nll(modes: np.ndarray, probabilities: np.ndarray, covariances: Optional[np.ndarray],
            truth: np.ndarray, valid: np.ndarray, sigma_m: float = 1.0) -> np.ndarray:
    """
    Return -log sum_m p_m prod_t N(y_t | mu_mt, S_mt) per agent (N,), in nats.

    The mixture is over whole trajectories (one component per kept mode), with weights
    normalised over the kept modes; S from ``covariances`` or isotropic ``sigma_m`` when
    None. Computed with logsumexp, finite where the direct product underflows.
    """
    log_likelihood = mode_log_likelihoods(modes, covariances, truth, valid, sigma_m)
    nll = -logsumexp(log_weights(probabilities) + log_likelihood, axis=1)
    return np.where(np.asarray(valid, dtype=bool).any(axis=1), nll, np.nan)


def top1_nll(modes: np.ndarray, probabilities: np.ndarray, covariances: Optional[np.ndarray],
             truth: np.ndarray, valid: np.ndarray, sigma_m: float = 1.0) -> np.ndarray:
    """Return -log prod_t N(y_t | mu_t, S_t) of the most probable kept mode (N,), in nats."""
    log_likelihood = mode_log_likelihoods(modes, covariances, truth, valid, sigma_m)
    top = np.argmax(np.asarray(probabilities), axis=1)  # ties: the lower index
    nll = -np.take_along_axis(log_likelihood, top[:, None], axis=1)[:, 0]
    return np.where(np.asarray(valid, dtype=bool).any(axis=1), nll, np.nan)


def probability_concentration(modes: np.ndarray, probabilities: np.ndarray, truth: np.ndarray,
                              valid: np.ndarray,
                              threshold: float = MISS_THRESHOLD_M) -> np.ndarray:
    """Return the normalised weight (N,) of the kept modes ending within ``threshold`` (<=)."""
    _, fde = displacement_errors(modes, truth, valid)
    weights = normalize_probabilities(probabilities)
    mass = np.sum(np.where(fde <= threshold, weights, 0.0), axis=1)
    return np.where(np.asarray(valid, dtype=bool).any(axis=1), mass, np.nan)


def agent_metrics(modes: np.ndarray, probabilities: np.ndarray,
                  covariances: Optional[np.ndarray], truth: np.ndarray, valid: np.ndarray, *,
                  miss_rate: str = ARGOVERSE, headings: Optional[np.ndarray] = None,
                  speeds: Optional[np.ndarray] = None, step_s: Optional[float] = None,
                  sigma_m: float = 1.0) -> dict:
    """Return every column of :data:`COLUMNS` per agent, as {key: (N,) float array}."""
    valid = np.asarray(valid, dtype=bool)
    weights = normalize_probabilities(probabilities)
    base = evaluate(modes, weights, truth, valid)
    has_valid = valid.any(axis=1)
    return {
        'brier_min_fde': np.where(has_valid, base.brier_min_fde, np.nan),
        'min_ade': np.where(has_valid, base.min_ade, np.nan),
        'min_fde': np.where(has_valid, base.min_fde, np.nan),
        'miss': miss(miss_rate, modes, truth, valid, headings=headings, speeds=speeds,
                     step_s=step_s),
        'nll': gmm_nll(modes, weights, covariances, truth, valid, sigma_m),
        'nll_top1': top1_nll(modes, weights, covariances, truth, valid, sigma_m),
        'mass_within': probability_concentration(modes, weights, truth, valid),
    }


def calibration_counts(modes: np.ndarray, probabilities: np.ndarray, truth: np.ndarray,
                       valid: np.ndarray, bins: int = CALIBRATION_BINS) -> np.ndarray:
    """
    Return per agent and probability bin (N, B, 3): kept modes, their summed p, hits.

    Each kept mode's probability p (normalised over the kept modes) falls in one of
    ``bins`` equal bins of [0, 1]; its outcome is 1 for the kept mode closest to the
    truth at the last valid step (ties to the first), else 0. Agents without a valid
    step count nothing.
    """
    weights = normalize_probabilities(probabilities)
    _, fde = displacement_errors(modes, truth, valid)
    has_valid = np.asarray(valid, dtype=bool).any(axis=1)
    best = closest_by_fde(fde)
    hits = np.zeros(weights.shape)
    np.put_along_axis(hits, best[:, None], 1.0, axis=1)
    index = np.minimum((weights * bins).astype(np.int64), bins - 1)
    counts = np.zeros((weights.shape[0], bins, 3))
    rows = np.repeat(np.arange(weights.shape[0]), weights.shape[1])
    for channel, values in enumerate((np.ones_like(weights), weights, hits)):
        np.add.at(counts[:, :, channel], (rows, index.ravel()), values.ravel())
    counts[~has_valid] = 0.0
    return counts


def expected_calibration_error(counts: np.ndarray) -> float:
    """
    Return the ECE of summed calibration counts (..., B, 3), as Guo et al. define it.

    sum_b (n_b / n) |mean(hits in b) - mean(p in b)| = sum_b |hits_b - p_b| / n.
    """
    totals = np.asarray(counts, dtype=np.float64).reshape(-1, counts.shape[-2], 3).sum(axis=0)
    n = totals[:, 0].sum()
    return float(np.abs(totals[:, 2] - totals[:, 1]).sum() / n) if n > 0 else float('nan')


def ece_ci(counts: np.ndarray, groups: np.ndarray, num_resamples: int = 1000, seed: int = 0,
           level: float = 0.95) -> tuple:
    """
    Return (ECE, low, high): the ECE of every agent's counts and its bootstrap CI.

    As :func:`bootstrap_ci`: tracks (``groups``) are resampled, with their counts summed.
    """
    counts = np.asarray(counts, dtype=np.float64)
    value = expected_calibration_error(counts)
    if not np.isfinite(value):
        return value, value, value
    _, inverse = np.unique(np.asarray(groups), return_inverse=True)
    sums = np.zeros((inverse.max() + 1,) + counts.shape[1:])
    np.add.at(sums, inverse, counts)
    draws = np.random.default_rng(seed).multinomial(
        len(sums), np.full(len(sums), 1.0 / len(sums)), size=num_resamples)
    resampled = np.einsum('rg,gbc->rbc', draws.astype(np.float64), sums)
    errors = np.abs(resampled[..., 2] - resampled[..., 1]).sum(axis=1) / resampled[
        ..., 0].sum(axis=1)
    tail = 0.5 * (1.0 - level)
    low, high = np.quantile(errors, [tail, 1.0 - tail])
    return value, float(min(low, value)), float(max(high, value))


def reliability(counts: np.ndarray) -> dict:
    """Return per bin the mean probability, the hit rate and the count, of summed counts."""
    totals = np.asarray(counts, dtype=np.float64).reshape(-1, counts.shape[-2], 3).sum(axis=0)
    with np.errstate(invalid='ignore', divide='ignore'):
        return {'mean_probability': (totals[:, 1] / totals[:, 0]).tolist(),
                'hit_rate': (totals[:, 2] / totals[:, 0]).tolist(),
                'count': totals[:, 0].astype(int).tolist()}


def bootstrap_ci(values: np.ndarray, groups: np.ndarray, num_resamples: int = 1000,
                 seed: int = 0, level: float = 0.95) -> tuple:
    """
    Return (mean, low, high): the mean of ``values`` and its percentile bootstrap CI.

    The resampling unit is the group (track): ``num_resamples`` times, draw as many
    groups as there are, with replacement, and take the mean over every agent of the
    drawn groups (a group drawn twice counts twice). Vectorised as per-group sums and
    counts times multinomial draw counts. NaN values are left out first; no finite value
    gives NaNs. Deterministic for a given ``seed``.
    """
    values = np.asarray(values, dtype=np.float64).ravel()
    groups = np.asarray(groups).ravel()
    if values.shape != groups.shape:
        raise ValueError(f'values and groups differ in length: {values.size} vs {groups.size}')
    if num_resamples < 1:
        raise ValueError(f'num_resamples must be at least 1, got {num_resamples}')
    if not 0.0 < level < 1.0:
        raise ValueError(f'level must be in (0, 1), got {level}')
    finite = np.isfinite(values)
    values, groups = values[finite], groups[finite]
    if values.size == 0:
        return float('nan'), float('nan'), float('nan')
    mean = float(values.mean())
    _, inverse = np.unique(groups, return_inverse=True)
    sums = np.bincount(inverse, weights=values)
    counts = np.bincount(inverse).astype(np.float64)
    num_groups = sums.size
    rng = np.random.default_rng(seed)
    chunk = max(1, min(num_resamples, _BOOTSTRAP_CELLS // num_groups))
    uniform = np.full(num_groups, 1.0 / num_groups)
    means = []
    for start in range(0, num_resamples, chunk):
        draws = rng.multinomial(num_groups, uniform, size=min(chunk, num_resamples - start))
        means.append((draws @ sums) / (draws @ counts))
    tail = 0.5 * (1.0 - level)
    low, high = np.quantile(np.concatenate(means), [tail, 1.0 - tail])
    # Keep the mean inside the interval despite floating-point rounding of equal draws.
    return mean, float(min(low, mean)), float(max(high, mean))


def table_row(per_agent: dict, groups: np.ndarray, method: str = '',
              num_resamples: int = 1000, seed: int = 0, level: float = 0.95) -> dict:
    """
    Return one method's table row from its per-agent columns {key: (N,)}.

    Each key of :data:`COLUMN_KEYS` present becomes {'mean', 'low', 'high'} (bootstrap
    over ``groups``, the agents' track ids); ``nll_median`` and ``nll_top1_median`` sit
    beside the means, ``agents`` and ``tracks`` count the agents with a finite minFDE.
    """
    groups = np.asarray(groups)
    row = {'method': method}
    reference = per_agent.get('min_fde')
    if reference is not None:
        finite = np.isfinite(np.asarray(reference, dtype=np.float64))
        row['agents'] = int(finite.sum())
        row['tracks'] = int(np.unique(groups[finite]).size)
    for key in COLUMN_KEYS:
        if key not in per_agent:
            continue
        mean, low, high = bootstrap_ci(per_agent[key], groups, num_resamples, seed, level)
        row[key] = {'mean': mean, 'low': low, 'high': high}
    for key in ('nll', 'nll_top1'):
        if key in per_agent:
            values = np.asarray(per_agent[key], dtype=np.float64)
            values = values[np.isfinite(values)]
            row[f'{key}_median'] = float(np.median(values)) if values.size else float('nan')
    return row

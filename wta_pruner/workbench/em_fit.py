"""
Fitting the one-step-EM probability head on forecasts with known ground truth.

The data: K-mode forecasts the upstream model did not train on, with ground truth. For
each temperature of a grid and target, a head (a candidate) is trained on the E-step
responsibilities at that temperature with the soft cross-entropy, and early-stopped on
the same loss towards the validation set's own targets: training learns its target,
whatever that does to a kept set. Which candidate, if any, serves a selection is the
guard's question, asked after training (:func:`pick_admissible`): on validation, or out
of fold over every track (:func:`cross_validated_table`). (Stopped on NMS's top-M NLL
instead, as before, a candidate's epoch was the luckiest of a noisy figure, and a
posterior candidate that no epoch improved on it came back as the identity, even when
greedy alone was served.) Torch and numpy; no ROS.
"""

from dataclasses import dataclass, field, fields, replace
import hashlib
import math
import os
import shutil
import sys
import tempfile
import time
from typing import Iterable, Iterator, Optional

import numpy as np
import torch

from wta_pruner.pruner.em_head import EmHead, GUARDED, head_features, HeadConfig, OBJECTIVES
from wta_pruner.pruner.feature_layout import GROUPS
from wta_pruner.pruner.methods import select
from wta_pruner.pruner.weights import log_weights, logsumexp, temperature_scaled
from wta_pruner.workbench.em import (clustered, DEFAULT_TEMPERATURES, DEFAULT_TOLERANCE,
                                     entropy, posterior, TARGETS, trajectory_log_likelihood)
from wta_pruner.workbench.evaluation import (AgentMetrics, bootstrap_ci, calibration_counts,
                                             closest_by_fde, displacement_errors, evaluate,
                                             expected_calibration_error, gmm_nll)
from wta_pruner.workbench.head_model import ProbabilityHead, soft_cross_entropy
from wta_pruner.workbench.reproducible import deterministic_training
from wta_pruner.workbench.training_columns import (ColumnStore, epoch_windows,
                                                   release_free_memory, sequential_windows,
                                                   WORKING_FACTOR)

# The kept set's figures the guard holds a head to, each per served method.
GUARDED_METRICS = ('brier_min_fde', 'min_fde', 'nll')
# The NLL is in nats and can be near zero or negative: its tolerance is relative to at
# least this much (0.5 % of 1 nat).
NLL_TOLERANCE_FLOOR = 1.0
# The guard holds a head to the upper bound, at this one-sided confidence, of how much
# worse than no head it is on validation (paired per forecast, Student's t over tracks),
# not to the mean alone: the best of many candidates on a few hundred forecasts is
# partly the luckiest, and without this the highway's NMS head, 2 % better than none on
# validation, was 3 % worse on test.
GUARD_CONFIDENCE = 0.95
GUARD_RESAMPLES = 1000
# How the bound is computed (:func:`worse_bounds`), and whether a kept head must show a
# brier-minFDE gain (:func:`pick_admissible`); docs/research.md measures the choice.
GUARD_TESTS = ('bootstrap', 'tracks')
GUARD_TEST = 'tracks'
# Fewer tracks than this bound nothing (+inf): t over a dozen tracks is too narrow for a
# head whose harm is rare (guard-power: inverted weights in 3 % of the forecasts kept 8 %
# of the time at 200 forecasts, 14 tracks; with 20 no head that hurts above 3.5 %).
GUARD_MIN_TRACKS = 20
GUARD_REQUIRES_GAIN = True
METRIC_TITLES = {'brier_min_fde': 'brier', 'min_fde': 'minFDE', 'nll': 'NLL'}
# The calibration's temperatures tried (log-spaced), fitted by the kept set's
# cross-entropy of which kept mode is the closest.
CALIBRATION_TEMPERATURES = tuple(np.exp(np.linspace(np.log(0.02), np.log(100.0), 171)))
CALIBRATION_CELLS = 1 << 20  # of the (temperatures, N, M) array scored at once
# What a set's digest hashes, a field at a time in this order (the data hash of a head).
DIGEST_FIELDS = ('positions', 'probabilities', 'truth', 'valid')


@dataclass
class HeadData:
    """Forecasts with ground truth: everything the head and the E-step need."""

    positions: np.ndarray  # (N, K, T, 2)
    probabilities: np.ndarray  # (N, K)
    covariances: Optional[np.ndarray]  # (N, K, T, 3) or None
    truth: np.ndarray  # (N, T, 2)
    valid: np.ndarray  # (N, T)
    current: np.ndarray  # (N, 2)
    headings: np.ndarray  # (N,)
    groups: np.ndarray  # (N,) track ids, for splits by track
    step_s: float = 0.0  # time between forecast steps
    agent_types: Optional[np.ndarray] = None  # (N,) AgentForecast constants; None: UNKNOWN

    def __len__(self) -> int:
        """Count the agent forecasts."""
        return len(self.probabilities)

    @property
    def shape(self) -> tuple:
        """(K, T) of the forecasts."""
        return self.positions.shape[1:3]

    def chunks(self) -> Iterator[tuple]:
        """
        Yield (first row, HeadData) in row order: here, the whole set at once.

        Everything :func:`fit_head` reads of a set goes through this, so that a set
        held in shards (:class:`~wta_pruner.workbench.fleet.ShardedHeadData`) is read a
        chunk of rows at a time; every figure is per forecast, so chunks change no
        result.
        """
        yield 0, self

    def in_memory(self) -> 'HeadData':
        """Return the set in memory: itself."""
        return self

    def subset(self, rows: np.ndarray) -> 'HeadData':
        """Select rows."""
        return HeadData(*(None if value is None else value[rows] for value in (
            self.positions, self.probabilities, self.covariances, self.truth, self.valid,
            self.current, self.headings, self.groups)), step_s=self.step_s,
            agent_types=None if self.agent_types is None else self.agent_types[rows])

    def features(self, config: HeadConfig) -> np.ndarray:
        """Compute what the head sees of these forecasts: (N, K, F) float32."""
        return head_features(self.positions, self.probabilities, self.current, self.headings,
                             config, self.covariances, self.agent_types)

    def rescored(self, head) -> np.ndarray:
        """Return the head's weights (N, K) of these forecasts."""
        from wta_pruner.pruner.em_head import rescore
        return rescore(head, self.positions, self.probabilities, self.current, self.headings,
                       self.covariances, self.agent_types)

    def digest(self) -> str:
        """Hash the data the head is trained on (positions, weights, truth)."""
        sha = hashlib.sha256()
        for name in DIGEST_FIELDS:
            sha.update(np.ascontiguousarray(getattr(self, name)).tobytes())
        return sha.hexdigest()


def head_data(batches: Iterable) -> tuple:
    """
    Stack batches with ground truth (:class:`~wta_pruner.workbench.evaluation.TruthBatch`).

    Only forecasts of the most common (K, T, step) are kept (a head is for one K and T);
    returns (HeadData, number of forecasts left out for another shape). Groups are the
    agent ids, as the splits by track use them. ValueError when there is none.
    """
    chunks = {}
    for batch in batches:
        key = batch.positions.shape[1:3] + (batch.step_ns,)
        chunks.setdefault(key, []).append(batch)
    if not chunks:
        raise ValueError('no forecasts with ground truth')
    key = max(chunks, key=lambda k: sum(len(b.agent_ids) for b in chunks[k]))
    left_out = sum(len(b.agent_ids) for k, parts in chunks.items() if k != key for b in parts)
    parts = chunks[key]
    with_covariances = all(batch.covariances is not None for batch in parts)
    with_types = all(batch.agent_types is not None for batch in parts)

    def stack(name):
        return np.concatenate([getattr(batch, name) for batch in parts])
    data = HeadData(
        positions=stack('positions'), probabilities=stack('probabilities'),
        covariances=stack('covariances') if with_covariances else None,
        truth=stack('truth'), valid=stack('valid'), current=stack('current'),
        headings=stack('headings'),
        groups=np.concatenate([np.asarray(batch.agent_ids) for batch in parts]),
        step_s=key[2] * 1e-9, agent_types=stack('agent_types') if with_types else None)
    return data, left_out


def split_by_track(data: HeadData, val_fraction: float, seed: int) -> tuple:
    """Split into train and validation by track id, deterministic for a seed."""
    tracks = np.unique(data.groups)
    rng = np.random.default_rng(seed)
    held_out = set(rng.permutation(tracks)[:max(1, int(round(val_fraction * len(tracks))))])
    is_val = np.array([group in held_out for group in data.groups])
    return data.subset(np.flatnonzero(~is_val)), data.subset(np.flatnonzero(is_val))


def mixture_nll(log_probabilities: np.ndarray, log_likelihood: np.ndarray) -> np.ndarray:
    """Return -log sum_k p_k N_k per agent (N,) from log weights and log-likelihoods."""
    return -logsumexp(log_probabilities + log_likelihood, axis=1)


def chunk_weights(weights, start: int, chunk: HeadData) -> np.ndarray:
    """
    Return the weights (n, K) of one chunk of a set, from rows ``start``.

    ``weights``: None for the forecasts' own, an array (N, K) over the whole set, or a
    head (:class:`~wta_pruner.pruner.em_head.EmHead`) to rescore the chunk with.
    """
    if weights is None:
        return chunk.probabilities
    if isinstance(weights, EmHead):
        return chunk.rescored(weights)
    if not isinstance(weights, np.ndarray) or len(weights) < start + len(chunk):
        raise TypeError('weights must be None, an EmHead or an array over the whole set, '
                        f'got {type(weights).__name__} {getattr(weights, "shape", "")}')
    return weights[start:start + len(chunk)]


def target_loss(log_weights_: np.ndarray, targets: np.ndarray) -> float:
    """Return the soft cross-entropy -mean_n sum_k w_nk log p'_nk of log-weights to targets."""
    with np.errstate(invalid='ignore'):
        terms = np.where(targets > 0, targets * log_weights_, 0.0)
    return float(-np.mean(terms.sum(axis=1)))


def selected_nll(data: HeadData, probabilities, num_modes: int,
                 nms_distance: float, sigma_m: float, method: str = 'nms') -> float:
    """Return the mean NLL of the truth under the M modes ``method`` keeps."""
    parts = []
    for start, chunk in data.chunks():
        kept = select(chunk.positions, chunk_weights(probabilities, start, chunk),
                      chunk.covariances, method=method, num_modes=num_modes,
                      nms_distance=nms_distance)
        loglik = trajectory_log_likelihood(kept.positions, kept.covariances, chunk.truth,
                                           chunk.valid, sigma_m)
        with np.errstate(divide='ignore'):
            parts.append(mixture_nll(np.log(kept.probabilities), loglik))
    return float(np.mean(np.concatenate(parts)))


@dataclass
class FitReport:
    """What the fit did: every candidate trained, the chosen one, and validation scores."""

    temperature: float
    entropy_nats: float
    val_nll_before: float
    val_nll_after: float
    by_candidate: dict
    epochs: int
    seconds: float
    chosen: str = ''  # the chosen candidate's name: 'identity', 'temperature T', ...
    heads: dict = field(default_factory=dict)  # {name: EmHead} of every candidate trained


def train_head(config, features, log_p, targets, val_features, val_log_p, score,
               epochs, batch_size, learning_rate, patience, seed, on_epoch=None):
    """
    Train one head on (features, log_p) towards ``targets``; return (head, score, epochs).

    Each epoch the validation ``score`` of the new log-weights (lower is better) is
    measured; training stops ``patience`` epochs after the best, and the best epoch's
    weights (epoch 0: the identity) are kept. ``on_epoch(epoch, head)``, when given, is
    called after every epoch (the head as trained so far, for checkpoints).
    Reproducible for a seed (:func:`~.reproducible.deterministic_training`).
    """
    batches = TrainingBatches.of_tensors(features, log_p, targets, batch_size)
    validation = ValidationInputs.of_tensors(val_features, val_log_p)
    with deterministic_training(seed):
        return _train_one_seeded(config, batches, validation, score, epochs, learning_rate,
                                 patience, seed, on_epoch)


def feature_window(store: ColumnStore, columns: torch.Tensor, ranges, cache: dict):
    """
    Return a feature set's ``columns`` of the stored features in ``ranges``, a tensor.

    The whole set's (a set in one window) is made once and kept in ``cache``, by its
    columns; a window of a larger set is read each time it is asked for.
    """
    whole = ranges == [(0, len(store))]
    key = tuple(columns.tolist())
    if whole and key in cache:
        return cache[key]
    features = torch.from_numpy(store.read('features', ranges))[:, :, columns].contiguous()
    if whole:
        cache[key] = features
    return features


class TrainingBatches:
    """
    One epoch's minibatches (features, log_p, targets) of a training set.

    The rows come from a :class:`~.training_columns.ColumnStore` in the order of
    :func:`~.training_columns.epoch_windows`: one permutation of every row when the set
    fits in ``window_rows``, else a window of permuted blocks at a time. ``columns``
    chooses the feature set's columns of the stored features.
    """

    def __init__(self, store: ColumnStore, target: str, columns, window_rows: int,
                 batch_size: int, cache: Optional[dict] = None) -> None:
        self.store, self.target, self.window_rows = store, target, window_rows
        self.columns = torch.as_tensor(np.asarray(columns))
        self.batch_size = batch_size
        # A set in one window: its tensors are made once per feature set, as before.
        self.cache = {} if cache is None else cache

    @classmethod
    def of_tensors(cls, features, log_p, targets, batch_size: int) -> 'TrainingBatches':
        """Make batches of tensors in memory (every feature column)."""
        store = ColumnStore()
        for name, tensor in (('features', features), ('log_p', log_p), ('target', targets)):
            store.append(name, tensor.numpy())
        return cls(store, 'target', np.arange(features.shape[2]), len(store), batch_size)

    def _window(self, ranges) -> tuple:
        return (feature_window(self.store, self.columns, ranges, self.cache),
                torch.from_numpy(self.store.read('log_p', ranges)),
                torch.from_numpy(self.store.read(self.target, ranges)))

    def epoch(self, rng: np.random.Generator) -> Iterator[tuple]:
        """Yield the minibatches of one epoch, drawing the order from ``rng``."""
        for ranges, order in epoch_windows(rng, len(self.store), self.window_rows):
            features, log_p, targets = self._window(ranges)
            order = torch.as_tensor(order)
            for start in range(0, len(order), self.batch_size):
                index = order[start:start + self.batch_size]
                yield features[index], log_p[index], targets[index]


class ValidationInputs:
    """What a head sees of the validation set, read in order a window at a time."""

    def __init__(self, store: ColumnStore, columns, window_rows: int) -> None:
        self.store = store
        self.columns = torch.as_tensor(np.asarray(columns))
        self.windows = sequential_windows(len(store), window_rows)
        self.log_p = store.whole('log_p')  # (N, K) float32: what every epoch starts from
        self._cache = {}

    @classmethod
    def of_tensors(cls, features, log_p) -> 'ValidationInputs':
        """Make inputs of tensors in memory (every feature column)."""
        store = ColumnStore()
        store.append('features', features.numpy())
        store.append('log_p', log_p.numpy())
        return cls(store, np.arange(features.shape[2]), len(store))

    def log_weights(self, head=None) -> np.ndarray:
        """Return the head's new log-weights (N, K) of the validation set (None: as given)."""
        if head is None:
            return self.log_p
        parts = []
        with torch.no_grad():
            for start, stop in self.windows:
                features = feature_window(self.store, self.columns, [(start, stop)],
                                          self._cache)
                log_p = torch.from_numpy(self.log_p[start:stop])
                parts.append(torch.log_softmax(head(features, log_p), dim=1).numpy())
                if len(self.windows) > 1:
                    del features
                    release_free_memory()
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _train_one_seeded(config, batches: TrainingBatches, validation: ValidationInputs, score,
                      epochs, learning_rate, patience, seed, on_epoch=None):
    rng = np.random.default_rng(seed)
    head = ProbabilityHead(config)
    optimiser = torch.optim.Adam(head.parameters(), lr=learning_rate)
    best = (score(validation.log_weights()), 0,
            {k: v.clone() for k, v in head.state_dict().items()})
    epoch = 0
    for epoch in range(1, epochs + 1):
        for features, log_p, targets in batches.epoch(rng):
            loss = soft_cross_entropy(head(features, log_p), targets)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        if on_epoch is not None:
            on_epoch(epoch, head)
        val_nll = score(validation.log_weights(head))
        if val_nll < best[0]:
            best = (val_nll, epoch, {k: v.clone() for k, v in head.state_dict().items()})
        elif epoch - best[1] >= patience:
            break
    head.load_state_dict(best[2])
    head.eval()
    head.best_epoch = best[1]  # 0: no epoch beat the identity on ``score``
    return head, best[0], epoch


def selection_scores(data: HeadData, probabilities, methods, num_modes: int,
                     nms_distance: float) -> dict:
    """
    Return brier-minFDE_M per method {name: float} of ``probabilities`` on ``data``.

    ``probabilities`` as :func:`chunk_weights` takes them.
    """
    parts = {method: [] for method in methods}
    for start, chunk in data.chunks():
        weights = chunk_weights(probabilities, start, chunk)
        for method in methods:
            kept = select(chunk.positions, weights, chunk.covariances, method=method,
                          num_modes=num_modes, nms_distance=nms_distance)
            parts[method].append(evaluate(kept.positions, kept.probabilities, chunk.truth,
                                          chunk.valid))
    return {method: AgentMetrics(*(np.concatenate([getattr(part, item.name) for part in ps])
                                   for item in fields(AgentMetrics))).means()['brier_min_fde']
            for method, ps in parts.items()}


def kept_columns(data: HeadData, kept, sigma_m: float = 1.0,
                 probabilities: Optional[np.ndarray] = None) -> dict:
    """
    Score one selection's kept set per forecast: {metric of GUARDED_METRICS: (N,)}.

    ``nll`` is the top-M mixture NLL (nats per trajectory). ``probabilities`` (N, M)
    replace the kept set's own (a calibration).
    """
    weights = kept.probabilities if probabilities is None else probabilities
    metrics = evaluate(kept.positions, weights, data.truth, data.valid)
    return {'brier_min_fde': metrics.brier_min_fde, 'min_fde': metrics.min_fde,
            'nll': gmm_nll(kept.positions, weights, kept.covariances, data.truth, data.valid,
                           sigma_m)}


def kept_figures(data: HeadData, kept, sigma_m: float = 1.0,
                 probabilities: Optional[np.ndarray] = None, columns=None) -> dict:
    """
    Score one selection's kept set on ``data``: {brier_min_fde, min_fde, nll, ece}.

    Means over the agents of :func:`kept_columns` (given as ``columns``, or computed),
    and the ECE of the kept modes' probabilities (:mod:`~wta_pruner.workbench.evaluation`).
    ``probabilities`` (N, M) replace the kept set's own (a calibration).
    """
    weights = kept.probabilities if probabilities is None else probabilities
    columns = kept_columns(data, kept, sigma_m, weights) if columns is None else columns
    return figures_of(dict(columns, counts=calibration_counts(kept.positions, weights,
                                                              data.truth, data.valid)))


def figures_of(outcome: dict) -> dict:
    """
    Return a kept set's figures {brier_min_fde, min_fde, nll, ece} from its outcomes.

    ``outcome`` holds the per-forecast figures of :func:`kept_columns` and the
    calibration counts (N, B, 3) (``counts``) of :func:`kept_outcomes`: the means over
    the agents, and the ECE of the counts summed.
    """
    figures = {metric: float(np.nanmean(outcome[metric])) for metric in GUARDED_METRICS}
    figures['ece'] = expected_calibration_error(outcome['counts'])
    return figures


def kept_outcomes(data: HeadData, weights, methods, num_modes: int, nms_distance: float,
                  sigma_m: float = 1.0, temperatures: Optional[dict] = None) -> dict:
    """
    Score each method's kept set of ``weights`` per forecast of ``data``, chunk by chunk.

    ``weights`` as :func:`chunk_weights` takes them; ``temperatures`` {method: T} scale
    a method's kept probabilities (a calibration). Returns {method: {metric of
    :data:`GUARDED_METRICS`: (N,), 'counts': (N, B, 3) calibration counts,
    'probabilities': (N, M) as scored, 'closest': (N,) the kept mode closest to the
    truth}}, gathered in row order: a few numbers per forecast, never the modes.
    """
    temperatures = temperatures or {}
    parts = {method: [] for method in methods}
    for start, chunk in data.chunks():
        for method, kept in kept_sets(chunk, chunk_weights(weights, start, chunk), methods,
                                      num_modes, nms_distance).items():
            temperature = temperatures.get(method, 1.0)
            scored = kept.probabilities if temperature == 1.0 else temperature_scaled(
                kept.probabilities, temperature)
            outcome = kept_columns(chunk, kept, sigma_m, scored)
            _, fde = displacement_errors(kept.positions, chunk.truth, chunk.valid)
            outcome.update(counts=calibration_counts(kept.positions, scored, chunk.truth,
                                                     chunk.valid),
                           probabilities=scored, closest=closest_by_fde(fde))
            parts[method].append(outcome)
    return {method: {key: np.concatenate([part[key] for part in ps]) for key in ps[0]}
            for method, ps in parts.items()}


def worse_bounds(columns: dict, baseline: dict, groups: np.ndarray,
                 test: Optional[str] = None, min_tracks: Optional[int] = None) -> dict:
    """
    Return how much worse than no head a kept set may be on these data, per metric.

    The upper one-sided :data:`GUARD_CONFIDENCE` bound of the mean paired difference
    (this kept set's per-forecast figure minus no head's, :func:`kept_columns`), by
    ``test`` of :data:`GUARD_TESTS` (default :data:`GUARD_TEST`): ``'bootstrap'``, the
    percentile bootstrap over tracks (``groups``) of :func:`~.evaluation.bootstrap_ci`;
    ``'tracks'``, Student's t over the tracks' paired sums (:func:`track_t_bound`), +inf
    on fewer than ``min_tracks`` tracks (default :data:`GUARD_MIN_TRACKS`).
    """
    test = GUARD_TEST if test is None else test
    min_tracks = GUARD_MIN_TRACKS if min_tracks is None else min_tracks
    if test not in GUARD_TESTS:
        raise ValueError(f'test must be one of {GUARD_TESTS}, got {test!r}')
    bounds = {}
    for metric in GUARDED_METRICS:
        difference = columns[metric] - baseline[metric]
        if test == 'bootstrap':
            level = 2.0 * GUARD_CONFIDENCE - 1.0  # a two-sided interval's upper end
            bounds[metric] = bootstrap_ci(difference, groups, GUARD_RESAMPLES, 0, level)[2]
        else:
            bounds[metric] = track_t_bound(difference, groups, GUARD_CONFIDENCE, min_tracks)
    return bounds


def change_interval(difference: np.ndarray, groups: np.ndarray,
                    level: float = 0.95) -> tuple:
    """Return the two-sided ``level`` interval (low, high) of a mean paired change, by track."""
    one_sided = 0.5 * (1.0 + level)
    return (-track_t_bound(-np.asarray(difference), groups, one_sided),
            track_t_bound(difference, groups, one_sided))


def student_t_quantile(probability: float, dof: int) -> float:
    """
    Return Student's t quantile for ``probability`` in (0.5, 1) and ``dof`` >= 1.

    Exact for 1 and 2 degrees of freedom, else the Cornish-Fisher expansion about the
    normal quantile (within 2e-3 of the table from 3 on at 0.95).
    """
    if dof == 1:
        return math.tan(math.pi * (probability - 0.5))
    if dof == 2:
        return (2 * probability - 1) / math.sqrt(2 * probability * (1 - probability))
    z = normal_quantile(probability)
    return (z + (z ** 3 + z) / (4 * dof)
            + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * dof ** 2)
            + (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / (384 * dof ** 3)
            + (79 * z ** 9 + 776 * z ** 7 + 1482 * z ** 5 - 1920 * z ** 3 - 945 * z)
            / (92160 * dof ** 4))


def normal_quantile(probability: float) -> float:
    """Return the standard normal quantile (bisection on erf: exact to the last bits)."""
    low, high = -40.0, 40.0
    for _ in range(200):
        middle = 0.5 * (low + high)
        if 0.5 * math.erfc(-middle / math.sqrt(2.0)) < probability:
            low = middle
        else:
            high = middle
    return 0.5 * (low + high)


def track_t_bound(difference: np.ndarray, groups: np.ndarray, confidence: float,
                  min_tracks: int = 2) -> float:
    """
    Return the upper one-sided bound of the mean per-forecast ``difference``, by track.

    The mean over forecasts is a ratio of sums over tracks (``groups``); its standard
    error is the one of a cluster sample (the tracks' sums of residuals, with the
    G / (G - 1) correction), and the quantile Student's t with G - 1 degrees of freedom:
    a few long tracks count as few observations, not as many forecasts. +inf with fewer
    than ``min_tracks`` tracks (and always with one: no spread to measure); NaN and
    infinite values are left out first.
    """
    difference = np.asarray(difference, dtype=np.float64).ravel()
    groups = np.asarray(groups).ravel()
    finite = np.isfinite(difference)
    difference, groups = difference[finite], groups[finite]
    if difference.size == 0:
        return float('nan')
    _, inverse = np.unique(groups, return_inverse=True)
    count = int(inverse.max()) + 1
    mean = float(difference.mean())
    if count < max(2, min_tracks):
        return float('inf')
    residuals = np.bincount(inverse, weights=difference - mean)
    error = math.sqrt(count / (count - 1) * float(np.sum(residuals ** 2))) / difference.size
    return mean + student_t_quantile(confidence, count - 1) * error


def kept_sets(data: HeadData, probabilities: np.ndarray, methods, num_modes: int,
              nms_distance: float) -> dict:
    """Return each method's selection {method: Selection} of ``probabilities``."""
    return {method: select(data.positions, probabilities, data.covariances, method=method,
                           num_modes=num_modes, nms_distance=nms_distance)
            for method in methods}


def choose_for_selection(val: HeadData, candidates: list, methods, num_modes: int,
                         nms_distance: float, objective: str = GUARDED,
                         tolerance: float = DEFAULT_TOLERANCE, sigma_m: float = 1.0,
                         baseline: Optional[dict] = None) -> tuple:
    """
    Choose the head candidate a planner is best served by, never one worse than none.

    ``candidates`` are (name, head); a head of None is the identity (the weights as
    they are) and is always first. Each is scored on ``val`` per method of ``methods``
    (:func:`kept_figures`) and chosen by :func:`pick_admissible` under ``objective``.
    Returns (index of the chosen candidate, [{name, metric: {method: figure}}]).
    ``baseline``, an empty dict when given, gets the identity's per-forecast figures
    {method: {metric: (N,)}} (:func:`candidate_row`), for the calibration's guard.
    """
    if not candidates or candidates[0][1] is not None:
        raise ValueError('the identity (name, None) must be the first candidate')
    baseline = {} if baseline is None else baseline
    table = [candidate_row(name, val, head, methods, num_modes, nms_distance, sigma_m,
                           baseline)
             for name, head in candidates]
    return pick_admissible(table, methods, objective, tolerance), table


def candidate_row(name: str, data: HeadData, probabilities, methods,
                  num_modes: int, nms_distance: float, sigma_m: float = 1.0,
                  baseline: Optional[dict] = None) -> dict:
    """
    Score weights ``probabilities`` on ``data``: {name, metric: {method: figure}}.

    ``probabilities`` as :func:`chunk_weights` takes them (None, an array or a head).
    ``baseline``: an empty dict for no head's row, which it fills with that row's
    per-forecast figures; the same dict for every later row, which then gets ``bound``
    ({metric: {method: bound}}, :func:`worse_bounds`) and ``change`` ({metric:
    {method: [low, high]}}, the 95 % interval of the mean change, :func:`change_interval`).
    None: no bounds.
    """
    return outcome_row(name, kept_outcomes(data, probabilities, methods, num_modes,
                                           nms_distance, sigma_m), data.groups, baseline)


def outcome_row(name: str, outcomes: dict, groups: np.ndarray,
                baseline: Optional[dict] = None) -> dict:
    """Make a candidate's row of its outcomes per method (:func:`kept_outcomes`)."""
    row = {'name': name}
    first = baseline is not None and not baseline
    for method, outcome in outcomes.items():
        columns = {metric: outcome[metric] for metric in GUARDED_METRICS}
        for metric, value in figures_of(outcome).items():
            row.setdefault(metric, {})[method] = value
        if first:
            baseline[method] = columns
        elif baseline is not None:
            for metric, bound in worse_bounds(columns, baseline[method], groups).items():
                row.setdefault('bound', {}).setdefault(metric, {})[method] = bound
                row.setdefault('change', {}).setdefault(metric, {})[method] = list(
                    change_interval(columns[metric] - baseline[method][metric], groups))
    return row


# The part of a fold's training tracks its early stopping watches (fit-em's own split).
STOPPING_FRACTION = 0.2


def fold_splits(data: HeadData, folds: int, seed: int) -> list:
    """Return ``folds`` (train, validation) pairs: the tracks dealt into folds at random."""
    tracks = np.unique(data.groups)
    if folds < 2 or folds > len(tracks):
        raise ValueError(f'folds must be 2 to {len(tracks)} (the tracks), got {folds}')
    fold_of = dict(zip(np.random.default_rng(seed).permutation(tracks),
                       np.arange(len(tracks)) % folds))
    which = np.array([fold_of[group] for group in data.groups])
    return [(data.subset(np.flatnonzero(which != k)), data.subset(np.flatnonzero(which == k)))
            for k in range(folds)]


def cross_validated_table(data: HeadData, config: HeadConfig, folds: int, seed: int,
                          methods, selection_modes: int, nms_distance: float,
                          objective: str = GUARDED, tolerance: float = DEFAULT_TOLERANCE,
                          progress=None, **options) -> list:
    """
    Score every candidate's recipe out of fold: the guard's table over all of ``data``.

    For each fold of tracks (:func:`fold_splits`), the candidates are trained on the
    other folds (:func:`fit_head` with ``options``), their early stopping watching a
    fifth of those folds' tracks (:data:`STOPPING_FRACTION`), and each one's kept sets
    scored on the fold, which nothing in its training saw; the rows
    (:func:`outcome_row`) hold every forecast's out-of-fold figures, so the guard's
    bounds are over every track of ``data``, not a fifth of them. A candidate is a
    recipe (target, temperature, features, size): the head saved is the recipe trained
    once more. Rows get their verdicts (:func:`pick_admissible`).
    """
    parts, groups = {}, []
    for index, (train, val) in enumerate(fold_splits(data, folds, seed)):
        # Stopping on the held-out fold would pick each epoch by the data the guard judges.
        if len(np.unique(train.groups)) > 1:
            fitting, stopping = split_by_track(train, STOPPING_FRACTION, seed)
        else:  # one track to train on: it stops on itself, still never on the fold
            fitting = stopping = train
        _, report = fit_head(fitting, stopping, config, seed=seed,
                             selection_modes=selection_modes,
                             nms_distance=nms_distance, methods=methods, objective=objective,
                             tolerance=tolerance, calibrate=False, progress=None, **options)
        val = val.in_memory()
        groups.append(val.groups)
        for name, head in [('identity', None)] + list(report.heads.items()):
            parts.setdefault(name, []).append(kept_outcomes(
                val, head, methods, selection_modes, nms_distance, config.sigma_m))
        if progress is not None:
            progress.write(f'fold {index + 1} of {folds}: trained on {len(train)}, scored '
                           f'{len(val)} forecasts\n')
    groups = np.concatenate(groups)
    baseline = {}
    table = [outcome_row(name, {m: {key: np.concatenate([fold[m][key] for fold in per_fold])
                                    for key in per_fold[0][m]} for m in methods},
                         groups, baseline)
             for name, per_fold in parts.items()]
    pick_admissible(table, methods, objective, tolerance)
    return table


def guard_slack(metric: str, baseline: float, tolerance: float) -> float:
    """Return how much worse than no head's ``baseline`` a figure may be and pass."""
    floor = NLL_TOLERANCE_FLOOR if metric == 'nll' else 0.0
    return tolerance * max(abs(baseline), floor)


def passes_guard(figures: dict, baseline: dict, objective: str = GUARDED,
                 tolerance: float = DEFAULT_TOLERANCE, bounds: Optional[dict] = None) -> bool:
    """
    Say whether one method's ``figures`` are not worse than no head's ``baseline``.

    Both are {metric: figure}. Under ``'guarded'`` every metric of
    :data:`GUARDED_METRICS` must be worse by at most ``tolerance`` (:func:`guard_slack`):
    by the upper bound of ``bounds`` ({metric: bound}, :func:`worse_bounds`) when given,
    else by the mean. Under a single objective that metric's mean alone, with no
    tolerance.
    """
    if objective == GUARDED:
        return all((figures[m] - baseline[m] if bounds is None else bounds[m])
                   <= guard_slack(m, baseline[m], tolerance) for m in GUARDED_METRICS)
    return figures[objective] <= baseline[objective]


def pick_admissible(table: list, methods, objective: str = GUARDED,
                    tolerance: float = DEFAULT_TOLERANCE) -> int:
    """
    Return the index of the row of ``table`` to keep: never worse than row 0 (no head).

    Rows are {name, metric: {method: figure}} and, for the guard's bounds, ``bound``
    ({metric: {method: bound}}, :func:`candidate_row`). A row is admissible when, for
    every method, it passes the guard against row 0 (:func:`passes_guard`) and, with
    bounds under ``'guarded'``, its brier-minFDE_M is shown better than no head's for
    one method at least (its bound below 0: a head no better than none on validation is
    not kept for luck it did not show); of those, the one with the lowest mean over the
    methods of the ranking figure (brier-minFDE_M under ``'guarded'``, else the
    objective) wins, ties to the earlier (row 0, no head). Each row gets its ``verdict``
    (:func:`guard_verdict`), the chosen one 'kept'.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f'objective must be one of {OBJECTIVES}, got {objective!r}')
    ranking = 'brier_min_fde' if objective == GUARDED else objective
    best = 0
    for index, row in enumerate(table[1:], start=1):
        row['verdict'], admissible = guard_verdict(row, table[0], methods, objective,
                                                   tolerance)
        if admissible and np.mean([row[ranking][m] for m in methods]) < np.mean(
                [table[best][ranking][m] for m in methods]):
            best = index
    table[0]['verdict'] = 'no head'
    if best:
        table[best]['verdict'] = 'kept'
    return best


def guard_verdict(row: dict, base: dict, methods, objective: str = GUARDED,
                  tolerance: float = DEFAULT_TOLERANCE) -> tuple:
    """
    Say whether ``row`` passes the guard against no head's row ``base``, and why not.

    Returns (verdict, admissible): 'passes', or 'refused: ' and the first figure that
    refuses it, with its bound beside what the tolerance allows ('greedy minFDE bound
    +0.012 > 0.004 m'), or 'refused: no greedy brier gain shown (bound +0.001 >= 0)'.
    """
    metrics = GUARDED_METRICS if objective == GUARDED else (objective,)
    bounds = row.get('bound')
    for method in methods:
        figures = {metric: row[metric][method] for metric in metrics}
        baseline = {metric: base[metric][method] for metric in metrics}
        given = None if bounds is None else {m: bounds[m][method] for m in metrics}
        if passes_guard(figures, baseline, objective, tolerance, given):
            continue
        if objective != GUARDED:
            return f'refused: {method} {METRIC_TITLES[objective]} worse', False
        for metric in metrics:
            worse = figures[metric] - baseline[metric] if given is None else given[metric]
            slack = guard_slack(metric, baseline[metric], tolerance)
            if not worse <= slack:
                what = 'mean' if given is None else 'bound'
                return (f'refused: {method} {METRIC_TITLES[metric]} {what} {worse:+.3g} > '
                        f'{slack:.3g}'), False
    if objective == GUARDED and bounds is not None and GUARD_REQUIRES_GAIN and not any(
            bounds['brier_min_fde'][m] < 0 for m in methods):
        shown = min(bounds['brier_min_fde'][m] for m in methods)
        return f'refused: no brier gain shown (bound {shown:+.3g} >= 0)', False
    return 'passes', True


def fit_temperature(probabilities: np.ndarray, closest: np.ndarray,
                    temperatures=CALIBRATION_TEMPERATURES) -> float:
    """
    Return the temperature of the grid that fits the kept set's probabilities best.

    Best by the mean cross-entropy -log p'_closest of which kept mode is the closest to
    the truth (``closest`` (N,), the outcome the ECE scores), p' the temperature-scaled
    probabilities (N, M) (Guo et al.'s temperature scaling); ties to the one nearest 1.
    """
    logs = log_weights(probabilities)
    grid = np.asarray(temperatures, dtype=np.float64)
    losses = np.empty(len(grid))
    # A few temperatures at a time: (G, N, M) at once grows with the set, 171 times it.
    step = max(1, CALIBRATION_CELLS // max(1, logs.size))
    for first in range(0, len(grid), step):
        scaled = logs[None] / grid[first:first + step, None, None]  # (g, N, M)
        picked = np.take_along_axis(scaled, closest[None, :, None], axis=2)[..., 0]
        with np.errstate(invalid='ignore'):
            losses[first:first + step] = np.nanmean(logsumexp(scaled, axis=2) - picked,
                                                    axis=1)
    losses = np.where(np.isfinite(losses), losses, np.inf)
    order = np.argsort(np.abs(np.log(grid)), kind='stable')  # ties: nearest 1 first
    return float(grid[order[np.argmin(losses[order])]])


def fit_calibration(val: HeadData, probabilities, methods, num_modes: int,
                    nms_distance: float, baseline: dict, objective: str = GUARDED,
                    tolerance: float = DEFAULT_TOLERANCE, sigma_m: float = 1.0,
                    baseline_columns: Optional[dict] = None) -> tuple:
    """
    Fit a temperature per method for the kept sets of ``probabilities`` on ``val``.

    ``probabilities`` as :func:`chunk_weights` takes them (None, an array or a head).
    ``baseline`` is no head's {metric: {method: figure}}, ``baseline_columns`` its
    per-forecast figures {method: {metric: (N,)}} (:func:`kept_columns`; None: the guard
    on the means). A method keeps its temperature when it lowers the kept set's ECE on
    ``val`` and the calibrated figures still pass the guard against no head
    (:func:`passes_guard`); else it gets none. Returns ({method: temperature},
    {method: {metric: figure}} uncalibrated, {method: {metric: figure}} as served,
    calibrated or not).
    """
    calibration, uncalibrated, served, temperatures = {}, {}, {}, {}
    for method, outcome in kept_outcomes(val, probabilities, methods, num_modes,
                                         nms_distance, sigma_m).items():
        uncalibrated[method] = served[method] = figures_of(outcome)
        temperature = fit_temperature(outcome['probabilities'], outcome['closest'])
        if temperature != 1.0:
            temperatures[method] = temperature
    scaled = kept_outcomes(val, probabilities, list(temperatures), num_modes, nms_distance,
                           sigma_m, temperatures) if temperatures else {}
    for method, temperature in temperatures.items():
        columns = {metric: scaled[method][metric] for metric in GUARDED_METRICS}
        figures = figures_of(scaled[method])
        bounds = None if baseline_columns is None else worse_bounds(
            columns, baseline_columns[method], val.groups)
        if figures['ece'] < uncalibrated[method]['ece'] and passes_guard(
                figures, {m: baseline[m][method] for m in GUARDED_METRICS + ('ece',)},
                objective, tolerance, bounds):
            calibration[method], served[method] = temperature, figures
    return calibration, uncalibrated, served


def _figure(value) -> Optional[float]:
    """Return a figure for head.json, whose numbers must be finite: None when it is not."""
    return float(value) if np.isfinite(value) else None


def feature_set_label(groups) -> str:
    """Name a feature set: 'all', or its groups joined by '+'."""
    groups = tuple(g for g in GROUPS if g in groups)
    return 'all' if groups == GROUPS else '+'.join(groups)


def parse_feature_set(text: str) -> tuple:
    """Read a feature set: 'all', or group names joined by '+' or ','; ValueError if unknown."""
    if text == 'all':
        return GROUPS
    groups = tuple(g for g in text.replace(',', '+').split('+') if g)
    unknown = [g for g in groups if g not in GROUPS]
    if unknown or not groups:
        raise ValueError(f'unknown feature groups {unknown or text!r}; known: '
                         f'{", ".join(GROUPS)} (or all)')
    return tuple(g for g in GROUPS if g in groups)


def measured_config(train: HeadData, config: HeadConfig) -> HeadConfig:
    """Return ``config`` with the position scale (RMS local final point) and hash of ``train``."""
    if isinstance(train, HeadData):  # in memory: as it always was, bit for bit
        finals = train.positions[:, :, -1, :] - train.current[:, None, :]
        mean_square = float(np.mean(finals ** 2))
    else:
        # Per forecast, then exactly over forecasts: the same figure however the set is
        # chunked (it may differ from the in-memory mean in the last bit).
        sums, count = [], 0
        for _, chunk in train.chunks():
            finals = chunk.positions[:, :, -1, :] - chunk.current[:, None, :]
            sums.append(np.square(finals).reshape(len(chunk), -1).sum(axis=1))
            count += finals.size
        mean_square = math.fsum(np.concatenate(sums)) / count
    return replace(config, position_scale=float(max(np.sqrt(mean_square), 1e-2)),
                   data_hash=train.digest())


def target_column(key: tuple) -> str:
    """Name the training column of one (target, temperature)."""
    return f'target {key[0]} {key[1]!r}'


def training_columns(train: HeadData, everything: HeadConfig, wanted_keys: list,
                     nms_distance: float, folder: Optional[str]) -> tuple:
    """
    Compute the head's training columns of ``train``, a chunk at a time.

    Columns: ``features`` (N, K, F) of every feature group, ``log_p`` (N, K), and per
    (target, temperature) of ``wanted_keys`` the responsibilities to train towards
    (:func:`target_column`), all float32, in ``folder`` (None: memory). Returns (store,
    {key: (N,) the responsibilities' entropy}).
    """
    store = ColumnStore(folder)
    entropies = {key: [] for key in wanted_keys}
    for _, chunk in train.chunks():
        store.append('features', chunk.features(everything))
        log_p = log_weights(chunk.probabilities).astype(np.float32)
        store.append('log_p', log_p)
        loglik = trajectory_log_likelihood(chunk.positions, chunk.covariances, chunk.truth,
                                           chunk.valid, everything.sigma_m)
        weights_by = {}
        for key in wanted_keys:
            target, temperature = key
            if temperature not in weights_by:
                weights_by[temperature] = posterior(log_p, loglik, temperature)
            wanted = weights_by[temperature] if target == 'posterior' else clustered(
                weights_by[temperature], chunk.positions, chunk.probabilities, nms_distance)
            store.append(target_column(key), wanted.astype(np.float32))
            entropies[key].append(entropy(wanted))
    return store, {key: np.concatenate(parts) for key, parts in entropies.items()}


def window_rows_of(data, store: ColumnStore) -> int:
    """Rows of ``store`` to hold at once: all for a set in memory, else its memory limit's."""
    if isinstance(data, HeadData):
        return len(store)
    return max(1, int(data.memory_bytes // (WORKING_FACTOR * max(1, store.row_bytes()))))


def fit_head(train: HeadData, val: HeadData, config: HeadConfig,
             temperatures=DEFAULT_TEMPERATURES, epochs: int = 30, batch_size: int = 256,
             learning_rate: float = 1e-2, patience: int = 5, seed: int = 0,
             selection_modes: int = 5, nms_distance: float = 1.0,
             criterion: str = 'selected', progress=sys.stderr, methods=None,
             feature_sets=None, hidden_sizes=None, targets=('posterior',),
             objective: str = GUARDED, tolerance: float = DEFAULT_TOLERANCE,
             calibrate: bool = True, scratch: Optional[str] = None,
             choice_table: Optional[list] = None) -> tuple:
    """
    Fit the head; return (head, report), the head an :class:`~wta_pruner.pruner.em_head.EmHead`.

    ``train`` and ``val`` are :class:`HeadData` in memory, or sets held in shards
    (:class:`~wta_pruner.workbench.fleet.ShardedHeadData`), read a chunk at a time
    within their memory limit: then the training columns go to files in a temporary
    folder under ``scratch`` (default: the system's), removed afterwards, and
    training reads them a window at a time (:mod:`~.training_columns`). A set that fits
    its limit is read into memory once and trains as a :class:`HeadData` does.

    ``config.position_scale`` is measured on ``train`` (RMS of the local final points).
    A head is trained for every feature set of ``feature_sets`` (tuples of groups of
    :mod:`wta_pruner.pruner.head_features`; default the config's), head size of
    ``hidden_sizes`` (default the config's) and temperature of ``temperatures``. The
    validation score (``criterion``) is ``'selected'``, the NLL under the
    ``selection_modes`` modes that NMS at ``nms_distance`` keeps (:func:`selected_nll`),
    or ``'mixture'``, the NLL under all K modes; without ``methods`` it chooses the head.
    Each training stops on its own target's soft cross-entropy on ``val``
    (:func:`target_loss`); a candidate no epoch improves is the identity, and its
    ``best_epoch`` in the report is 0. ``targets`` are what the heads are
    trained towards, each a candidate: ``'posterior'``, the paper's E-step
    responsibilities, and ``'clustered'``, the same moved to the mode a selection keeps of
    each group of modes within ``nms_distance`` (:func:`~.em.clustered`).

    With ``methods`` (the selection methods the head will serve, at ``selection_modes``
    and ``nms_distance``), the head is chosen for them instead
    (:func:`choose_for_selection`): among the identity and every head trained, under
    ``objective`` on ``val`` (:func:`pick_admissible`; by default the best
    brier-minFDE_M of those not worse than no head in brier-minFDE_M, minFDE_M and the
    top-M NLL for any method, within ``tolerance``). With ``calibrate``, each method
    then gets a temperature for its kept set's probabilities where that lowers their ECE
    on ``val`` within the same guard (:func:`fit_calibration`, ``config.calibration``).
    The head's ``training`` records the objective, what it was validated for and the
    figures of no head, of the head, and as served (calibrated). ``choice_table``, the
    rows of :func:`cross_validated_table`, chooses the candidate by its out-of-fold
    figures instead (recorded as ``candidates``, those on ``val`` as ``val_candidates``).
    """
    if criterion not in ('selected', 'mixture'):
        raise ValueError(f"criterion must be 'selected' or 'mixture', got {criterion!r}")
    if objective not in OBJECTIVES:
        raise ValueError(f'objective must be one of {OBJECTIVES}, got {objective!r}')
    if not (np.isfinite(tolerance) and tolerance >= 0):
        raise ValueError(f'tolerance must be a finite number >= 0, got {tolerance!r}')
    targets = [targets] if isinstance(targets, str) else list(targets)
    if not targets or any(t not in TARGETS for t in targets):
        raise ValueError(f'targets must be some of {TARGETS}, got {targets!r}')
    started = time.monotonic()
    if len(train) == 0 or len(val) == 0:
        raise ValueError('need forecasts with ground truth in both train and validation')
    train, val = train.in_memory(), val.in_memory()  # a set that fits is read once
    config = measured_config(train, config)
    feature_sets = [config.feature_groups] if not feature_sets else [
        tuple(g for g in GROUPS if g in groups) for groups in feature_sets]
    hidden_sizes = [config.hidden] if not hidden_sizes else list(hidden_sizes)
    # Every group's columns once; each feature set is a choice of columns.
    everything = replace(config, feature_groups=GROUPS)
    # (target, temperature): the responsibilities to train towards, a column each
    wanted_keys = list(dict.fromkeys((target, float(temperature))
                                     for temperature in temperatures for target in targets))
    streamed = not (isinstance(train, HeadData) and isinstance(val, HeadData))
    folder = tempfile.mkdtemp(prefix='wta_pruner_columns_', dir=scratch) if streamed else None
    try:
        store, entropies = training_columns(
            train, everything, wanted_keys, nms_distance,
            None if isinstance(train, HeadData) else os.path.join(folder, 'train'))
        # The validation set's own targets too: each candidate stops on its held-out loss.
        val_store, _ = training_columns(
            val, everything, wanted_keys, nms_distance,
            None if isinstance(val, HeadData) else os.path.join(folder, 'val'))
        val_loglik = None
        if criterion == 'mixture':
            val_loglik = np.concatenate([trajectory_log_likelihood(
                chunk.positions, chunk.covariances, chunk.truth, chunk.valid, config.sigma_m)
                for _, chunk in val.chunks()])
        window_rows = window_rows_of(train, store)
        val_window_rows = window_rows_of(val, val_store)

        def score(new_log_p):
            if criterion == 'mixture':
                return float(np.mean(mixture_nll(new_log_p, val_loglik)))
            return selected_nll(val, np.exp(new_log_p), selection_modes, nms_distance,
                                config.sigma_m)

        def own_target_loss(key):
            # What training minimises, on validation: it falls when a candidate learns
            # anything that carries over, whatever it does to a kept set (the guard's
            # question, asked after training).
            wanted = val_store.whole(target_column(key))
            return lambda new_log_p: target_loss(new_log_p, wanted)
        before = score(val_store.whole('log_p'))
        several = len(feature_sets) > 1 or len(hidden_sizes) > 1
        results = {}
        trained = []  # (name, head, validation score)
        for groups in feature_sets:
            columns = replace(config, feature_groups=groups).columns
            val_inputs = ValidationInputs(val_store, columns, val_window_rows)
            cache = {}  # the feature set's training features, when they are one window
            for hidden in hidden_sizes:
                for key in wanted_keys:
                    target, temperature = key
                    variant = replace(config, temperature=temperature, feature_groups=groups,
                                      hidden=int(hidden))
                    batches = TrainingBatches(store, target_column(key), columns,
                                              window_rows, batch_size, cache)
                    with deterministic_training(seed):
                        head, _, ran = _train_one_seeded(
                            variant, batches, val_inputs, own_target_loss(key), epochs,
                            learning_rate, patience, seed)
                    val_nll = score(val_inputs.log_weights(head))
                    name = f'temperature {temperature:g}'
                    if len(targets) > 1:
                        name = f'{target}, {name}'
                    if several:
                        name = f'{feature_set_label(groups)}, hidden {hidden}, {name}'
                    results[name] = {'val_nll': val_nll,
                                     'entropy_nats': float(np.mean(entropies[key])),
                                     'epochs': ran, 'best_epoch': head.best_epoch,
                                     'temperature': temperature,
                                     'target': target,
                                     'feature_groups': list(groups), 'hidden': int(hidden)}
                    if progress is not None:
                        progress.write(f'{name}: responsibility entropy '
                                       f'{results[name]["entropy_nats"]:.2f} nats, validation '
                                       f'NLL {val_nll:.3f} (before {before:.3f}), {ran} epochs\n')
                    trained.append((name, head.to_head(), val_nll))
        name, head, val_nll = min(trained, key=lambda entry: entry[2])  # ties to the earlier
        training = {'criterion': criterion, 'by_candidate': results,
                    'val_nll_before': before, 'val_nll_after': val_nll,
                    'train_forecasts': len(train), 'val_forecasts': len(val)}
        if methods:
            methods = list(methods)
            candidates = [('identity', None)] + [(n, h) for n, h, _ in trained]
            baseline_columns = {}  # the identity's per-forecast figures, for the calibration
            chosen, table = choose_for_selection(val, candidates, methods, selection_modes,
                                                 nms_distance, objective, tolerance,
                                                 config.sigma_m, baseline_columns)
            if choice_table is not None:  # chosen out of fold (:func:`cross_validated_table`)
                names = [n for n, _ in candidates]
                # A recipe whose saved training never left the identity would be kept as
                # the identity under its name: it is not a choice.
                open_rows = [row for row in choice_table
                             if results.get(row['name'], {}).get('best_epoch', 1) > 0]
                picked = open_rows[pick_admissible(open_rows, methods, objective,
                                                   tolerance)]['name']
                chosen = names.index(picked)
                training['val_candidates'] = table
            name, head = candidates[chosen]
            for row in table[1:] + (choice_table or [])[1:]:
                # a candidate that never left the identity says so
                if results.get(row['name'], {}).get('best_epoch', 1) == 0:
                    verdict = 'passes' if row['verdict'] == 'kept' else row['verdict']
                    row['verdict'] = ('untrained: no epoch beat the identity on its own '
                                      'held-out target; ' + verdict)
            # Its validation NLL was scored when it was trained; the identity's is ``before``.
            val_nll = results[name]['val_nll'] if head is not None else before
            if head is None:  # no candidate helps every method: the weights as they are
                head = EmHead.identity(replace(config, temperature=1.0))
            baseline = {metric: table[0][metric] for metric in GUARDED_METRICS + ('ece',)}
            calibration = {}
            served = {m: {metric: table[chosen][metric][m] for metric in baseline}
                      for m in methods}
            if calibrate:
                calibration, _, served = fit_calibration(
                    val, None if chosen == 0 else head, methods,
                    selection_modes, nms_distance, baseline, objective, tolerance,
                    config.sigma_m, baseline_columns)
            head.config.calibration = calibration
            validation = {}
            for m in methods:
                validation[m] = {}
                for metric in baseline:
                    validation[m].update({
                        f'{metric}_before': _figure(table[0][metric][m]),
                        f'{metric}_head': _figure(table[chosen][metric][m]),
                        f'{metric}_after': _figure(served[m][metric])})
                validation[m]['temperature'] = calibration.get(m, 1.0)
            training.update(
                val_nll_after=val_nll, chosen=name, objective=objective,
                candidates=table if choice_table is None else choice_table,
                tolerance=float(tolerance) if objective == GUARDED else 0.0,
                confidence=GUARD_CONFIDENCE if objective == GUARDED else None,
                validated_for={'methods': methods, 'num_modes': int(selection_modes),
                               'nms_distance_m': float(nms_distance)},
                validation=validation)
            if progress is not None:
                progress.write(f'chosen for {", ".join(methods)} at M={selection_modes} '
                               f'({objective}): {name}\n')
        entry = results.get(name, {'entropy_nats': 0.0, 'epochs': 0, 'target': None})
        training['target'] = entry['target']  # None: the identity
        head.config.training = training
        report = FitReport(temperature=head.config.temperature,
                           entropy_nats=entry['entropy_nats'],
                           val_nll_before=before, val_nll_after=val_nll, by_candidate=results,
                           epochs=entry['epochs'], seconds=time.monotonic() - started,
                           chosen=name, heads={n: h for n, h, _ in trained})
        return head, report
    finally:
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)

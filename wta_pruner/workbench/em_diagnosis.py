"""
What limits the EM head: experiments that tell the candidate causes apart.

On held-out forecasts with ground truth (``fit-em``'s data, split by track into train
and validation the same way) and a test set, each run trains one head for a fixed
number of epochs (no early stopping, so that the table shows what a target teaches
rather than where a stopping rule cut it) and scores the kept sets of every method at
checkpoints, on validation (whether the default guard would let it through,
:func:`~.em_fit.passes_guard`) and on test. The runs, by what they vary:

- ``room``: no head, the weights replaced by the E-step responsibilities computed
  with the test truth (an oracle): how far any reweighting of these modes could go.
- ``targets``: the paper's responsibilities at E-step temperatures, and the clustered
  target (:func:`~.em.clustered`).
- ``capacity``: the head's hidden size.
- ``size``: a quarter of the training tracks.
- ``weights``: the forecaster's weights made uninformative, uniform or with the demo
  generator's multiplicative noise, in train, validation and test alike: whether a head
  recovers what the weights no longer say (the demo's case) where the reference
  forecaster's own weights leave nothing to recover.

Torch (training, imported with :mod:`.em_fit` when a diagnosis runs, so that the
command line's parser reads :data:`EXPERIMENTS` without it) and numpy; no ROS.
"""

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from wta_pruner.pruner.em_head import HeadConfig
from wta_pruner.pruner.weights import log_weights
from wta_pruner.workbench.em import clustered, posterior, trajectory_log_likelihood

EXPERIMENTS = ('room', 'targets', 'capacity', 'size', 'weights')
CHECKPOINTS = (3, 10, 25)
DEMO_WEIGHT_NOISE = 0.6  # the demo generator's (SimulationConfig.weight_noise)


@dataclass(frozen=True)
class Run:
    """One head trained for the diagnosis: its target and what it is trained on."""

    name: str
    target: str = 'posterior'  # or 'clustered'
    temperature: float = 10.0
    hidden: int = 64
    fraction: float = 1.0  # of the training tracks
    weights: str = 'as given'  # or 'uniform', 'noisy'


def runs_of(experiments) -> list:
    """Return the runs of ``experiments`` (names of :data:`EXPERIMENTS`), in order."""
    runs = []
    if 'targets' in experiments:
        runs += [Run(f'posterior T={t:g}', 'posterior', t) for t in (1.0, 10.0, 30.0)]
        runs += [Run(f'clustered T={t:g}', 'clustered', t) for t in (3.0, 30.0)]
    if 'capacity' in experiments:
        runs += [Run(f'{target} T={t:g}, hidden {h}', target, t, hidden=h)
                 for target, t in (('posterior', 10.0), ('clustered', 3.0)) for h in (16, 256)]
    if 'size' in experiments:
        runs += [Run(f'{target} T={t:g}, 25 % of the tracks', target, t, fraction=0.25)
                 for target, t in (('posterior', 10.0), ('clustered', 3.0))]
    if 'weights' in experiments:
        runs += [Run(f'{kind} weights, {target} T={t:g}', target, t, weights=kind)
                 for kind in ('uniform', 'noisy')
                 for target, t in (('posterior', 10.0), ('clustered', 3.0))]
    return runs


def with_weights(data, kind: str, seed: int = 0):
    """Return ``data`` with its weights as given, uniform, or with the demo's noise."""
    if kind == 'as given':
        return data
    if kind == 'uniform':
        weights = np.full_like(data.probabilities, 1.0 / data.probabilities.shape[1])
    elif kind == 'noisy':
        rng = np.random.default_rng(seed)
        weights = data.probabilities * np.exp(
            DEMO_WEIGHT_NOISE * rng.standard_normal(data.probabilities.shape))
        weights /= weights.sum(axis=1, keepdims=True)
    else:
        raise ValueError(f'unknown weights {kind!r}')
    return replace(data, probabilities=weights.astype(data.probabilities.dtype))


def figures_of(data, probabilities: np.ndarray, methods, num_modes: int,
               nms_distance: float, sigma_m: float = 1.0, baseline: Optional[dict] = None):
    """
    Return {method: {metric: figure}} of the kept sets of ``probabilities``.

    With ``baseline`` ({method: per-forecast figures}, :func:`columns_of`), return
    (figures, {method: the guard's bounds}) (:func:`~.em_fit.worse_bounds`).
    """
    from wta_pruner.workbench.em_fit import kept_columns, kept_figures, kept_sets, worse_bounds
    figures, bounds = {}, {}
    for method, kept in kept_sets(data, probabilities, methods, num_modes,
                                  nms_distance).items():
        columns = kept_columns(data, kept, sigma_m)
        figures[method] = kept_figures(data, kept, sigma_m, columns=columns)
        if baseline is not None:
            bounds[method] = worse_bounds(columns, baseline[method], data.groups)
    return figures if baseline is None else (figures, bounds)


def columns_of(data, methods, num_modes: int, nms_distance: float,
               sigma_m: float = 1.0) -> dict:
    """Return no head's per-forecast figures {method: {metric: (N,)}} on ``data``."""
    from wta_pruner.workbench.em_fit import kept_columns, kept_sets
    return {method: kept_columns(data, kept, sigma_m) for method, kept in kept_sets(
        data, data.probabilities, methods, num_modes, nms_distance).items()}


@dataclass
class Diagnosis:
    """Rows {name: {'test': figures, 'val': figures or None, 'passes': {method: bool}}}."""

    settings: dict
    rows: dict = field(default_factory=dict)

    def add(self, name: str, test: dict, val: Optional[dict] = None,
            baseline: Optional[dict] = None, bounds: Optional[dict] = None) -> None:
        """Add a row; with ``val``, no head's figures there and the bounds: the guard."""
        from wta_pruner.workbench.em_fit import passes_guard
        passes = None
        if val is not None and baseline is not None:
            passes = {m: bool(passes_guard(val[m], baseline[m], bounds=bounds[m]))
                      for m in val}
        self.rows[name] = {'test': test, 'val': val, 'passes': passes}


def diagnose(data, test, num_modes: int = 5, nms_distance: float = 1.0,
             methods=('greedy', 'nms'), experiments=EXPERIMENTS, checkpoints=CHECKPOINTS,
             seed: int = 0, val_fraction: float = 0.2, progress=None) -> Diagnosis:
    """
    Run ``experiments`` on ``data`` (split by track) and score on ``test``.

    Every row has the test figures of each method's kept set (brier-minFDE_M,
    minFDE_M, top-M NLL, ECE) and, for heads, their validation figures and whether the
    default guard passes them. Heads are named '<run> @<epochs>'.
    """
    from wta_pruner.workbench.em_fit import split_by_track
    unknown = [e for e in experiments if e not in EXPERIMENTS]
    if unknown:
        raise ValueError(f'unknown experiments {unknown}; known: {", ".join(EXPERIMENTS)}')
    methods = list(methods)
    diagnosis = Diagnosis(settings={'num_modes': num_modes, 'nms_distance_m': nms_distance,
                                    'methods': methods, 'seed': seed,
                                    'checkpoints': list(checkpoints),
                                    'test_forecasts': len(test), 'forecasts': len(data)})
    train_all, val_all = split_by_track(data, val_fraction, seed)
    diagnosis.settings.update(train_forecasts=len(train_all), val_forecasts=len(val_all))
    baselines = {}  # weights kind -> (val figures, test figures, val columns) of no head

    def baseline(kind):
        if kind not in baselines:
            val, tested = with_weights(val_all, kind, seed + 1), with_weights(test, kind, seed + 2)
            baselines[kind] = (figures_of(val, val.probabilities, methods, num_modes,
                                          nms_distance),
                               figures_of(tested, tested.probabilities, methods, num_modes,
                                          nms_distance),
                               columns_of(val, methods, num_modes, nms_distance))
        return baselines[kind]
    diagnosis.add('no head', baseline('as given')[1], baseline('as given')[0])
    if 'room' in experiments:
        log_p = log_weights(test.probabilities)
        loglik = trajectory_log_likelihood(test.positions, test.covariances, test.truth,
                                           test.valid, 1.0)
        for temperature in (1.0, 10.0):
            oracle = posterior(log_p, loglik, temperature)
            diagnosis.add(f'oracle: responsibilities T={temperature:g}',
                          figures_of(test, oracle, methods, num_modes, nms_distance))
        oracle = clustered(posterior(log_p, loglik, 1.0), test.positions, test.probabilities,
                           nms_distance)
        diagnosis.add('oracle: clustered T=1', figures_of(test, oracle, methods, num_modes,
                                                          nms_distance))
    for kind in ('uniform', 'noisy'):
        if 'weights' in experiments:
            diagnosis.add(f'{kind} weights, no head', baseline(kind)[1], baseline(kind)[0])
    for run in runs_of(experiments):
        if progress is not None:
            progress.write(f'diagnosis: {run.name}\n')
        _train_run(run, train_all, val_all, test, baseline(run.weights), diagnosis,
                   methods, num_modes, nms_distance, checkpoints, seed)
    return diagnosis


def _train_run(run: Run, train_all, val_all, test,
               baseline: tuple, diagnosis: Diagnosis, methods, num_modes: int,
               nms_distance: float, checkpoints, seed: int) -> None:
    """
    Train ``run``'s head for the last checkpoint; add a row at every checkpoint.

    ``baseline``: no head's (val figures, test figures, val per-forecast figures).
    """
    import torch
    from wta_pruner.workbench.em_fit import (GUARDED_METRICS, measured_config, split_by_track,
                                             train_head)
    val_baseline, _, val_columns = baseline
    train = with_weights(train_all, run.weights, seed)
    val = with_weights(val_all, run.weights, seed + 1)
    tested = with_weights(test, run.weights, seed + 2)
    if run.fraction < 1.0:
        train, _ = split_by_track(train, 1.0 - run.fraction, seed)
    config = measured_config(train, HeadConfig(
        num_modes=train.probabilities.shape[1], num_steps=train.positions.shape[2],
        step_s=train.step_s, hidden=run.hidden))
    log_p = log_weights(train.probabilities)
    loglik = trajectory_log_likelihood(train.positions, train.covariances, train.truth,
                                       train.valid, config.sigma_m)
    wanted = posterior(log_p, loglik, run.temperature)
    if run.target == 'clustered':
        wanted = clustered(wanted, train.positions, train.probabilities, nms_distance)
    features = torch.from_numpy(train.features(config))
    val_features = torch.from_numpy(val.features(config))
    val_log_p = torch.from_numpy(log_weights(val.probabilities).astype(np.float32))
    test_features = torch.from_numpy(tested.features(config))
    test_log_p = torch.from_numpy(log_weights(tested.probabilities).astype(np.float32))

    def checkpoint(epoch, head):
        if epoch not in checkpoints:
            return
        with torch.no_grad():
            val_p = torch.softmax(head(val_features, val_log_p), dim=1).numpy()
            test_p = torch.softmax(head(test_features, test_log_p), dim=1).numpy()
        val_figures, bounds = figures_of(val, val_p, methods, num_modes, nms_distance,
                                         baseline=val_columns)
        diagnosis.add(f'{run.name} @{epoch}',
                      figures_of(tested, test_p, methods, num_modes, nms_distance),
                      val_figures,
                      {m: {k: val_baseline[m][k] for k in GUARDED_METRICS} for m in methods},
                      bounds)
    last = max(checkpoints)
    # No stopping: the score never improves and the patience outlasts the epochs.
    train_head(config, features, torch.from_numpy(log_p.astype(np.float32)),
               torch.from_numpy(wanted.astype(np.float32)), val_features, val_log_p,
               lambda _: 0.0, last, 256, 1e-2, last + 1, seed, on_epoch=checkpoint)


# The columns of the printed table per method: (metric, title, format).
DIAGNOSIS_COLUMNS = (('brier_min_fde', 'brier', '.3f'), ('min_fde', 'minFDE', '.3f'),
                     ('nll', 'NLL', '.1f'), ('ece', 'ECE', '.3f'))

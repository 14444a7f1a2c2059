"""
The paper's one-step EM: finetune a probability head inside the forecaster.

"A two-layer perceptron head is added to the mode probability head for one-step EM,
which is finetuned over training data": the forecaster's body, trajectories and
covariances stay frozen; a two-layer MLP on the body's features adds a correction to
the mode logits (:meth:`WtaForecaster.add_em_head`), trained with the soft
cross-entropy against the E-step responsibilities w_k of the model's own Gaussians on
the training windows (temperature dividing the log-likelihood, as in
:mod:`wta_pruner.workbench.em`). Which temperature, if any, is kept is chosen as for
the message-only head: under the same objective on the validation windows, by default
the best brier-minFDE_M of those not worse than no head in brier-minFDE_M, minFDE_M and
the top-M NLL for any served method (:func:`wta_pruner.workbench.em_fit.pick_admissible`).

Unlike the node's head this one sees the forecaster's internal features, which a
ForecastArray does not carry: the comparison says what the message-only restriction
costs.
"""

import copy

import numpy as np
import torch

from wta_pruner.pruner.em_head import GUARDED
from wta_pruner.workbench.em import posterior
from wta_pruner.workbench.em_fit import (candidate_row, DEFAULT_TOLERANCE, HeadData,
                                         pick_admissible)
from wta_pruner.workbench.forecaster import gaussian_nll, predict, prepare, WtaForecaster
from wta_pruner.workbench.head_model import soft_cross_entropy
from wta_pruner.workbench.reproducible import deterministic_training

DEFAULT_TEMPERATURES = (1.0, 3.0, 10.0)


def _frozen_outputs(model: WtaForecaster, windows) -> tuple:
    """Body features (W, hidden), log-weights (W, K), trajectory log-likelihoods (W, K)."""
    data = prepare(*windows, model.config)
    with torch.no_grad():
        hidden = model.body(data.features)
        means, log_sigma, rho, logits = model(data.features)
        # Of the residual target under each mode's Gaussian, per trajectory (nats).
        loglik = -gaussian_nll(data.targets[:, None], means, log_sigma, rho).sum(-1)
    base = logits if model.em_head is None else logits - model.em_head(hidden)
    return hidden, torch.log_softmax(base, dim=1), loglik


def head_data_of_windows(model: WtaForecaster, windows) -> HeadData:
    """Return the model's forecasts of (history, future) windows and their truth."""
    history, future = windows
    positions, covariances, probabilities = predict(model, history)
    heading = np.arctan2(*(history[:, -1] - history[:, -2])[:, ::-1].T)
    return HeadData(positions=positions, probabilities=probabilities, covariances=covariances,
                    truth=future, valid=np.ones(future.shape[:2], bool),
                    current=history[:, -1], headings=heading,
                    groups=np.arange(len(history)).astype(str), step_s=model.config.step_s)


def finetune_em(model: WtaForecaster, train_windows, temperature: float = 1.0,
                hidden: int = 64, epochs: int = 10, batch_size: int = 512,
                learning_rate: float = 1e-3, seed: int = 0) -> WtaForecaster:
    """Return a copy of ``model`` with an EM head finetuned at ``temperature``."""
    tuned = copy.deepcopy(model)
    with deterministic_training(seed):  # seeds the new head's first layer too
        tuned.add_em_head(hidden)
        features, log_p, loglik = _frozen_outputs(model, train_windows)
        targets = torch.from_numpy(posterior(log_p.numpy(), loglik.numpy(), temperature)
                                   .astype(np.float32))
        optimiser = torch.optim.Adam(tuned.em_head.parameters(), lr=learning_rate)
        rng = np.random.default_rng(seed)
        for _ in range(epochs):
            order = torch.as_tensor(rng.permutation(len(features)))
            for start in range(0, len(order), batch_size):
                index = order[start:start + batch_size]
                loss = soft_cross_entropy(log_p[index] + tuned.em_head(features[index]),
                                          targets[index])
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
    tuned.eval()
    return tuned


def finetune_for_selection(model: WtaForecaster, train_windows, val_windows, methods,
                           num_modes: int = 5, nms_distance: float = 1.0,
                           temperatures=DEFAULT_TEMPERATURES, hidden: int = 64,
                           epochs: int = 10, seed: int = 0, objective: str = GUARDED,
                           tolerance: float = DEFAULT_TOLERANCE) -> tuple:
    """
    Finetune at every temperature, keep what serves ``methods`` best on validation.

    Chosen under ``objective`` (:func:`~wta_pruner.workbench.em_fit.pick_admissible`).
    Returns (model, record): the model (the input one when no finetune helped every
    method) and what was chosen, with every candidate's validation scores.
    """
    val = head_data_of_windows(model, val_windows)
    candidates = [('identity', model)]
    for temperature in temperatures:
        candidates.append((f'temperature {temperature:g}',
                           finetune_em(model, train_windows, temperature, hidden, epochs,
                                       seed=seed)))
    baseline = {}  # no head's per-window figures, for the guard's bounds
    table = [candidate_row(name, val, predict(tuned, val_windows[0])[2], methods, num_modes,
                           nms_distance, baseline=baseline) for name, tuned in candidates]
    chosen = pick_admissible(table, methods, objective, tolerance)
    record = {'chosen': candidates[chosen][0], 'candidates': table, 'objective': objective,
              'tolerance': float(tolerance) if objective == GUARDED else 0.0,
              'validated_for': {'methods': list(methods), 'num_modes': int(num_modes),
                                'nms_distance_m': float(nms_distance)},
              'temperatures': [float(t) for t in temperatures], 'em_hidden': int(hidden),
              'epochs': int(epochs)}
    return candidates[chosen][1], record

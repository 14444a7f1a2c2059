"""
The reference upstream: a K-mode trajectory forecaster trained with winner-take-all.

The network sees an agent's observed history in its own frame (origin at the last
observed position, x along the last displacement) and predicts, for each of K modes
and T future steps, a mean position, (sigma_x, sigma_y, rho) and a mode logit. Means
are residuals on a constant-velocity extrapolation, and inputs and outputs are divided
by scales measured on the training data, so the same network trains on 1 m/s
pedestrians and 35 m/s vehicles. The output layer starts from K fanned-out anchors so
that each mode begins somewhere else and WTA has many modes to give wins to.

WTA loss, as in the paper: the winner is the mode with the smallest mean displacement
to the ground truth over the whole horizon; the loss is the Gaussian NLL of the winner
plus the cross-entropy of the logits on the winner's index. Torch on the CPU; no ROS.
"""

from dataclasses import asdict, dataclass
import math
import os
import sys
import time
from typing import Optional

import numpy as np
import torch
from torch import nn

from wta_pruner.pruner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from wta_pruner.workbench.reproducible import deterministic_training

FORMAT_VERSION = 1
CONFIG_FILE = 'config.json'
LOG_SIGMA_RANGE = (-5.0, 3.0)
RHO_LIMIT = 0.9
ALIVE_WARNING_FRACTION = 0.25


@dataclass
class ForecasterConfig:
    """Shapes, scales and training settings; saved beside the weights."""

    history_steps: int = 8
    future_steps: int = 12
    step_s: float = 0.4
    num_modes: int = 64
    hidden: int = 256
    input_scale: float = 1.0
    output_scale: float = 1.0
    agent_type: int = 2
    # The paper's one-step EM: a two-layer perceptron on the body's features adding a
    # correction to the mode logits, finetuned with the E-step responsibilities
    # (:mod:`wta_pruner.workbench.finetune`); 0: none.
    em_hidden: int = 0
    format_version: int = FORMAT_VERSION


@dataclass
class TrainingReport:
    """What training did, for the user and for tests."""

    epochs_run: int
    best_epoch: int
    train_loss: list
    val_loss: list
    alive_modes: int
    win_counts: list
    seconds: float
    warning: str = ''


def local_frames(history: np.ndarray) -> tuple:
    """
    Return each agent's frame: origin (B, 2) and rotation (B, 2, 2), local to world.

    The x axis follows the last displacement, or the whole history's displacement
    when the agent stood still at the end, or the world x axis when it never moved.
    """
    last = history[:, -1] - history[:, -2]
    whole = history[:, -1] - history[:, 0]
    direction = np.where((np.linalg.norm(last, axis=1) > 1e-3)[:, None], last, whole)
    heading = np.where(np.linalg.norm(direction, axis=1) > 1e-3,
                       np.arctan2(direction[:, 1], direction[:, 0]), 0.0)
    c, s = np.cos(heading), np.sin(heading)
    rotation = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return history[:, -1].copy(), rotation


def to_local(points: np.ndarray, origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """World points (B, ..., 2) into each agent's frame."""
    shape = (points.shape[0],) + (1,) * (points.ndim - 2) + (2,)
    centred = points - origin.reshape(shape)
    return np.einsum('bji,b...j->b...i', rotation, centred)


def to_world(points: np.ndarray, origin: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Local points (B, ..., 2) back into the world frame."""
    shape = (points.shape[0],) + (1,) * (points.ndim - 2) + (2,)
    return np.einsum('bij,b...j->b...i', rotation, points) + origin.reshape(shape)


def constant_velocity(local_history: np.ndarray, future_steps: int) -> np.ndarray:
    """Extrapolate the last displacement of local histories (B, H, 2): (B, T, 2)."""
    velocity = local_history[:, -1] - local_history[:, -2]
    return velocity[:, None, :] * np.arange(1, future_steps + 1)[None, :, None]


def _features(local_history: np.ndarray, input_scale: float) -> np.ndarray:
    steps = np.diff(local_history, axis=1)
    return np.concatenate([local_history.reshape(len(local_history), -1),
                           steps.reshape(len(local_history), -1)], axis=1) / input_scale


class WtaForecaster(nn.Module):
    """A two-hidden-layer MLP from the local history to K Gaussian trajectory modes."""

    def __init__(self, config: ForecasterConfig, seed: int = 0) -> None:
        super().__init__()
        self.config = config
        inputs = 2 * config.history_steps + 2 * (config.history_steps - 1)
        k, t = config.num_modes, config.future_steps
        self.body = nn.Sequential(nn.Linear(inputs, config.hidden), nn.ReLU(),
                                  nn.Linear(config.hidden, config.hidden), nn.ReLU())
        self.head = nn.Linear(config.hidden, k * t * 5 + k)
        generator = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            bias = torch.zeros(k, t, 5)
            # Fanned-out anchors: mode k drifts from the constant-velocity path along
            # its own direction, growing with the horizon.
            anchors = torch.randn(k, 2, generator=generator)
            growth = torch.arange(1, t + 1, dtype=torch.float32) / t
            bias[:, :, :2] = anchors[:, None, :] * growth[None, :, None]
            self.head.bias[:k * t * 5] = bias.reshape(-1)
            self.head.bias[k * t * 5:] = 0.0
        self.em_head = None
        if config.em_hidden:
            self.add_em_head(config.em_hidden)

    def add_em_head(self, hidden: int) -> None:
        """Add the EM probability head, at zero correction (the model's own weights)."""
        self.config.em_hidden = int(hidden)
        self.em_head = nn.Sequential(nn.Linear(self.config.hidden, hidden), nn.ReLU(),
                                     nn.Linear(hidden, self.config.num_modes))
        with torch.no_grad():
            self.em_head[2].weight.zero_()
            self.em_head[2].bias.zero_()

    def forward(self, features: torch.Tensor) -> tuple:
        """Map features (B, F) to residual means, log sigmas, rho (all normalised), logits."""
        k, t = self.config.num_modes, self.config.future_steps
        hidden = self.body(features)
        out = self.head(hidden)
        trajectories = out[:, :k * t * 5].reshape(-1, k, t, 5)
        logits = out[:, k * t * 5:]
        if self.em_head is not None:
            logits = logits + self.em_head(hidden)
        log_sigma = trajectories[..., 2:4].clamp(*LOG_SIGMA_RANGE)
        rho = RHO_LIMIT * torch.tanh(trajectories[..., 4])
        return trajectories[..., :2], log_sigma, rho, logits


def gaussian_nll(target: torch.Tensor, mean: torch.Tensor, log_sigma: torch.Tensor,
                 rho: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of 2D points under bivariate Gaussians, per point."""
    sigma = log_sigma.exp()
    dx = (target[..., 0] - mean[..., 0]) / sigma[..., 0]
    dy = (target[..., 1] - mean[..., 1]) / sigma[..., 1]
    one_minus = 1.0 - rho * rho
    quadratic = (dx * dx + dy * dy - 2.0 * rho * dx * dy) / one_minus
    return (0.5 * quadratic + log_sigma.sum(-1) + 0.5 * torch.log(one_minus)
            + math.log(2.0 * math.pi))


def wta_loss(target: torch.Tensor, means: torch.Tensor, log_sigma: torch.Tensor,
             rho: torch.Tensor, logits: torch.Tensor) -> tuple:
    """WTA loss (mean over the batch) and the winner of every sample."""
    displacement = (means - target[:, None]).norm(dim=-1).mean(dim=-1)  # (B, K)
    winners = displacement.argmin(dim=1)
    rows = torch.arange(len(target))
    nll = gaussian_nll(target, means[rows, winners], log_sigma[rows, winners],
                       rho[rows, winners]).sum(dim=-1)
    classification = nn.functional.cross_entropy(logits, winners)
    return nll.mean() + classification, winners


@dataclass
class PreparedWindows:
    """Model inputs and targets of a set of windows, in normalised local units."""

    features: torch.Tensor
    targets: torch.Tensor


def measure_scales(history: np.ndarray, future: np.ndarray) -> tuple:
    """RMS of local histories and of future residuals on constant velocity."""
    origin, rotation = local_frames(history)
    local_history = to_local(history, origin, rotation)
    residual = to_local(future, origin, rotation) - constant_velocity(local_history,
                                                                      future.shape[1])
    input_scale = float(np.sqrt(np.mean(_features(local_history, 1.0) ** 2)))
    output_scale = float(np.sqrt(np.mean(residual ** 2)))
    return max(input_scale, 1e-2), max(output_scale, 1e-2)


def prepare(history: np.ndarray, future: Optional[np.ndarray],
            config: ForecasterConfig) -> PreparedWindows:
    """Turn world windows into normalised features and residual targets."""
    origin, rotation = local_frames(history)
    local_history = to_local(history, origin, rotation)
    features = torch.as_tensor(_features(local_history, config.input_scale), dtype=torch.float32)
    targets = torch.zeros(0)
    if future is not None:
        residual = to_local(future, origin, rotation) - constant_velocity(
            local_history, config.future_steps)
        targets = torch.as_tensor(residual / config.output_scale, dtype=torch.float32)
    return PreparedWindows(features, targets)


def _progress(epoch: int, epochs: int, train_loss: float, val_loss: float,
              started: float, stream) -> None:
    width = 30
    done = int(width * epoch / epochs)
    stream.write(f'\r[{"#" * done}{"." * (width - done)}] epoch {epoch}/{epochs} '
                 f'train {train_loss:.3f} val {val_loss:.3f} {time.monotonic() - started:.0f}s')
    stream.flush()


def win_counts(model: WtaForecaster, data: PreparedWindows, batch: int = 2048) -> np.ndarray:
    """How often each mode wins on ``data``."""
    counts = np.zeros(model.config.num_modes, dtype=np.int64)
    with torch.no_grad():
        for start in range(0, len(data.features), batch):
            means, log_sigma, rho, logits = model(data.features[start:start + batch])
            _, winners = wta_loss(data.targets[start:start + batch], means, log_sigma, rho,
                                  logits)
            counts += np.bincount(winners.numpy(), minlength=model.config.num_modes)
    return counts


def evaluate_loss(model: WtaForecaster, data: PreparedWindows, batch: int = 2048) -> float:
    """Mean WTA loss over ``data``."""
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(data.features), batch):
            loss, _ = wta_loss(data.targets[start:start + batch],
                               *model(data.features[start:start + batch]))
            total += float(loss) * len(data.features[start:start + batch])
    return total / max(len(data.features), 1)


def train_forecaster(train, val, config: ForecasterConfig, epochs: int = 60,
                     batch_size: int = 256, learning_rate: float = 1e-3, patience: int = 10,
                     seed: int = 0, progress=sys.stderr) -> tuple:
    """
    Train on (history, future) window arrays; early stopping on the validation loss.

    ``train`` and ``val`` are pairs of world arrays (W, H, 2) and (W, T, 2). The input
    and output scales are measured on ``train`` and stored in the returned config.
    The same weights for a seed, whatever else runs on the machine
    (:func:`wta_pruner.workbench.reproducible.deterministic_training`). Returns (model,
    config, report).
    """
    if len(train[0]) == 0 or len(val[0]) == 0:
        raise ValueError('need at least one training and one validation window')
    with deterministic_training(seed):
        return _train_forecaster(train, val, config, epochs, batch_size, learning_rate,
                                 patience, seed, progress)


def _train_forecaster(train, val, config, epochs, batch_size, learning_rate, patience, seed,
                      progress) -> tuple:
    rng = np.random.default_rng(seed)
    input_scale, output_scale = measure_scales(*train)
    config = ForecasterConfig(**{**asdict(config), 'input_scale': input_scale,
                                 'output_scale': output_scale})
    model = WtaForecaster(config, seed=seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=learning_rate)
    train_data, val_data = prepare(*train, config), prepare(*val, config)
    best = (float('inf'), 0, None)
    train_losses, val_losses = [], []
    started = time.monotonic()
    for epoch in range(1, epochs + 1):
        model.train()
        order = torch.as_tensor(rng.permutation(len(train_data.features)))
        running = 0.0
        for start in range(0, len(order), batch_size):
            index = order[start:start + batch_size]
            loss, _ = wta_loss(train_data.targets[index], *model(train_data.features[index]))
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            running += loss.item() * len(index)
        model.eval()
        train_losses.append(running / len(order))
        val_losses.append(evaluate_loss(model, val_data))
        if progress is not None:
            _progress(epoch, epochs, train_losses[-1], val_losses[-1], started, progress)
        if val_losses[-1] < best[0]:
            best = (val_losses[-1], epoch, {k: v.clone() for k, v in model.state_dict().items()})
        elif epoch - best[1] >= patience:
            break
    if progress is not None:
        progress.write('\n')
    model.load_state_dict(best[2])
    counts = win_counts(model, val_data)
    alive = int((counts > 0).sum())
    warning = ''
    if alive < ALIVE_WARNING_FRACTION * config.num_modes:
        warning = (f'only {alive} of {config.num_modes} modes win any validation sample: '
                   'the WTA model collapsed onto few modes')
    report = TrainingReport(epochs_run=len(train_losses), best_epoch=best[1],
                            train_loss=train_losses, val_loss=val_losses, alive_modes=alive,
                            win_counts=counts.tolist(), seconds=time.monotonic() - started,
                            warning=warning)
    return model, config, report


def covariance_to_world(log_sigma: np.ndarray, rho: np.ndarray, rotation: np.ndarray,
                        scale: float) -> np.ndarray:
    """Local (log sigma, rho) to world [sigma_x, sigma_y, rho] (B, K, T, 3)."""
    sigma = np.exp(log_sigma) * scale
    sx, sy = sigma[..., 0], sigma[..., 1]
    local = np.stack([np.stack([sx * sx, rho * sx * sy], -1),
                      np.stack([rho * sx * sy, sy * sy], -1)], -2)
    world = np.einsum('bij,bktjl,bml->bktim', rotation, local, rotation)
    wx = np.sqrt(world[..., 0, 0])
    wy = np.sqrt(world[..., 1, 1])
    return np.stack([wx, wy, np.clip(world[..., 0, 1] / (wx * wy), -0.999, 0.999)], -1)


def predict(model: WtaForecaster, history: np.ndarray) -> tuple:
    """Forecast world histories (B, H, 2): positions (B, K, T, 2), covs, probabilities."""
    config = model.config
    history = np.asarray(history, dtype=np.float64)
    origin, rotation = local_frames(history)
    local_history = to_local(history, origin, rotation)
    features = torch.as_tensor(_features(local_history, config.input_scale), dtype=torch.float32)
    with torch.no_grad():
        means, log_sigma, rho, logits = model(features)
    local = (means.numpy().astype(np.float64) * config.output_scale
             + constant_velocity(local_history, config.future_steps)[:, None])
    positions = to_world(local, origin, rotation)
    covariances = covariance_to_world(log_sigma.numpy().astype(np.float64),
                                      rho.numpy().astype(np.float64), rotation,
                                      config.output_scale)
    probabilities = torch.softmax(logits, dim=1).numpy().astype(np.float64)
    return positions, covariances, probabilities


def save_model(model: WtaForecaster, directory: str, extra: Optional[dict] = None) -> None:
    """Write the model as a checkpoint folder: ``config.json`` and ``weights.npz``."""
    save_checkpoint(directory, CONFIG_FILE, asdict(model.config),
                    {name: tensor.detach().cpu().numpy()
                     for name, tensor in model.state_dict().items()}, extra)


def load_model(directory: str) -> WtaForecaster:
    """Load a model folder without executing code from it; CheckpointError if unsafe."""
    config_path = os.path.join(directory, CONFIG_FILE)

    def make_config(record: dict) -> ForecasterConfig:
        try:
            config = ForecasterConfig(**record['config'])
        except (ValueError, KeyError, TypeError) as error:
            raise CheckpointError(f'{config_path}: not a forecaster config ({error})'
                                  ) from None
        if config.format_version != FORMAT_VERSION:
            raise CheckpointError(f'{config_path}: format version {config.format_version}, '
                                  f'this build reads {FORMAT_VERSION}')
        return config

    def array_shapes(config: ForecasterConfig) -> dict:
        return {name: tuple(tensor.shape)
                for name, tensor in WtaForecaster(config).state_dict().items()}
    config, arrays = load_checkpoint(directory, CONFIG_FILE, 'a forecaster model',
                                     make_config, array_shapes)
    model = WtaForecaster(config)
    # Names and shapes were checked against a model of this config before reading.
    model.load_state_dict({name: torch.from_numpy(array) for name, array in arrays.items()})
    model.eval()
    return model

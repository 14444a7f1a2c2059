"""
The one-step-EM probability head: new mode weights from what a forecast message carries.

Per mode the head sees its trajectory in the agent's frame (a few steps, scaled), its
original log-weight (centred per agent), its rank, and how much weight the modes ending
near it carry (Gaussian kernels on final-point distance at a few radii). A two-layer MLP
shared by all modes maps these to a correction d_k, and the new logits are
log p_k + d_k: the head is equivariant to the order of the modes, never moves a
trajectory, and gives back the original weights when its correction is zero.

It is trained with the soft cross-entropy -sum_k w_k log p'_k against the E-step
responsibilities w (:mod:`wta_pruner.core.em`). Torch on the CPU; no ROS.
"""

from dataclasses import asdict, dataclass, field
import hashlib
import json
import os
from typing import Optional

import numpy as np
import torch
from torch import nn

from wta_pruner.core.em import log_weights

FORMAT_VERSION = 1
FEATURE_SET = 'local-trajectory+log-weight+rank+density-v1'
TRAJECTORY_SAMPLES = 6


@dataclass
class HeadConfig:
    """What the head was built and trained for; saved in the head file."""

    num_modes: int = 64
    num_steps: int = 12
    step_s: float = 0.4
    hidden: int = 64
    position_scale: float = 1.0
    density_radii_m: tuple = (0.5, 1.0, 2.0, 4.0)
    temperature: float = 1.0
    sigma_m: float = 1.0
    feature_set: str = FEATURE_SET
    data_hash: str = ''
    format_version: int = FORMAT_VERSION
    training: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Refuse settings the features cannot be built with."""
        if not self.density_radii_m or min(self.density_radii_m) <= 0:
            raise ValueError(f'density_radii_m must be positive, got {self.density_radii_m}')

    @property
    def num_features(self) -> int:
        """Features per mode."""
        return 2 * TRAJECTORY_SAMPLES + 2 + len(self.density_radii_m)


class HeadError(ValueError):
    """A head file that is missing, corrupt, tampered with, or does not fit a forecast."""


def sample_steps(num_steps: int) -> np.ndarray:
    """Return the step indices the head looks at: evenly spaced, always the last."""
    return np.unique(np.linspace(0, num_steps - 1, TRAJECTORY_SAMPLES).round().astype(int))


def _ranks(probabilities: np.ndarray) -> np.ndarray:
    """Rank (N, K) of every mode by decreasing weight, ties to the lower index: 0 is first."""
    order = np.argsort(-probabilities, axis=1, kind='stable')
    ranks = np.empty_like(order)
    np.put_along_axis(ranks, order, np.arange(order.shape[1])[None, :], axis=1)
    return ranks


def kernel_densities(finals: np.ndarray, weights: np.ndarray, radii) -> np.ndarray:
    """
    Return sum_j w_j exp(-|f_i - f_j|^2 / (2 r^2)) for every mode i and radius r: (N, K, R).

    ``finals`` (N, K, 2) and ``weights`` (N, K). The K x K kernel is built once per radius
    in float32, in place, and the weighted sum over j is one batched matrix product.
    """
    finals = np.asarray(finals, dtype=np.float32)
    squared = finals[:, :, None, 0] - finals[:, None, :, 0]
    dy = finals[:, :, None, 1] - finals[:, None, :, 1]
    squared *= squared
    dy *= dy
    squared += dy
    column = np.asarray(weights, dtype=np.float32)[:, :, None]
    kernel = dy  # reused as the buffer of every radius
    density = np.empty(finals.shape[:2] + (len(radii),), dtype=np.float32)
    for index, radius in enumerate(radii):
        np.multiply(squared, np.float32(-0.5 / (radius * radius)), out=kernel)
        # exp is several times slower where its result would be subnormal; below
        # exp(-80) ~ 2e-35 nothing adds to a density anyway.
        np.maximum(kernel, np.float32(-80.0), out=kernel)
        np.exp(kernel, out=kernel)
        density[:, :, index] = np.matmul(kernel, column)[..., 0]
    return density


def head_features(positions: np.ndarray, probabilities: np.ndarray, current: np.ndarray,
                  headings: np.ndarray, config: HeadConfig) -> np.ndarray:
    """
    Build the (N, K, F) per-mode features of forecasts (N, K, T, 2), in float32.

    ``current`` (N, 2) and ``headings`` (N,) are the agents' poses (current_pose).
    """
    num_agents, num_modes = probabilities.shape
    # The few sampled steps are centred in float64 (map coordinates far from the origin
    # would lose millimetres to metres in float32), then everything is float32.
    c, s = np.cos(headings).astype(np.float32), np.sin(headings).astype(np.float32)
    steps = sample_steps(positions.shape[2])
    centred = (positions[:, :, steps, :] - np.asarray(current, dtype=np.float64)[:, None, None, :]
               ).astype(np.float32)
    local_x = c[:, None, None] * centred[..., 0] + s[:, None, None] * centred[..., 1]
    local_y = -s[:, None, None] * centred[..., 0] + c[:, None, None] * centred[..., 1]
    features = np.zeros((num_agents, num_modes, config.num_features), dtype=np.float32)
    trajectory = features[:, :, :2 * TRAJECTORY_SAMPLES].reshape(
        num_agents, num_modes, TRAJECTORY_SAMPLES, 2)  # fewer steps than samples: zeros
    trajectory[:, :, :len(steps), 0] = local_x / config.position_scale
    trajectory[:, :, :len(steps), 1] = local_y / config.position_scale
    logs = log_weights(probabilities)
    column = 2 * TRAJECTORY_SAMPLES
    features[:, :, column] = logs - logs.mean(axis=1, keepdims=True)
    features[:, :, column + 1] = _ranks(probabilities) / num_modes
    # Weight near each mode, in units of a uniform mode's weight (about 1 when alone).
    # Distances do not change with the origin: the final points about the agent (the last
    # sampled step is always the final one), as centred above, keep their precision.
    features[:, :, column + 2:] = kernel_densities(centred[:, :, -1, :],
                                                   np.exp(logs) * num_modes,
                                                   config.density_radii_m)
    return features


class ProbabilityHead(nn.Module):
    """Two-layer MLP shared across modes: correction d_k added to log p_k."""

    def __init__(self, config: HeadConfig) -> None:
        super().__init__()
        self.config = config
        self.mlp = nn.Sequential(nn.Linear(config.num_features, config.hidden), nn.ReLU(),
                                 nn.Linear(config.hidden, 1))
        with torch.no_grad():
            # Start at the identity: zero correction gives back the original weights.
            self.mlp[2].weight.zero_()
            self.mlp[2].bias.zero_()

    def forward(self, features: torch.Tensor, log_probabilities: torch.Tensor) -> torch.Tensor:
        """Map (N, K, F) features and (N, K) log-weights to new logits (N, K)."""
        return log_probabilities + self.mlp(features)[..., 0]


def check_fits(config: HeadConfig, num_modes: int, num_steps: int) -> Optional[str]:
    """Return why forecasts of this K and T do not fit the head, or None."""
    if num_modes != config.num_modes or num_steps != config.num_steps:
        return (f'head is for K={config.num_modes}, T={config.num_steps}; forecast has '
                f'K={num_modes}, T={num_steps}')
    return None


def rescore(head: ProbabilityHead, positions: np.ndarray, probabilities: np.ndarray,
            current: np.ndarray, headings: np.ndarray) -> np.ndarray:
    """Return the head's weights (N, K), rows summing to 1; HeadError if K or T differ."""
    problem = check_fits(head.config, probabilities.shape[1], positions.shape[2])
    if problem:
        raise HeadError(problem)
    features = torch.from_numpy(head_features(positions, probabilities, current, headings,
                                              head.config))
    logs = torch.from_numpy(log_weights(probabilities).astype(np.float32))
    with torch.no_grad():
        return torch.softmax(head(features, logs), dim=1).numpy().astype(np.float64)


def soft_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Return -sum_k w_k log softmax(logits)_k, averaged over agents."""
    return -(targets * torch.log_softmax(logits, dim=1)).sum(dim=1).mean()


def _sha256(path: str) -> str:
    with open(path, 'rb') as stream:
        return hashlib.sha256(stream.read()).hexdigest()


def save_head(head: ProbabilityHead, path: str) -> None:
    """Write the head as a folder: weights (tensors only) and a JSON config with hash."""
    os.makedirs(path, exist_ok=True)
    weights = os.path.join(path, 'weights.pt')
    torch.save(head.state_dict(), weights)
    record = {'config': asdict(head.config), 'weights_sha256': _sha256(weights)}
    with open(os.path.join(path, 'head.json'), 'w', encoding='utf-8') as stream:
        json.dump(record, stream, indent=2)


def load_head(path: str) -> ProbabilityHead:
    """Load a head folder without executing code from it; HeadError with one line if bad."""
    config_path = os.path.join(path, 'head.json')
    weights = os.path.join(path, 'weights.pt')
    for required in (config_path, weights):
        if not os.path.isfile(required):
            raise HeadError(f'{path}: not an EM head (missing {os.path.basename(required)})')
    try:
        with open(config_path, encoding='utf-8') as stream:
            record = json.load(stream)
        values = record['config']
        values['density_radii_m'] = tuple(values['density_radii_m'])
        config = HeadConfig(**values)
    except (ValueError, KeyError, TypeError) as error:
        raise HeadError(f'{config_path}: corrupt head config ({error})') from None
    if config.format_version != FORMAT_VERSION or config.feature_set != FEATURE_SET:
        raise HeadError(f'{config_path}: head format {config.format_version} / '
                        f'{config.feature_set}; this build reads {FORMAT_VERSION} / '
                        f'{FEATURE_SET}')
    if _sha256(weights) != record.get('weights_sha256'):
        raise HeadError(f'{weights}: contents do not match the hash in head.json')
    try:
        state = torch.load(weights, map_location='cpu', weights_only=True)
        head = ProbabilityHead(config)
        head.load_state_dict(state)
    except Exception as error:  # unpickling refusals and shape mismatches alike
        text = str(error).strip().splitlines()
        raise HeadError(f'{weights}: cannot load ({type(error).__name__}'
                        f'{": " + text[0] if text else ""})') from None
    head.eval()
    return head

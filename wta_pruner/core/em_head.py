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

    @property
    def num_features(self) -> int:
        """Features per mode."""
        return 2 * TRAJECTORY_SAMPLES + 2 + len(self.density_radii_m)


class HeadError(ValueError):
    """A head file that is missing, corrupt, tampered with, or does not fit a forecast."""


def sample_steps(num_steps: int) -> np.ndarray:
    """Return the step indices the head looks at: evenly spaced, always the last."""
    return np.unique(np.linspace(0, num_steps - 1, TRAJECTORY_SAMPLES).round().astype(int))


def head_features(positions: np.ndarray, probabilities: np.ndarray, current: np.ndarray,
                  headings: np.ndarray, config: HeadConfig) -> np.ndarray:
    """
    Build the (N, K, F) per-mode features of forecasts (N, K, T, 2).

    ``current`` (N, 2) and ``headings`` (N,) are the agents' poses (current_pose).
    """
    num_agents, num_modes = probabilities.shape
    c, s = np.cos(headings), np.sin(headings)
    steps = sample_steps(positions.shape[2])
    centred = positions[:, :, steps, :] - current[:, None, None, :]
    local_x = c[:, None, None] * centred[..., 0] + s[:, None, None] * centred[..., 1]
    local_y = -s[:, None, None] * centred[..., 0] + c[:, None, None] * centred[..., 1]
    trajectory = np.stack([local_x, local_y], -1) / config.position_scale
    trajectory = np.pad(trajectory, ((0, 0), (0, 0), (0, TRAJECTORY_SAMPLES - len(steps)),
                                     (0, 0)))
    logs = log_weights(probabilities)
    centred_logs = logs - logs.mean(axis=1, keepdims=True)
    rank = np.argsort(np.argsort(-probabilities, axis=1, kind='stable'), axis=1) / num_modes
    finals = positions[:, :, -1, :]
    dx = finals[:, :, None, 0] - finals[:, None, :, 0]
    dy = finals[:, :, None, 1] - finals[:, None, :, 1]
    squared = dx * dx + dy * dy
    # Weight near each mode, in units of a uniform mode's weight (about 1 when alone).
    weights = np.exp(logs) * num_modes
    density = [(np.exp(-squared / (2.0 * r * r)) * weights[:, None, :]).sum(axis=2)
               for r in config.density_radii_m]
    columns = [trajectory.reshape(num_agents, num_modes, -1), centred_logs[..., None],
               rank[..., None]] + [d[..., None] for d in density]
    return np.concatenate(columns, axis=-1).astype(np.float32)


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

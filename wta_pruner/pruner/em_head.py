"""
The one-step-EM probability head: new mode weights from what a forecast message carries.

Per mode the head sees its trajectory in the agent's frame (a few steps, scaled), its
original log-weight (centred per agent), its rank, and how much weight the modes ending
near it carry (Gaussian kernels on final-point distance at a few radii). A two-layer MLP
shared by all modes maps these to a correction d_k, and the new logits are
log p_k + d_k: the head is equivariant to the order of the modes, never moves a
trajectory, and gives back the original weights when its correction is zero.

It is trained with the soft cross-entropy -sum_k w_k log p'_k against the E-step
responsibilities w (:mod:`wta_pruner.workbench.em`). Torch on the CPU; no ROS.
"""

from dataclasses import asdict, dataclass, field
import math
import os
from typing import Optional

import numpy as np
import torch
from torch import nn

from wta_pruner.pruner.checkpoint import (CheckpointError, load_checkpoint, one_line,
                                          save_checkpoint, WEIGHTS_FILE)
from wta_pruner.pruner.weights import log_weights

FORMAT_VERSION = 1
FEATURE_SET = 'local-trajectory+log-weight+rank+density-v1'
TRAJECTORY_SAMPLES = 6
# A zero weight is legal input (a float32 softmax gives it) and its log is -inf; the
# features take log-weights from this floor up, so that centring them stays finite.
LOG_WEIGHT_FLOOR = -69.0  # log(1e-30)
# How far a forecast's time step may be from the head's and still fit it, seconds.
STEP_TOLERANCE_S = 1e-3
CONFIG_FILE = 'head.json'
# The checkpoint's size limits (64 MiB of weights) hold the largest head (hidden 4096).
MAX_HIDDEN = 4096
MAX_MODES = 4096
MAX_STEPS = 100_000
MAX_RADII = 16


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
        """Refuse every setting the head cannot be built or run with (ValueError)."""
        for name, largest in (('num_modes', MAX_MODES), ('num_steps', MAX_STEPS),
                              ('hidden', MAX_HIDDEN), ('format_version', None)):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, int) or value < 1
                    or (largest is not None and value > largest)):
                raise ValueError(f'{name} must be an integer in 1..{largest or "inf"}, '
                                 f'got {value!r}')
        for name in ('step_s', 'position_scale', 'temperature', 'sigma_m'):
            if not _positive_finite(getattr(self, name)):
                raise ValueError(f'{name} must be a finite number > 0, got '
                                 f'{getattr(self, name)!r}')
        radii = self.density_radii_m
        if (not isinstance(radii, (tuple, list)) or not 1 <= len(radii) <= MAX_RADII
                or not all(_positive_finite(r) for r in radii)):
            raise ValueError(f'density_radii_m must be 1..{MAX_RADII} finite numbers > 0, '
                             f'got {radii!r}')
        self.density_radii_m = tuple(float(r) for r in radii)
        for name in ('feature_set', 'data_hash'):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f'{name} must be a string, got {getattr(self, name)!r}')
        if not isinstance(self.training, dict):
            raise ValueError(f'training must be a mapping, got {self.training!r}')
        record = self.training.get('validated_for')
        if record is not None and not (
                isinstance(record, dict) and isinstance(record.get('methods'), list)
                and all(isinstance(m, str) for m in record['methods'])
                and isinstance(record.get('num_modes'), int)
                and not isinstance(record.get('num_modes'), bool) and record['num_modes'] >= 1
                and isinstance(record.get('nms_distance_m'), (int, float))
                and not isinstance(record['nms_distance_m'], bool)
                and _positive_finite(record['nms_distance_m'] + 1.0)):
            raise ValueError('training.validated_for must hold methods (names), num_modes '
                             f'(>= 1) and nms_distance_m (>= 0), got {record!r}')

    @property
    def num_features(self) -> int:
        """Features per mode."""
        return 2 * TRAJECTORY_SAMPLES + 2 + len(self.density_radii_m)


def _positive_finite(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0)


class HeadError(CheckpointError):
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
    floored = np.maximum(logs, LOG_WEIGHT_FLOOR)
    column = 2 * TRAJECTORY_SAMPLES
    features[:, :, column] = floored - floored.mean(axis=1, keepdims=True)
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


def fits(config: HeadConfig, num_modes: int, num_steps: int, step_s) -> np.ndarray:
    """
    Return which forecasts fit the head: its K and T, and its time step within tolerance.

    ``step_s`` is a scalar or an array of time steps, seconds; the result has its shape.
    """
    step_s = np.asarray(step_s, dtype=np.float64)
    same_shape = num_modes == config.num_modes and num_steps == config.num_steps
    return same_shape & (np.abs(step_s - config.step_s) <= STEP_TOLERANCE_S)


def check_fits(config: HeadConfig, num_modes: int, num_steps: int,
               step_s: Optional[float] = None) -> Optional[str]:
    """Return why forecasts of this K, T (and time step) do not fit the head, or None."""
    if num_modes != config.num_modes or num_steps != config.num_steps:
        return (f'head is for K={config.num_modes}, T={config.num_steps}; forecast has '
                f'K={num_modes}, T={num_steps}')
    if step_s is not None and not fits(config, num_modes, num_steps, step_s):
        return (f'head is for time step {config.step_s:g} s; forecast has {step_s:g} s')
    return None


def validated_for(config: HeadConfig) -> Optional[dict]:
    """Return what the head was chosen for ({methods, num_modes, nms_distance_m}), or None."""
    record = config.training.get('validated_for') if isinstance(config.training, dict) else None
    return record if isinstance(record, dict) else None


def validation_mismatch(config: HeadConfig, method: str, num_modes: int, nms_distance_m,
                        uses_distance: bool) -> Optional[str]:
    """
    Return how running the head with this selection differs from what it was fitted for.

    None when ``method``, ``num_modes`` and (for a method that uses it, ``uses_distance``)
    the NMS distance are ones the head was validated for (``fit-em --methods``).
    ``nms_distance_m`` is one distance, or None for distances per class.
    """
    record = validated_for(config)
    if record is None:
        return 'the head records no selection it was validated for (fit-em --methods)'
    problems = []
    if method not in record.get('methods', ()):
        problems.append(f'selection {method} (validated for '
                        f'{", ".join(record.get("methods", ())) or "none"})')
    if num_modes != record.get('num_modes'):
        problems.append(f'num_modes {num_modes} (validated for {record.get("num_modes")})')
    if uses_distance and (nms_distance_m is None or abs(
            nms_distance_m - record.get('nms_distance_m', float('nan'))) > 1e-9):
        distance = 'per class' if nms_distance_m is None else f'{nms_distance_m:g} m'
        problems.append(f'NMS distance {distance} (validated for '
                        f'{record.get("nms_distance_m"):g} m)')
    return '; '.join(problems) or None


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


def save_head(head: ProbabilityHead, path: str) -> None:
    """Write the head as a checkpoint folder (:mod:`.checkpoint`): head.json, weights.pt."""
    save_checkpoint(path, CONFIG_FILE, asdict(head.config), head.state_dict())


def load_head(path: str) -> ProbabilityHead:
    """
    Load and validate a head folder without executing code from it.

    Every number of head.json is checked (finite, in range), every weight must be
    finite, and both files are read in bounded chunks (regular files only,
    :func:`wta_pruner.pruner.checkpoint.load_checkpoint`). Any failure is a HeadError
    with one line.
    """
    config_path = os.path.join(path, CONFIG_FILE)

    def make_config(record: dict) -> HeadConfig:
        try:
            config = HeadConfig(**record['config'])
        except (ValueError, TypeError) as error:
            raise HeadError(f'{config_path}: corrupt head config ({one_line(error)})'
                            ) from None
        if config.format_version != FORMAT_VERSION or config.feature_set != FEATURE_SET:
            raise HeadError(f'{config_path}: head format {config.format_version} / '
                            f'{config.feature_set}; this build reads {FORMAT_VERSION} / '
                            f'{FEATURE_SET}')
        return config
    config, state = load_checkpoint(path, CONFIG_FILE, 'an EM head', make_config, HeadError)
    head = ProbabilityHead(config)
    try:
        head.load_state_dict(state)
    except (RuntimeError, TypeError, KeyError) as error:  # shapes or keys do not fit
        raise HeadError(f'{os.path.join(path, WEIGHTS_FILE)}: does not fit its config '
                        f'({one_line(error)})') from None
    head.eval()
    return head

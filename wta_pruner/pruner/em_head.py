"""
The one-step-EM probability head: new mode weights from what a forecast message carries.

Per mode the head sees the features of :mod:`wta_pruner.pruner.head_features` (its
trajectory in the agent's frame, its weight and rank, the weight near it and near it
among heavier modes, its uncertainty, the agent's motion and type), the groups its
config names. A two-layer MLP shared by all modes maps these to a correction d_k, and
the new logits are log p_k + d_k: the head is equivariant to the order of the modes,
never moves a trajectory, and gives back the original weights when its correction is
zero.

It is trained in torch with the soft cross-entropy -sum_k w_k log p'_k against the
E-step responsibilities w (:mod:`wta_pruner.workbench.head_model`,
:mod:`wta_pruner.workbench.em_fit`); what is saved, loaded and served is an
:class:`EmHead`: the config and the float32 numpy arrays of the weights. The node runs
it without torch, in float32 numpy and numba (:func:`rescore`), to float32 precision
the torch module's. Loading and checking a head is numpy only; numba loads with the
first rescoring (:func:`rescoring_kernels`). No ROS, no torch.
"""

from dataclasses import asdict, dataclass, field
import math
import os
import threading
from typing import Optional

import numpy as np

from wta_pruner.pruner.checkpoint import (CheckpointError, DTYPE, load_checkpoint,
                                          save_checkpoint)
from wta_pruner.pruner.errors import one_line
from wta_pruner.pruner.feature_layout import first_layer_matrix, group_columns, GROUPS

# Format 2: the feature groups of :mod:`.head_features` (format 1 had Gaussian densities).
FORMAT_VERSION = 2
FEATURE_SET = 'message-features-v2'
# How far a forecast's time step may be from the head's and still fit it, seconds.
STEP_TOLERANCE_S = 1e-3
CONFIG_FILE = 'head.json'
# The largest head (hidden 4096, 16 radii) has about 1 MB of weights.
MAX_HIDDEN = 4096
MAX_MODES = 4096
MAX_STEPS = 100_000
MAX_RADII = 16
# What fit-em chooses a head by (training.objective): 'guarded', the best brier-minFDE_M
# among the heads not worse than none in brier-minFDE_M, minFDE_M and the top-M NLL
# (within training.tolerance), or one of these alone.
GUARDED = 'guarded'
OBJECTIVES = (GUARDED, 'brier_min_fde', 'min_fde', 'nll')
# Temperatures of the kept set's calibration (HeadConfig.calibration) it may hold.
TEMPERATURE_RANGE = (1e-3, 1e3)


@dataclass
class HeadConfig:
    """What the head was built and trained for; saved in the head file."""

    num_modes: int = 64
    num_steps: int = 12
    step_s: float = 0.4
    hidden: int = 64
    position_scale: float = 1.0
    density_radii_m: tuple = (0.5, 1.0, 2.0, 4.0)
    feature_groups: tuple = GROUPS  # which groups of :mod:`.head_features` the head sees
    temperature: float = 1.0
    sigma_m: float = 1.0
    feature_set: str = FEATURE_SET
    data_hash: str = ''
    format_version: int = FORMAT_VERSION
    training: dict = field(default_factory=dict)
    # Temperature scaling of the kept modes' probabilities after selection, per method
    # ({method name: temperature}; a method not named is not scaled).
    calibration: dict = field(default_factory=dict)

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
        groups = self.feature_groups
        if (not isinstance(groups, (tuple, list)) or not groups
                or not all(isinstance(g, str) and g in GROUPS for g in groups)):
            raise ValueError(f'feature_groups must name some of {GROUPS}, got {groups!r}')
        self.feature_groups = tuple(g for g in GROUPS if g in groups)  # in layout order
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
                and math.isfinite(record['nms_distance_m'])
                and record['nms_distance_m'] >= 0):
            raise ValueError('training.validated_for must hold methods (names), num_modes '
                             f'(>= 1) and nms_distance_m (>= 0), got {record!r}')
        _check_selection_record(self.training, self.calibration)

    @property
    def columns(self) -> np.ndarray:
        """Columns of the full feature layout (:mod:`.head_features`) the head sees."""
        return group_columns(self.feature_groups, len(self.density_radii_m))

    @property
    def num_features(self) -> int:
        """Features per mode."""
        return len(self.columns)


def _positive_finite(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0)


def _finite(value) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _check_selection_record(training: dict, calibration) -> None:
    """Refuse a malformed objective, tolerance, validation figures or calibration."""
    objective = training.get('objective')
    if objective is not None and objective not in OBJECTIVES:
        raise ValueError(f'training.objective must be one of {OBJECTIVES}, got {objective!r}')
    tolerance = training.get('tolerance')
    if tolerance is not None and not (_finite(tolerance) and tolerance >= 0):
        raise ValueError(f'training.tolerance must be a finite number >= 0, got {tolerance!r}')
    confidence = training.get('confidence')
    if confidence is not None and not (_finite(confidence) and 0 < confidence < 1):
        raise ValueError(f'training.confidence must be a number in (0, 1), got {confidence!r}')
    figures = training.get('validation')
    if figures is not None and not (
            isinstance(figures, dict) and all(
                isinstance(method, str) and isinstance(values, dict)
                and all(isinstance(k, str) and (v is None or _finite(v))
                        for k, v in values.items())
                for method, values in figures.items())):
        raise ValueError('training.validation must map methods to {name: finite number or '
                         f'null}}, got {figures!r}')
    from wta_pruner.pruner import methods as registry
    low, high = TEMPERATURE_RANGE
    if not isinstance(calibration, dict) or not all(
            method in registry.names() and _finite(value) and low <= value <= high
            for method, value in calibration.items()):
        raise ValueError(f'calibration must map selection methods ({", ".join(registry.names())}'
                         f') to temperatures in {low:g}..{high:g}, got {calibration!r}')


class HeadError(CheckpointError):
    """A head file that is missing, corrupt, tampered with, or does not fit a forecast."""


_kernels_lock = threading.Lock()
_kernels = []  # the compiled module, once loaded


def rescoring_kernels():
    """
    Return :mod:`.head_features` with its kernels compiled (or loaded from numba's cache).

    numba and the kernels load on the first call, in some 0.4 s and 110 MB resident
    (docs/em-head-format.md); later calls return at once. Loading a head does not call
    this, so a process that never rescores never loads numba; the node calls it before
    it serves a head, off the thread that prunes
    (:class:`~wta_pruner.ros.node.HeadSlot`). Merging's kernels are not its business:
    the node's ``merge_kernels`` chooses them. Thread-safe.
    """
    return _head_kernels()


def _head_kernels():
    """Return :mod:`.head_features` with its kernels compiled, once a process."""
    if not _kernels:
        with _kernels_lock:
            if not _kernels:
                from wta_pruner.pruner import head_features
                head_features.compile_kernels()
                _kernels.append(head_features)
    return _kernels[0]


def rescoring_kernels_loaded() -> bool:
    """Return whether :func:`rescoring_kernels` has loaded them in this process."""
    return bool(_kernels)


def head_features(positions: np.ndarray, probabilities: np.ndarray, current: np.ndarray,
                  headings: np.ndarray, config: HeadConfig, covariances=None,
                  agent_types=None) -> np.ndarray:
    """
    Build the (N, K, F) float32 features the head sees of forecasts (N, K, T, 2).

    ``current`` (N, 2) and ``headings`` (N,) are the agents' poses (current_pose);
    ``covariances`` (N, K, T, 3) or None; ``agent_types`` (N,) or None (all UNKNOWN).
    """
    return _inputs(positions, probabilities, current, headings, config, covariances,
                   agent_types)[0]


def _inputs(positions, probabilities, current, headings, config, covariances,
            agent_types, bias_column: bool = False) -> tuple:
    """
    Return the head's features and the log-weights (N, K) its logits start from.

    With ``bias_column``, the features end in a column of ones (for :func:`rescore`).
    """
    features, logs = _head_kernels().features_and_log_weights(
        positions, probabilities, current, headings, config.density_radii_m,
        config.position_scale, config.step_s, covariances, agent_types, bias_column)
    if len(config.feature_groups) < len(GROUPS):
        columns = config.columns
        if bias_column:
            columns = np.append(columns, features.shape[2] - 1)
        features = np.ascontiguousarray(features[:, :, columns])
    return features, logs


FIRST_WEIGHT, FIRST_BIAS = 'mlp.0.weight', 'mlp.0.bias'
SECOND_WEIGHT, SECOND_BIAS = 'mlp.2.weight', 'mlp.2.bias'


def weight_shapes(config: HeadConfig) -> dict:
    """
    Return the arrays a head of ``config`` has, {name: shape}, as torch names them.

    The two linear layers of the MLP, weights (out, in) and biases (out,): the state
    dict of :class:`wta_pruner.workbench.head_model.ProbabilityHead`.
    """
    return {FIRST_WEIGHT: (config.hidden, config.num_features), FIRST_BIAS: (config.hidden,),
            SECOND_WEIGHT: (1, config.hidden), SECOND_BIAS: (1,)}


class EmHead:
    """
    A head as inference uses it: its config and its weights, float32 numpy arrays.

    ``weights`` must be exactly the arrays of :func:`weight_shapes`, float32 and finite
    (HeadError otherwise: nothing is converted). They are copied and made read-only, and
    the matrices :func:`rescore` multiplies by are built once here and checked finite
    too: what is served is what was checked.
    """

    def __init__(self, config: HeadConfig, weights: dict, source: str = 'EM head') -> None:
        shapes = weight_shapes(config)
        if sorted(weights) != sorted(shapes):
            raise HeadError(f'{source}: weights {", ".join(sorted(weights)) or "none"}; '
                            f'expected {", ".join(sorted(shapes))}')
        kept = {}
        for name, shape in shapes.items():
            array = np.asarray(weights[name])
            if array.dtype != DTYPE or array.shape != shape:
                raise HeadError(f'{source}: {name} is {array.dtype} {array.shape}; a head '
                                f'of this config needs float32 {shape}')
            if not np.isfinite(array).all():
                raise HeadError(f'{source}: {name} has NaN or infinite values')
            array = np.array(array, dtype=DTYPE, order='C')  # a copy of its own
            array.setflags(write=False)
            kept[name] = array
        first_layer = first_layer_matrix(kept[FIRST_WEIGHT], kept[FIRST_BIAS])
        second_weight = np.ascontiguousarray(kept[SECOND_WEIGHT].reshape(-1))
        second_bias = DTYPE.type(kept[SECOND_BIAS][0])
        if not (np.isfinite(first_layer).all() and np.isfinite(second_weight).all()
                and np.isfinite(second_bias)):  # cannot happen for float32 input; checked
            raise HeadError(f'{source}: weights not finite as served')
        first_layer.setflags(write=False)
        second_weight.setflags(write=False)
        self.config = config
        self.weights = kept
        self.serving = (first_layer, second_weight, float(second_bias))

    @classmethod
    def identity(cls, config: HeadConfig) -> 'EmHead':
        """Return the head that leaves every weight as it is (all weights zero)."""
        return cls(config, {name: np.zeros(shape, dtype=DTYPE)
                            for name, shape in weight_shapes(config).items()})

    def __repr__(self) -> str:
        """Name the head by its shape."""
        config = self.config
        return (f'EmHead(K={config.num_modes}, T={config.num_steps}, step {config.step_s:g} s, '
                f'{config.num_features} features, hidden {config.hidden})')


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


def describe_objective(training: dict) -> str:
    """Say in words what a head was chosen by, from its training record."""
    objective = training.get('objective') if isinstance(training, dict) else None
    if objective is None:
        return 'brier-minFDE (before the guard)'
    if objective == GUARDED:
        confidence = training.get('confidence')
        return (f'best brier-minFDE of those not worse than no head in brier-minFDE, minFDE '
                f'and NLL within {100 * training.get("tolerance", 0.0):g} %'
                + (f' at {100 * confidence:g} % confidence' if confidence else ''))
    return f'{objective} alone'


def describe_validation(config: HeadConfig) -> str:
    """
    Say in one line per method what the head did on validation, from its record.

    'nms: brier-minFDE 0.946 -> 0.901, minFDE 0.517 -> 0.516, NLL 44.6 -> 40.2, ECE
    0.049 -> 0.031 (temperature 1.4)': no head's figure, then the head's as served
    (calibrated); '; ' between methods. 'none recorded' for a head without figures.
    """
    figures = config.training.get('validation') if isinstance(config.training, dict) else None
    if not isinstance(figures, dict) or not figures:
        return 'none recorded'

    def change(values, metric, title, spec):
        before, after = values.get(f'{metric}_before'), values.get(f'{metric}_after')
        if before is None or after is None:
            return None
        return f'{title} {before:{spec}} -> {after:{spec}}'
    parts = []
    for method, values in figures.items():
        cells = [change(values, *column) for column in (
            ('brier_min_fde', 'brier-minFDE', '.3f'), ('min_fde', 'minFDE', '.3f'),
            ('nll', 'NLL', '.2f'), ('ece', 'ECE', '.3f'))]
        temperature = config.calibration.get(method)
        text = f'{method}: ' + ', '.join(c for c in cells if c is not None)
        parts.append(text + (f' (temperature {temperature:.3g})' if temperature else ''))
    return '; '.join(parts)


def calibrate_kept(config: HeadConfig, method: str, probabilities: np.ndarray,
                   rows=None) -> np.ndarray:
    """
    Return the kept modes' probabilities (N, M) after the head's calibration for ``method``.

    Temperature scaling (:func:`~wta_pruner.pruner.weights.temperature_scaled`) of the
    ``rows`` (a boolean mask or None: all), when ``config.calibration`` has a
    temperature for ``method``; otherwise ``probabilities`` unchanged. It never changes
    the order of the modes, so never which are kept.
    """
    temperature = config.calibration.get(method)
    if temperature is None or temperature == 1.0:
        return probabilities
    from wta_pruner.pruner.weights import temperature_scaled
    if rows is None:
        return temperature_scaled(probabilities, temperature)
    scaled = np.asarray(probabilities, dtype=np.float64).copy()
    if np.any(rows):
        scaled[rows] = temperature_scaled(scaled[rows], temperature)
    return scaled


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


def rescore(head: EmHead, positions: np.ndarray, probabilities: np.ndarray,
            current: np.ndarray, headings: np.ndarray, covariances=None,
            agent_types=None) -> np.ndarray:
    """
    Return the head's weights (N, K), rows summing to 1; HeadError if K or T differ.

    The features from the compiled kernel, then the MLP
    (:func:`~wta_pruner.pruner.head_features.mlp_corrections`: one float32 matrix
    product, then a compiled pass for the ReLU and the last layer) with the head's
    float32 arrays: the torch module's result to float32 precision.
    """
    problem = check_fits(head.config, probabilities.shape[1], positions.shape[2])
    if problem:
        raise HeadError(problem)
    features, logits = _inputs(positions, probabilities, current, headings, head.config,
                               covariances, agent_types, bias_column=True)
    logits += _head_kernels().mlp_corrections(features, *head.serving)
    logits -= logits.max(axis=1, keepdims=True)
    np.exp(logits, out=logits)
    logits /= logits.sum(axis=1, keepdims=True)
    return logits


def save_head(head: EmHead, path: str) -> None:
    """Write the head as a checkpoint folder (:mod:`.checkpoint`): head.json, weights.npz."""
    save_checkpoint(path, CONFIG_FILE, asdict(head.config), head.weights)


def head_config(record: dict, source: str = CONFIG_FILE) -> HeadConfig:
    """
    Build and check a head's config from its head.json record; HeadError (one line) if bad.

    The one place head.json is read: every number finite and in range
    (:class:`HeadConfig`), and the format and feature set this build reads.
    """
    try:
        config = HeadConfig(**record['config'])
    except (ValueError, TypeError) as error:
        raise HeadError(f'{source}: corrupt head config ({one_line(error)})') from None
    if config.format_version != FORMAT_VERSION or config.feature_set != FEATURE_SET:
        raise HeadError(f'{source}: head format {config.format_version} / '
                        f'{config.feature_set}; this build reads {FORMAT_VERSION} / '
                        f'{FEATURE_SET} (fit it again with fit-em)')
    return config


def load_head(path: str) -> EmHead:
    """
    Load and validate a head folder with numpy only, without executing code from it.

    Every number of head.json is checked (finite, in range), the weights must be
    exactly the float32 arrays the config implies, every value finite, and both files
    are read in bounded chunks (regular files only,
    :func:`wta_pruner.pruner.checkpoint.load_checkpoint`). Any failure is a HeadError
    with one line; a folder of the old format (weights.pt) names the command that
    converts it.
    """
    config_path = os.path.join(path, CONFIG_FILE)
    config, weights = load_checkpoint(
        path, CONFIG_FILE, 'an EM head', lambda record: head_config(record, config_path),
        weight_shapes, HeadError)
    return EmHead(config, weights, path)

"""
Checks of one agent's forecast arrays before they reach the selection core.

Each check returns the reason an agent is rejected, or None. Reasons are short
snake_case names, stable so that diagnostics and logs can count them.
"""

from typing import Optional

import numpy as np

ZERO_MODES = 'zero_modes'
ZERO_STEPS = 'zero_steps'
POSITIONS_LENGTH = 'positions_length_mismatch'
COVARIANCES_LENGTH = 'covariances_length_mismatch'
PROBABILITIES_LENGTH = 'probabilities_length_mismatch'
NON_FINITE_POSITIONS = 'non_finite_positions'
INVALID_COVARIANCES = 'invalid_covariances'
INVALID_PROBABILITIES = 'invalid_probabilities'
DUPLICATE_AGENT_ID = 'duplicate_agent_id'
INVALID_POSE = 'invalid_current_pose'
TOO_MANY_AGENTS = 'too_many_agents'
TOO_MANY_MODES = 'too_many_modes'
TOO_MANY_POINTS = 'too_many_points'
HEAD_MISMATCH = 'head_mismatch'
NON_FINITE_OUTPUT = 'non_finite_output'
PROCESSING_FAILED = 'processing_failed'
RAGGED_PATHS = 'ragged_paths'
NON_FINITE_OBJECT = 'non_finite_object'
INCONSISTENT_TIME_STEPS = 'inconsistent_time_steps'
DUPLICATE_OBJECT_ID = 'duplicate_object_id'
INVALID_TIME_STEP = 'invalid_time_step'
AGENT_ID_TOO_LONG = 'agent_id_too_long'
INVALID_EXISTENCE_PROBABILITY = 'invalid_existence_probability'
# A whole message refused (counted as messages_<reason>, not per agent).
UNSUPPORTED_ENCAPSULATION = 'unsupported_encapsulation'

REJECTION_REASONS = (
    ZERO_MODES, ZERO_STEPS, POSITIONS_LENGTH, COVARIANCES_LENGTH, PROBABILITIES_LENGTH,
    NON_FINITE_POSITIONS, INVALID_COVARIANCES, INVALID_PROBABILITIES, DUPLICATE_AGENT_ID,
    INVALID_POSE, TOO_MANY_AGENTS, TOO_MANY_MODES, TOO_MANY_POINTS, HEAD_MISMATCH,
    NON_FINITE_OUTPUT, PROCESSING_FAILED, RAGGED_PATHS, NON_FINITE_OBJECT,
    INCONSISTENT_TIME_STEPS, DUPLICATE_OBJECT_ID, INVALID_TIME_STEP, AGENT_ID_TOO_LONG,
    INVALID_EXISTENCE_PROBABILITY,
)
MESSAGE_REASONS = (UNSUPPORTED_ENCAPSULATION,)

# A forecast's time step: positive, at most this (forecasters step 0.05 s to 1 s), and a
# normalised Duration (nanosec < 1e9).
MAX_TIME_STEP_S = 60.0
# Strings copied into every output (ids into markers, per mode): bounded, so that an
# input cannot multiply itself (a frame_id longer than this makes the message malformed).
MAX_AGENT_ID_BYTES = 256
MAX_FRAME_ID_BYTES = 256

# |x|, |y|, |z| of a current_pose: far beyond any map (UTM northings are < 1e7 m), near
# enough that differences and squares stay finite in float32 after centring.
MAX_POSE_COORDINATE_M = 1e8
# A quaternion is homogeneous for the heading; only its finiteness and scale matter.
MAX_QUATERNION_COMPONENT = 1e6
REASON_TEXT = {
    ZERO_MODES: 'num_modes is 0',
    ZERO_STEPS: 'num_steps is 0',
    POSITIONS_LENGTH: 'offsets (positions) length is not num_modes * num_steps * 2',
    COVARIANCES_LENGTH: 'covariances is neither empty nor num_modes * num_steps * 3 long',
    PROBABILITIES_LENGTH: 'probabilities length is not num_modes',
    NON_FINITE_POSITIONS: 'offsets (positions) contain NaN or infinity',
    INVALID_COVARIANCES: 'covariances need finite sigma > 0 and -1 < rho < 1',
    INVALID_PROBABILITIES: 'probabilities must be finite and >= 0',
    DUPLICATE_AGENT_ID: 'agent_id already used by an earlier agent of the message',
    INVALID_POSE: f'current_pose is not finite or beyond {MAX_POSE_COORDINATE_M:g} m',
    TOO_MANY_AGENTS: 'more agents in the message than max_agents',
    TOO_MANY_MODES: 'num_modes is more than max_input_modes',
    TOO_MANY_POINTS: 'num_modes * num_steps is more than max_mode_steps',
    HEAD_MISMATCH: 'K, T or time step does not fit the EM head (strict mode)',
    NON_FINITE_OUTPUT: 'the pruned forecast is not finite in float32 (values too large)',
    PROCESSING_FAILED: 'pruning raised an unexpected error (logged)',
    RAGGED_PATHS: 'the paths of one PredictedObject differ in length',
    NON_FINITE_OBJECT: 'a PredictedObject value carried through (pose, twist, z, '
                       'orientation, shape, probability) is not finite',
    INCONSISTENT_TIME_STEPS: 'the paths of one PredictedObject differ in time_step',
    DUPLICATE_OBJECT_ID: 'agent_id maps to the object_id (UUID) of an earlier agent of the '
                         'message',
    INVALID_TIME_STEP: f'time_step is not positive, not normalised (nanosec >= 1e9) or '
                       f'beyond {MAX_TIME_STEP_S:g} s',
    AGENT_ID_TOO_LONG: f'agent_id is longer than {MAX_AGENT_ID_BYTES} bytes',
    INVALID_EXISTENCE_PROBABILITY: 'a PredictedObject existence_probability is not in [0, 1]',
    UNSUPPORTED_ENCAPSULATION: 'the message is not plain CDR (encapsulation 00 00 or 00 01): '
                               'XCDR2, a parameter list or unknown',
}


def time_step_seconds(sec: int, nanosec: int) -> float:
    """Return a Duration's seconds, NaN when it is not normalised (nanosec >= 1e9)."""
    if not 0 <= nanosec < 1_000_000_000:
        return float('nan')
    return sec + 1e-9 * nanosec


def valid_time_steps(step_s: np.ndarray) -> np.ndarray:
    """Return which time steps (seconds) are usable: in (0, MAX_TIME_STEP_S], (N,) bool."""
    step_s = np.asarray(step_s, dtype=np.float64)
    with np.errstate(invalid='ignore'):
        return (step_s > 0) & (step_s <= MAX_TIME_STEP_S)  # NaN fails both


def check_limits(index: int, num_modes: int, num_steps: int, max_agents: int,
                 max_modes: int, max_mode_steps: int, agent_id: str = '') -> Optional[str]:
    """
    Return why agent ``index`` of a message is beyond the per-message limits, or None.

    The limits bound the work one message can cause before any array is read.
    """
    if index >= max_agents:
        return TOO_MANY_AGENTS
    if len(agent_id) > MAX_AGENT_ID_BYTES or len(agent_id.encode('utf-8', 'replace')) \
            > MAX_AGENT_ID_BYTES:
        return AGENT_ID_TOO_LONG
    if num_modes > max_modes:
        return TOO_MANY_MODES
    if num_modes * num_steps > max_mode_steps:
        return TOO_MANY_POINTS
    return None


def check_time_step(sec: int, nanosec: int) -> Optional[str]:
    """
    Return why a time step (a builtin_interfaces Duration's fields) is unusable, or None.

    Step s of a forecast is at stamp + s * time_step: a step that is not positive would
    put the future in the past or the present, one over :data:`MAX_TIME_STEP_S` is not a
    forecaster's, and a nanosec field of a second or more is not a Duration at all.
    """
    return None if valid_time_steps(time_step_seconds(sec, nanosec)) else INVALID_TIME_STEP


def valid_existence_probabilities(values) -> np.ndarray:
    """
    Return which existence probabilities are usable: bool, the shape of ``values``.

    ``values`` is one PredictedObject's ``existence_probability`` or an array of them.
    It is carried through to planners as it is, so it must be a probability:
    0 <= p <= 1 (NaN fails). An object where this is false is rejected with
    :data:`INVALID_EXISTENCE_PROBABILITY`.
    """
    values = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid='ignore'):
        return (values >= 0.0) & (values <= 1.0)


def valid_poses(poses: np.ndarray) -> np.ndarray:
    """
    Return which (N, 7) poses [x, y, z, qx, qy, qz, qw] are usable: (N,) bool.

    Finite, positions within :data:`MAX_POSE_COORDINATE_M`, quaternion components
    within :data:`MAX_QUATERNION_COMPONENT` (a zero quaternion reads as heading 0).
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 7)
    with np.errstate(invalid='ignore'):
        position_ok = (np.abs(poses[:, :3]) <= MAX_POSE_COORDINATE_M).all(axis=1)
        orientation_ok = (np.abs(poses[:, 3:]) <= MAX_QUATERNION_COMPONENT).all(axis=1)
    return position_ok & orientation_ok  # NaN fails both comparisons


def finite_rows(*arrays: Optional[np.ndarray]) -> np.ndarray:
    """Return which rows (axis 0) of every given array are finite in float32: (N,) bool."""
    valid = None
    for array in arrays:
        if array is None:
            continue
        array = np.asarray(array)
        with np.errstate(over='ignore', invalid='ignore'):
            ok = np.isfinite(array.astype(np.float32, copy=False)).all(
                axis=tuple(range(1, array.ndim)))
        valid = ok if valid is None else valid & ok
    return valid


def check_sizes(num_modes: int, num_steps: int, positions: np.ndarray,
                covariances: np.ndarray, probabilities: np.ndarray) -> Optional[str]:
    """Return why the declared sizes do not fit the flat arrays, or None."""
    if num_modes == 0:
        return ZERO_MODES
    if num_steps == 0:
        return ZERO_STEPS
    if positions.size != num_modes * num_steps * 2:
        return POSITIONS_LENGTH
    if covariances.size not in (0, num_modes * num_steps * 3):
        return COVARIANCES_LENGTH
    if probabilities.size != num_modes:
        return PROBABILITIES_LENGTH
    return None


def check_forecast(num_modes: int, num_steps: int, positions: np.ndarray,
                   covariances: np.ndarray, probabilities: np.ndarray) -> Optional[str]:
    """
    Return why a forecast with these declared sizes and flat arrays is invalid, or None.

    ``positions``, ``covariances`` and ``probabilities`` are the flat float arrays of
    the message (covariances may be empty). All-zero probabilities are valid: the
    selection core treats them as uniform.
    """
    reason = check_sizes(num_modes, num_steps, positions, covariances, probabilities)
    if reason is not None:
        return reason
    if not np.isfinite(positions).all():
        return NON_FINITE_POSITIONS
    if covariances.size:
        params = covariances.reshape(-1, 3)
        if not (np.isfinite(params).all() and (params[:, :2] > 0).all()
                and (np.abs(params[:, 2]) < 1).all()):
            return INVALID_COVARIANCES
    if not (np.isfinite(probabilities).all() and (probabilities >= 0).all()):
        return INVALID_PROBABILITIES
    return None


def valid_value_rows(positions: np.ndarray, covariances: Optional[np.ndarray],
                     probabilities: np.ndarray) -> np.ndarray:
    """
    Return which agents (rows) of stacked arrays pass the value checks, one pass per array.

    The tests of :func:`check_forecast` after the sizes, written as strict bounds that
    NaN fails: finite positions, 0 < sigma < inf and -1 < rho < 1, 0 <= p < inf.
    """
    num_agents = positions.shape[0]
    valid = np.isfinite(positions.reshape(num_agents, -1)).all(axis=1)
    if covariances is not None:
        flat = covariances.reshape(num_agents, -1)
        # Bounds tiled over the flat rows: one contiguous pass, not a loop over 3 channels.
        lower = np.tile(np.array([0.0, 0.0, -1.0], np.float32), flat.shape[1] // 3)
        upper = np.tile(np.array([np.inf, np.inf, 1.0], np.float32), flat.shape[1] // 3)
        valid &= ((flat > lower) & (flat < upper)).all(axis=1)
    valid &= ((probabilities >= 0) & (probabilities < np.inf)).all(axis=1)
    return valid

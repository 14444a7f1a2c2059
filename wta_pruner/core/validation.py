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
HEAD_MISMATCH = 'head_mismatch'

REJECTION_REASONS = (
    ZERO_MODES, ZERO_STEPS, POSITIONS_LENGTH, COVARIANCES_LENGTH, PROBABILITIES_LENGTH,
    NON_FINITE_POSITIONS, INVALID_COVARIANCES, INVALID_PROBABILITIES, DUPLICATE_AGENT_ID,
    HEAD_MISMATCH,
)

REASON_TEXT = {
    ZERO_MODES: 'num_modes is 0',
    ZERO_STEPS: 'num_steps is 0',
    POSITIONS_LENGTH: 'positions length is not num_modes * num_steps * 2',
    COVARIANCES_LENGTH: 'covariances is neither empty nor num_modes * num_steps * 3 long',
    PROBABILITIES_LENGTH: 'probabilities length is not num_modes',
    NON_FINITE_POSITIONS: 'positions contain NaN or infinity',
    INVALID_COVARIANCES: 'covariances need finite sigma > 0 and -1 < rho < 1',
    INVALID_PROBABILITIES: 'probabilities must be finite and >= 0',
    DUPLICATE_AGENT_ID: 'agent_id already used by an earlier agent of the message',
    HEAD_MISMATCH: 'K or T does not fit the EM head (strict mode)',
}


def check_forecast(num_modes: int, num_steps: int, positions: np.ndarray,
                   covariances: np.ndarray, probabilities: np.ndarray) -> Optional[str]:
    """
    Return why a forecast with these declared sizes and flat arrays is invalid, or None.

    ``positions``, ``covariances`` and ``probabilities`` are the flat float arrays of
    the message (covariances may be empty). All-zero probabilities are valid: the
    selection core treats them as uniform.
    """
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

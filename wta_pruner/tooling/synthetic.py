"""
Synthetic forecasts shaped like a WTA forecaster's, for the benchmark and the tests.

Four behaviours (straight, left, right, stop) over-segmented into K modes per agent,
with WTA-like weights and covariances growing with time. Numpy only.
"""

import numpy as np

NUM_MODES = 64
STEP_S = 0.1


def synthetic_forecasts(rng: np.random.Generator, num_agents: int, num_modes: int = NUM_MODES,
                        num_steps: int = 80, step_s: float = STEP_S) -> tuple:
    """
    Make forecasts like a WTA forecaster's: four behaviours split over the modes.

    Per agent: a speed and heading; per mode one of straight, left, right, stop with
    noise on yaw rate and speed; weights the behaviour's prior times noise; sigma
    growing with time. Returns float32 positions (N, K, T, 2), probabilities (N, K),
    covariances (N, K, T, 3), current positions (N, 2) and headings (N,).
    """
    horizon = np.arange(1, num_steps + 1) * step_s
    speed = rng.uniform(3.0, 12.0, (num_agents, 1))
    heading = rng.uniform(-np.pi, np.pi, num_agents)
    origin = rng.uniform(-300.0, 300.0, (num_agents, 2))
    behaviour = rng.integers(0, 4, (num_agents, num_modes))
    yaw_rate = np.array([0.0, 0.3, -0.3, 0.0])[behaviour] + rng.normal(0, 0.03, behaviour.shape)
    mode_speed = speed * (1.0 + rng.normal(0, 0.08, behaviour.shape))
    deceleration = np.where(behaviour == 3, mode_speed / (0.5 * horizon[-1]), 0.0)
    velocity = np.maximum(mode_speed[..., None] - deceleration[..., None] * horizon, 0.0)
    yaw = heading[:, None, None] + yaw_rate[..., None] * horizon
    x = origin[:, None, None, 0] + np.cumsum(velocity * step_s * np.cos(yaw), axis=2)
    y = origin[:, None, None, 1] + np.cumsum(velocity * step_s * np.sin(yaw), axis=2)
    positions = np.stack([x, y], axis=-1).astype(np.float32)
    prior = rng.dirichlet(np.ones(4), num_agents)
    weights = np.take_along_axis(prior, behaviour, 1) * rng.uniform(0.2, 1.0, behaviour.shape)
    probabilities = (weights / weights.sum(axis=1, keepdims=True)).astype(np.float32)
    sigma = 0.2 + 0.15 * horizon * (1.0 + rng.uniform(0, 0.5, (num_agents, num_modes, 1)))
    covariances = np.stack([sigma, sigma * rng.uniform(0.6, 1.0, sigma.shape),
                            rng.uniform(-0.3, 0.3, sigma.shape)], axis=-1).astype(np.float32)
    return positions, probabilities, covariances, origin, heading

"""
Deterministic demo scenes: vehicles at a four-way junction with WTA-like forecasts.

Each vehicle approaches the junction centre (0, 0) from one of four directions in the
right-hand lane and then goes straight, turns left, turns right or stops at the stop
line. Its behaviour is drawn from a per-vehicle prior. While it has not yet reached
the junction, a "forecaster" emits K = 64 modes that over-segment the four behaviours
the way a winner-take-all trained model does: every behaviour is split over many modes
with slightly different speed profiles, radii and offsets, and each mode's weight is
the behaviour's prior shared by its modes with multiplicative noise. The mass per
behaviour is right, but single weights are small, noisy and favour the behaviours
that got few modes, so "take the top M" picks redundant modes and misses likely ones.

Pure numpy: :func:`simulate` returns plain arrays; the ROS side writes them to MCAP.
"""

from dataclasses import dataclass, field
from typing import List

import numpy as np

from wta_pruner.tooling.mcap_log import LOG_START_NS

STRAIGHT, LEFT, RIGHT, STOP = range(4)
BEHAVIOUR_NAMES = ('straight', 'left', 'right', 'stop')
# Modes per behaviour of the WTA-like forecaster (sums to 64): turns spread more, so
# WTA gives them more modes; the rare stop gets few, hence large single weights.
MODES_PER_BEHAVIOUR = (20, 18, 18, 8)
PRIOR_CONCENTRATION = np.array([4.0, 2.0, 2.0, 1.0])
LANE_OFFSET_M = 1.75
LEFT_RADIUS_M = 10.5
RIGHT_RADIUS_M = 5.25
STOP_LINE_M = 7.0  # distance before the junction centre
VEHICLE_TYPE = 1


@dataclass(frozen=True)
class SimulationConfig:
    """What to simulate; every field has the demo log's default."""

    seed: int = 0
    duration_s: float = 20.0
    track_step_s: float = 0.1
    forecast_period_s: float = 0.2
    forecast_step_s: float = 0.2
    num_steps: int = 25
    spawn_interval_s: float = 0.6
    weight_noise: float = 0.6
    frame_id: str = 'map'


@dataclass
class TrackFrame:
    """Observed states of the agents alive at one instant."""

    stamp_ns: int
    agent_ids: List[str]
    agent_types: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    headings: np.ndarray


@dataclass
class ForecastFrame:
    """Forecasts of the agents that have not yet reached the junction, at one instant."""

    stamp_ns: int
    step_ns: int
    agent_ids: List[str]
    agent_types: np.ndarray
    poses: np.ndarray  # (N, 3) x, y, heading
    positions: np.ndarray  # (N, K, T, 2)
    covariances: np.ndarray  # (N, K, T, 3)
    probabilities: np.ndarray  # (N, K)
    behaviours: np.ndarray  # (N,) the true behaviour, for inspection only


@dataclass
class Simulation:
    """A whole demo log in arrays."""

    config: SimulationConfig
    tracks: List[TrackFrame] = field(default_factory=list)
    forecasts: List[ForecastFrame] = field(default_factory=list)


def path_points(arclength: np.ndarray, behaviour: np.ndarray, start_distance: np.ndarray,
                radius_scale: np.ndarray, lateral_offset: np.ndarray) -> np.ndarray:
    """
    Points (..., 2) at ``arclength`` along each behaviour's path, in the approach frame.

    The approach frame has the vehicle driving along +x towards the junction centre at
    x = 0, starting at x = -start_distance on the lane centre y = -LANE_OFFSET_M. All
    arguments broadcast against ``arclength``.
    """
    radius = np.where(behaviour == LEFT, LEFT_RADIUS_M, RIGHT_RADIUS_M) * radius_scale
    turning = (behaviour == LEFT) | (behaviour == RIGHT)
    side = np.where(behaviour == LEFT, 1.0, -1.0)
    straight_length = np.where(turning, start_distance - radius, np.inf)
    arc_length = 0.5 * np.pi * radius
    on_arc = np.clip(arclength - straight_length, 0.0, arc_length)
    after_arc = np.maximum(arclength - straight_length - arc_length, 0.0)
    angle = on_arc / radius
    before = np.minimum(arclength, straight_length)
    x = -start_distance + before + radius * np.sin(angle) * turning
    y = side * radius * (1.0 - np.cos(angle)) * turning
    # After the arc the path runs along +y (left) or -y (right).
    y = y + side * after_arc * turning
    return np.stack([x, y - LANE_OFFSET_M + lateral_offset], axis=-1)


def _speed_profile_arclength(start: np.ndarray, speed: np.ndarray, acceleration: np.ndarray,
                             stop_at: np.ndarray, times: np.ndarray) -> np.ndarray:
    """
    Arclength at ``times`` from constant acceleration, capped at ``stop_at``.

    ``acceleration`` below zero brakes to standstill; speeds stay within [0, 16] m/s.
    """
    # Past the time at which braking reaches zero speed, the vehicle stands still.
    braking = acceleration < 0
    with np.errstate(divide='ignore', invalid='ignore'):
        t_stop = np.where(braking, -speed / np.where(braking, acceleration, -1.0), np.inf)
    stopped = speed * np.minimum(times, t_stop) + 0.5 * acceleration * np.minimum(
        times, t_stop) ** 2
    # Accelerating vehicles level off at 16 m/s.
    speeding = acceleration > 0
    t_max = np.where(speeding, (16.0 - speed) / np.where(speeding, acceleration, 1.0), 1e9)
    t_cap = np.minimum(times, t_max)
    capped = speed * t_cap + 0.5 * acceleration * t_cap ** 2 + 16.0 * (times - t_cap)
    travelled = np.where(braking, stopped, capped)
    return np.minimum(start + travelled, stop_at)


def _rotation(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _to_world(points: np.ndarray, approach_angle: np.ndarray) -> np.ndarray:
    """Rotate approach-frame points (A, ..., 2) by each agent's approach angle (A,)."""
    rotation = _rotation(approach_angle)
    extra = points.ndim - 2
    rotation = rotation.reshape(rotation.shape[:1] + (1,) * extra + (2, 2))
    return np.einsum('...ij,...j->...i', rotation, points)


def _covariances(positions: np.ndarray, current: np.ndarray, step_s: float) -> np.ndarray:
    """[sigma_x, sigma_y, rho] growing with the horizon, elongated along the motion."""
    num_steps = positions.shape[-2]
    horizon = step_s * np.arange(1, num_steps + 1)
    previous = np.concatenate([np.broadcast_to(current[..., None, :], positions[..., :1, :].shape),
                               positions[..., :-1, :]], axis=-2)
    delta = positions - previous
    heading = np.arctan2(delta[..., 1], delta[..., 0])
    along = 0.25 + 0.3 * horizon
    across = 0.2 + 0.12 * horizon
    c, s = np.cos(heading), np.sin(heading)
    xx = (c * along) ** 2 + (s * across) ** 2
    yy = (s * along) ** 2 + (c * across) ** 2
    xy = c * s * (along ** 2 - across ** 2)
    sx, sy = np.sqrt(xx), np.sqrt(yy)
    return np.stack([sx, sy, xy / (sx * sy)], axis=-1)


def _mode_parameters(rng: np.random.Generator) -> tuple:
    """
    Behaviour, acceleration, radius scale, offset and stop shift of the 64 modes.

    Within a behaviour the modes tile its parameter range, as WTA's K-means-like
    partition does; the true agent draws from the same ranges.
    """
    behaviours = np.repeat(np.arange(4), MODES_PER_BEHAVIOUR)
    quantiles = np.concatenate([(np.arange(n) + 0.5) / n for n in MODES_PER_BEHAVIOUR])
    shuffled = np.concatenate([rng.permutation(n) for n in MODES_PER_BEHAVIOUR])
    second = np.concatenate([(shuffled[o:o + n] + 0.5) / n for o, n in zip(
        np.cumsum((0,) + MODES_PER_BEHAVIOUR[:-1]), MODES_PER_BEHAVIOUR)])
    acceleration = -1.5 + 3.0 * quantiles
    radius_scale = 0.85 + 0.3 * second
    lateral = -0.4 + 0.8 * rng.permutation(quantiles)
    stop_shift = -4.0 + 5.0 * quantiles
    return behaviours, acceleration, radius_scale, lateral, stop_shift


def shortest_scene_s(config: SimulationConfig = SimulationConfig()) -> float:
    """
    Return the shortest duration whose scene holds a forecast: its whole horizon.

    A forecast is made only where the log holds its whole future (the ground truth):
    ``num_steps`` steps of ``forecast_step_s`` from the first track frame on.
    """
    return config.num_steps * config.forecast_step_s


def check_scene_duration(duration_s: float,
                         config: SimulationConfig = SimulationConfig()) -> None:
    """Raise ValueError when a scene of ``duration_s`` can hold no forecast."""
    shortest = shortest_scene_s(config)
    if not duration_s >= shortest - 1e-9:
        raise ValueError(f'--duration {duration_s:g} yields no forecasts: a forecast is made '
                         f'only with its whole {shortest:g} s future in the scene; give '
                         f'--duration {shortest:g} or more')


def simulate(config: SimulationConfig = SimulationConfig()) -> Simulation:
    """Simulate the junction scene of ``config``; the same config gives the same arrays."""
    rng = np.random.default_rng(config.seed)
    track_times = np.arange(0.0, config.duration_s + 1e-9, config.track_step_s)
    spawn_times = np.arange(0.0, config.duration_s - 4.0, config.spawn_interval_s)
    num_agents = spawn_times.size
    approach = rng.integers(0, 4, num_agents) * (0.5 * np.pi)
    start_distance = rng.uniform(28.0, 45.0, num_agents)
    speed = rng.uniform(6.0, 11.0, num_agents)
    priors = rng.dirichlet(PRIOR_CONCENTRATION, num_agents)
    behaviour = np.array([rng.choice(4, p=prior) for prior in priors])
    acceleration = rng.uniform(-1.5, 1.5, num_agents)
    radius_scale = rng.uniform(0.85, 1.15, num_agents)
    lateral = rng.uniform(-0.4, 0.4, num_agents)
    stop_shift = rng.uniform(-4.0, 1.0, num_agents)
    stop_at = np.where(behaviour == STOP, start_distance - STOP_LINE_M + stop_shift, np.inf)
    # A stopping vehicle brakes evenly from its spawn point to its stop point.
    acceleration = np.where(behaviour == STOP, -speed ** 2 / (2.0 * np.where(
        behaviour == STOP, stop_at, 1.0)), acceleration)

    local_time = track_times[None, :] - spawn_times[:, None]
    arclength = _speed_profile_arclength(0.0, speed[:, None], acceleration[:, None],
                                         stop_at[:, None], np.maximum(local_time, 0.0))
    local = path_points(arclength, behaviour[:, None], start_distance[:, None],
                        radius_scale[:, None], lateral[:, None])
    world = _to_world(local, approach)
    alive = (local_time >= 0.0) & (np.abs(world).max(axis=-1) < 60.0)
    velocity = np.gradient(world, config.track_step_s, axis=1)
    heading = np.arctan2(velocity[..., 1], velocity[..., 0])
    standing = np.linalg.norm(velocity, axis=-1) < 0.05
    heading = np.where(standing, approach[:, None], heading)
    ids = np.array([f'vehicle_{index:03d}' for index in range(num_agents)])
    sim = Simulation(config)
    for column, t in enumerate(track_times):
        rows = np.flatnonzero(alive[:, column])
        sim.tracks.append(TrackFrame(
            stamp_ns=LOG_START_NS + int(round(t * 1e9)), agent_ids=ids[rows].tolist(),
            agent_types=np.full(rows.size, VEHICLE_TYPE, dtype=np.uint8),
            positions=world[rows, column].astype(np.float32),
            velocities=velocity[rows, column].astype(np.float32),
            headings=heading[rows, column].astype(np.float32)))

    modes = _mode_parameters(rng)
    horizon = config.forecast_step_s * np.arange(1, config.num_steps + 1)
    step_ratio = int(round(config.forecast_step_s / config.track_step_s))
    period = int(round(config.forecast_period_s / config.track_step_s))
    last_column = track_times.size - 1 - config.num_steps * step_ratio
    for column in range(0, last_column + 1, period):
        # Forecast the vehicles still on their approach, with a whole future in the log.
        decision = start_distance - LEFT_RADIUS_M * 1.15
        ahead = arclength[:, column] < decision - 2.0
        # A vehicle standing at the stop line has no multi-modal future to forecast.
        moving = np.linalg.norm(velocity[:, column], axis=-1) > 0.5
        rows = np.flatnonzero(alive[:, column] & ahead & moving
                              & alive[:, column + config.num_steps * step_ratio])
        if rows.size == 0:
            continue
        sim.forecasts.append(_forecast_frame(
            config, rng, modes, rows, ids, column, horizon, arclength, start_distance, priors,
            behaviour, approach, world, heading, track_times[column]))
    return sim


def _forecast_frame(config, rng, modes, rows, ids, column, horizon, arclength, start_distance,
                    priors, behaviour, approach, world, heading, now_s) -> ForecastFrame:
    """Forecast 64 WTA-like modes for the vehicles ``rows`` at track column ``column``."""
    mode_behaviour, mode_accel, mode_radius, mode_lateral, mode_stop = modes
    s_now = arclength[rows, column][:, None, None]
    # The current speed along the path, from the observed track.
    v_now = np.linalg.norm(np.gradient(world[rows], config.track_step_s, axis=1)[:, column],
                           axis=-1)[:, None, None]
    is_stop = (mode_behaviour == STOP)[None, :, None]
    mode_stop_at = start_distance[rows, None, None] - STOP_LINE_M + mode_stop[None, :, None]
    brake = -v_now ** 2 / (2.0 * np.maximum(mode_stop_at - s_now, 0.5))
    accel = np.where(is_stop, brake, mode_accel[None, :, None])
    cap = np.where(is_stop, mode_stop_at, np.inf)
    s_future = _speed_profile_arclength(s_now, v_now, accel, cap, horizon[None, None, :])
    shape_args = (mode_behaviour[None, :, None], start_distance[rows, None, None],
                  mode_radius[None, :, None], mode_lateral[None, :, None])
    positions = _to_world(path_points(s_future, *shape_args), approach[rows])
    start = _to_world(path_points(s_now, *shape_args), approach[rows])  # (N, K, 1, 2)
    # Modes start at the observed position and drift to their own lane offset.
    current = world[rows, column]
    fade = (1.0 - horizon / horizon[-1])[None, None, :, None]
    positions += (current[:, None, None, :] - start) * fade
    counts = np.array(MODES_PER_BEHAVIOUR, dtype=np.float64)
    shares = priors[rows][:, mode_behaviour] / counts[mode_behaviour][None, :]
    probabilities = shares * np.exp(config.weight_noise * rng.standard_normal(shares.shape))
    probabilities /= probabilities.sum(axis=1, keepdims=True)
    return ForecastFrame(
        stamp_ns=LOG_START_NS + int(round(now_s * 1e9)),
        step_ns=int(round(config.forecast_step_s * 1e9)),
        agent_ids=ids[rows].tolist(),
        agent_types=np.full(rows.size, VEHICLE_TYPE, dtype=np.uint8),
        poses=np.concatenate([current, heading[rows, column][:, None]], axis=1),
        positions=positions.astype(np.float32),
        covariances=_covariances(positions, current[:, None, :], config.forecast_step_s)
        .astype(np.float32),
        probabilities=probabilities.astype(np.float32),
        behaviours=behaviour[rows],
    )

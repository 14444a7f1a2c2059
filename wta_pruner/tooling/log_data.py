"""
What tools read out of logs: track histories and forecasts as arrays.

Forecasts are read as the node reads them (views of the CDR bytes, the node's limits
first) and split into batches of arrays; ground truth is joined to them by
:mod:`wta_pruner.workbench.log_truth`.
"""

from collections import Counter
from dataclasses import dataclass
from typing import Iterator, List, Optional

import numpy as np

from wta_pruner.pruner.pipeline import PruningConfig
from wta_pruner.pruner.validation import (check_forecast, check_limits, check_sizes,
                                          check_time_step, DUPLICATE_AGENT_ID, INVALID_POSE,
                                          valid_poses, valid_value_rows)
from wta_pruner.ros.conversions import (agent_state_positions, float32_values, heading_of,
                                        pose_values, stamp_to_ns)
from wta_pruner.ros.forecast_cdr import CdrError, decode_forecast_array, is_little_endian_cdr
from wta_pruner.tooling.mcap_log import LogError, LogReader
from wta_pruner.tooling.tracks import TrackHistory

FORECAST_TYPE = 'wta_pruner_msgs/msg/ForecastArray'
TRACK_TYPE = 'wta_pruner_msgs/msg/AgentStateArray'
DEFAULT_TRACK_TOPIC = '/tracks'
# The node's per-message limits (its parameters' defaults), applied to logged forecasts.
NODE_LIMITS = PruningConfig()


def topics_of_type(reader: LogReader, type_name: str) -> list:
    """Topics of the log that carry ``type_name``."""
    return sorted(topic for topic, name in reader.topics.items() if name == type_name)


def only_topic_of_type(reader: LogReader, type_name: str, topic: Optional[str] = None) -> str:
    """``topic`` if given, else the single topic of that type; LogError if ambiguous."""
    if topic is not None:
        if reader.topics.get(topic) != type_name:
            raise LogError(f'{reader.path}: topic {topic} is not a {type_name} topic')
        return topic
    candidates = topics_of_type(reader, type_name)
    if len(candidates) != 1:
        raise LogError(f'{reader.path}: expected one {type_name} topic, found '
                       f'{", ".join(candidates) or "none"}; name the topic')
    return candidates[0]


def load_tracks(reader: LogReader, topic: Optional[str] = None) -> TrackHistory:
    """Every agent's observed positions from the log's AgentStateArray topic."""
    topic = only_topic_of_type(reader, TRACK_TYPE, topic)
    history = TrackHistory()
    for _, msg in reader.decoded([topic]):
        try:
            positions = agent_state_positions(msg)
        except ValueError as error:
            raise LogError(f'{reader.path}: {topic}: {error}') from None
        history.add_frame(stamp_to_ns(msg.header.stamp), list(msg.agent_ids), positions)
    return history


@dataclass
class ForecastBatch:
    """The agents of one ForecastArray that share M and T, as arrays."""

    stamp_ns: int
    step_ns: int
    agent_ids: List[str]
    positions: np.ndarray  # (N, M, T, 2)
    probabilities: np.ndarray  # (N, M)
    current: np.ndarray  # (N, 2)
    headings: np.ndarray  # (N,) yaw of current_pose
    covariances: Optional[np.ndarray] = None  # (N, M, T, 3) when every agent has them
    agent_types: Optional[np.ndarray] = None  # (N,) AgentForecast constants


def forecast_batches(msg, rejected: Optional[Counter] = None,
                     limits: PruningConfig = NODE_LIMITS) -> List[ForecastBatch]:
    """
    Split a ForecastArray into batches of agents with equal (M, T, time step, covs).

    Agents that the node would reject (the checks of :mod:`wta_pruner.pruner.validation`:
    the per-message limits of ``limits`` first, before any array is copied; a repeated
    agent_id, the time step, sizes, values, current_pose) are left out and counted by
    reason in ``rejected``.
    """
    rejected = Counter() if rejected is None else rejected
    groups = {}
    seen_ids = set()
    for index, agent in enumerate(msg.agents):
        reason = check_limits(index, agent.num_modes, agent.num_steps, limits.max_agents,
                              limits.max_input_modes, limits.max_mode_steps, agent.agent_id)
        if reason is None and agent.agent_id in seen_ids:
            reason = DUPLICATE_AGENT_ID
        seen_ids.add(agent.agent_id)
        if reason is None:
            reason = check_time_step(agent.time_step.sec, agent.time_step.nanosec)
        if reason is None:
            reason = check_sizes(agent.num_modes, agent.num_steps,
                                 float32_values(agent.offsets),
                                 float32_values(agent.covariances),
                                 float32_values(agent.probabilities))
        if reason is not None:
            rejected[reason] += 1
            continue
        key = (agent.num_modes, agent.num_steps, stamp_to_ns(agent.time_step),
               len(agent.covariances) > 0)
        groups.setdefault(key, []).append(agent)
    stamp = stamp_to_ns(msg.header.stamp)
    batches = []
    for (num_modes, num_steps, step_ns, has_covariances), agents in groups.items():
        covariances = None
        if has_covariances:
            covariances = np.stack([float32_values(a.covariances) for a in agents]).reshape(
                len(agents), num_modes, num_steps, 3)
        offsets = np.stack([float32_values(a.offsets) for a in agents]).reshape(
            len(agents), num_modes, num_steps, 2)
        probabilities = np.stack([float32_values(a.probabilities) for a in agents])
        poses = np.array([pose_values(a.current_pose) for a in agents], dtype=np.float64)
        values_ok = valid_value_rows(offsets, covariances, probabilities)
        poses_ok = valid_poses(poses)
        for row in np.flatnonzero(~(values_ok & poses_ok)):
            agent = agents[row]
            reason = INVALID_POSE if values_ok[row] else check_forecast(
                num_modes, num_steps, float32_values(agent.offsets),
                float32_values(agent.covariances), float32_values(agent.probabilities))
            rejected[reason] += 1
        keep = values_ok & poses_ok
        if not keep.any():
            continue
        agents = [a for a, ok in zip(agents, keep) if ok]
        batches.append(ForecastBatch(
            stamp_ns=stamp, step_ns=step_ns, agent_ids=[a.agent_id for a in agents],
            # Positions in the frame, in float64: the current pose plus the offsets.
            positions=poses[keep, None, None, :2] + offsets[keep],
            probabilities=probabilities[keep].astype(np.float64),
            current=poses[keep, :2],
            headings=np.array([heading_of(a.current_pose) for a in agents]),
            covariances=None if covariances is None else covariances[keep].astype(np.float64),
            agent_types=np.array([a.agent_type for a in agents], dtype=np.int64)))
    return batches


def read_forecasts(reader: LogReader, topic: Optional[str] = None) -> Iterator[tuple]:
    """(LogMessage, ForecastArray) of the log's forecast topic, in log-time order."""
    topic = only_topic_of_type(reader, FORECAST_TYPE, topic)
    yield from reader.decoded([topic])


def forecast_arrays(reader: LogReader, topic: Optional[str] = None) -> Iterator:
    """
    Yield the log's ForecastArrays as the node reads them: arrays are views of the bytes.

    Little-endian CDR goes through :func:`~wta_pruner.ros.forecast_cdr.decode_forecast_array`
    (nothing is copied before the limits are checked), anything else through rclpy.
    """
    topic = only_topic_of_type(reader, FORECAST_TYPE, topic)
    for message in reader.messages([topic]):
        if not is_little_endian_cdr(message.data):
            yield message.decode()
            continue
        try:
            yield decode_forecast_array(message.data)
        except CdrError as error:
            raise LogError(f'{reader.path}: message on {message.topic} at '
                           f'{message.log_time_ns} ns does not decode as {message.type_name} '
                           f'({error})') from None

"""
What tools read out of logs: track histories, forecasts as arrays, ground truth.

One reader for every tool that consumes logs: ground-truth futures follow from the
log alone, from its ``AgentStateArray`` track topic.
"""

from collections import Counter
from dataclasses import dataclass
from typing import Iterator, List, Optional

import numpy as np

from wta_pruner.pruner.validation import (check_forecast, check_sizes, INVALID_POSE, valid_poses,
                                          valid_value_rows)
from wta_pruner.ros.conversions import (agent_state_positions, float32_values, heading_of,
                                        stamp_to_ns)
from wta_pruner.ros.mcap_log import LogError, LogReader
from wta_pruner.workbench.tracks import TrackHistory

FORECAST_TYPE = 'wta_pruner_msgs/msg/ForecastArray'
TRACK_TYPE = 'wta_pruner_msgs/msg/AgentStateArray'
DEFAULT_TRACK_TOPIC = '/tracks'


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


def forecast_batches(msg, rejected: Optional[Counter] = None) -> List[ForecastBatch]:
    """
    Split a ForecastArray into batches of agents with equal (M, T, time step, covs).

    Agents that the node would reject (the checks of :mod:`wta_pruner.pruner.validation`:
    sizes, values, current_pose) are left out and counted by reason in ``rejected``.
    """
    rejected = Counter() if rejected is None else rejected
    groups = {}
    for agent in msg.agents:
        reason = check_sizes(agent.num_modes, agent.num_steps, float32_values(agent.positions),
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
        positions = np.stack([float32_values(a.positions) for a in agents]).reshape(
            len(agents), num_modes, num_steps, 2)
        probabilities = np.stack([float32_values(a.probabilities) for a in agents])
        poses = np.array([(a.current_pose.position.x, a.current_pose.position.y,
                           a.current_pose.position.z, a.current_pose.orientation.x,
                           a.current_pose.orientation.y, a.current_pose.orientation.z,
                           a.current_pose.orientation.w) for a in agents], dtype=np.float64)
        values_ok = valid_value_rows(positions, covariances, probabilities)
        poses_ok = valid_poses(poses)
        for row in np.flatnonzero(~(values_ok & poses_ok)):
            agent = agents[row]
            reason = INVALID_POSE if values_ok[row] else check_forecast(
                num_modes, num_steps, float32_values(agent.positions),
                float32_values(agent.covariances), float32_values(agent.probabilities))
            rejected[reason] += 1
        keep = values_ok & poses_ok
        if not keep.any():
            continue
        agents = [a for a, ok in zip(agents, keep) if ok]
        batches.append(ForecastBatch(
            stamp_ns=stamp, step_ns=step_ns, agent_ids=[a.agent_id for a in agents],
            positions=positions[keep].astype(np.float64),
            probabilities=probabilities[keep].astype(np.float64),
            current=poses[keep, :2],
            headings=np.array([heading_of(a.current_pose) for a in agents]),
            covariances=None if covariances is None else covariances[keep].astype(np.float64)))
    return batches


def read_forecasts(reader: LogReader, topic: Optional[str] = None) -> Iterator[tuple]:
    """(LogMessage, ForecastArray) of the log's forecast topic, in log-time order."""
    topic = only_topic_of_type(reader, FORECAST_TYPE, topic)
    yield from reader.decoded([topic])


def load_forecasts_with_truth(paths, topic: Optional[str] = None) -> tuple:
    """
    Read every agent forecast of the logs that has ground truth, as one HeadData.

    Only forecasts of the most common (K, T, step) are kept (a head is for one K and T);
    returns (HeadData, number of forecasts skipped for another shape, no truth or invalid
    values).
    """
    from wta_pruner.workbench.em_fit import HeadData
    chunks = {}
    invalid = Counter()
    skipped = 0
    for path in paths:
        reader = LogReader(path)
        tracks = load_tracks(reader)
        for _, msg in read_forecasts(reader, topic):
            for batch in forecast_batches(msg, invalid):
                truth, valid = tracks.futures(batch.agent_ids, batch.stamp_ns, batch.step_ns,
                                              batch.positions.shape[2])
                keep = valid.any(axis=1)
                skipped += int((~keep).sum())
                if not keep.any():
                    continue
                key = batch.positions.shape[1:3] + (batch.step_ns,)
                chunks.setdefault(key, []).append((batch, keep, truth[keep], valid[keep]))
    skipped += sum(invalid.values())
    if not chunks:
        raise LogError(f'no forecasts with ground truth in {", ".join(paths)}')
    key = max(chunks, key=lambda k: sum(int(c[1].sum()) for c in chunks[k]))
    skipped += sum(int(c[1].sum()) for k, v in chunks.items() if k != key for c in v)
    parts = chunks[key]
    with_covariances = all(batch.covariances is not None for batch, *_ in parts)

    def stack(name):
        return np.concatenate([getattr(batch, name)[keep] for batch, keep, *_ in parts])

    data = HeadData(
        positions=stack('positions'), probabilities=stack('probabilities'),
        covariances=stack('covariances') if with_covariances else None,
        truth=np.concatenate([p[2] for p in parts]), valid=np.concatenate([p[3] for p in parts]),
        current=stack('current'), headings=stack('headings'),
        groups=np.concatenate([np.asarray(batch.agent_ids)[keep] for batch, keep, *_ in parts]),
        step_s=key[2] * 1e-9)
    return data, skipped

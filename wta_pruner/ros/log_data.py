"""
What tools read out of logs: track histories, forecasts as arrays, ground truth.

One log-evaluation pipeline for every tool that scores logs (demo, wta-report, fit-em,
evaluate): :func:`batches_with_truth` / :func:`logs_with_truth`, logs in, batches of
arrays with their ground truth out (:class:`~wta_pruner.workbench.evaluation.TruthBatch`).
Ground-truth futures follow from the log alone, from its ``AgentStateArray`` track topic.
"""

from collections import Counter
from dataclasses import dataclass
from typing import Iterator, List, Optional

import numpy as np

from wta_pruner.pruner.validation import (check_forecast, check_sizes, INVALID_POSE, valid_poses,
                                          valid_value_rows)
from wta_pruner.ros.conversions import (agent_state_positions, float32_values, heading_of,
                                        pose_values, stamp_to_ns)
from wta_pruner.ros.mcap_log import LogError, LogReader
from wta_pruner.workbench.evaluation import TruthBatch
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
    agent_types: Optional[np.ndarray] = None  # (N,) AgentForecast constants


def forecast_batches(msg, rejected: Optional[Counter] = None) -> List[ForecastBatch]:
    """
    Split a ForecastArray into batches of agents with equal (M, T, time step, covs).

    Agents that the node would reject (the checks of :mod:`wta_pruner.pruner.validation`:
    sizes, values, current_pose) are left out and counted by reason in ``rejected``.
    """
    rejected = Counter() if rejected is None else rejected
    groups = {}
    for agent in msg.agents:
        reason = check_sizes(agent.num_modes, agent.num_steps, float32_values(agent.offsets),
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


def batches_with_truth(reader: LogReader, tracks: Optional[TrackHistory] = None,
                       topic: Optional[str] = None, counts: Optional[dict] = None,
                       group: str = '') -> Iterator[TruthBatch]:
    """
    Yield the log's forecasts that have ground truth, batch by batch, as arrays.

    The one log-evaluation reader: ForecastArrays of the log's forecast topic (or
    ``topic``) are split by :func:`forecast_batches` (agents the node would reject left
    out), and the ground truth comes from ``tracks``, by default the log's own track
    topic. Agents without a valid future step are left out. ``counts`` (a dict) gets
    ``messages``, ``forecasts`` (agents read), ``skipped_no_truth`` and
    ``skipped_invalid`` added; track ids are ``f'{group}:{agent_id}'``.
    """
    tracks = load_tracks(reader) if tracks is None else tracks
    counts = {} if counts is None else counts
    for key in ('messages', 'forecasts', 'skipped_no_truth', 'skipped_invalid'):
        counts.setdefault(key, 0)
    for _, msg in read_forecasts(reader, topic):
        counts['messages'] += 1
        invalid = Counter()
        batches = forecast_batches(msg, invalid)
        counts['skipped_invalid'] += sum(invalid.values())
        for batch in batches:
            truth, valid = tracks.futures(batch.agent_ids, batch.stamp_ns, batch.step_ns,
                                          batch.positions.shape[2])
            keep = valid.any(axis=1)
            counts['forecasts'] += keep.size
            counts['skipped_no_truth'] += int((~keep).sum())
            if not keep.any():
                continue
            ids = [agent_id for agent_id, kept in zip(batch.agent_ids, keep) if kept]
            yield TruthBatch(
                stamp_ns=batch.stamp_ns, step_ns=batch.step_ns, agent_ids=ids,
                groups=np.array([f'{group}:{agent_id}' for agent_id in ids]),
                positions=batch.positions[keep], probabilities=batch.probabilities[keep],
                covariances=None if batch.covariances is None else batch.covariances[keep],
                current=batch.current[keep], headings=batch.headings[keep],
                truth=truth[keep], valid=valid[keep], tracks=tracks,
                agent_types=None if batch.agent_types is None else batch.agent_types[keep])


def logs_with_truth(paths, topic: Optional[str] = None, counts: Optional[dict] = None,
                    prefix: str = '') -> Iterator[TruthBatch]:
    """:func:`batches_with_truth` of each log in turn; track ids ``f'{prefix}{index}:id'``."""
    for index, path in enumerate(paths):
        yield from batches_with_truth(LogReader(path), topic=topic, counts=counts,
                                      group=f'{prefix}{index}')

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

from wta_pruner.pruner.pipeline import PruningConfig, validated_groups
from wta_pruner.pruner.poses import yaw
from wta_pruner.ros.conversions import agent_state_positions, stamp_to_ns
from wta_pruner.ros.forecast_cdr import CdrError, decode_forecast_array
from wta_pruner.ros.pruning import agent_batch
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

    The agents the node would reject are left out, for the node's reasons, counted in
    ``rejected``: the pipeline's own checks (:func:`~wta_pruner.pruner.pipeline.
    validated_groups`: the per-message limits of ``limits`` first, before any array is
    copied; what the decoder found, the time step, a repeated agent_id, the sizes, the
    values, current_pose).
    """
    rejected = Counter() if rejected is None else rejected
    groups, rejections = validated_groups(agent_batch(msg), limits)
    rejected.update(reason for _, reason in rejections)
    stamp = stamp_to_ns(msg.header.stamp)
    batches = []
    for group in groups:
        steps_ns = np.round(group.step_s * 1e9).astype(np.int64)
        for step_ns in dict.fromkeys(steps_ns.tolist()):  # in the order agents came
            same = steps_ns == step_ns
            part = group if same.all() else group.subset(same)
            batches.append(ForecastBatch(
                stamp_ns=stamp, step_ns=step_ns,
                agent_ids=[msg.agents[index].agent_id for index in part.rows.tolist()],
                # Positions in the frame, in float64: the current pose plus the offsets.
                positions=part.poses[:, None, None, :2] + part.positions,
                probabilities=part.probabilities.astype(np.float64),
                current=part.poses[:, :2], headings=yaw(part.poses[:, 3:7]),
                covariances=(None if part.covariances is None
                             else part.covariances.astype(np.float64)),
                agent_types=part.agent_types))
    return batches


def read_forecasts(reader: LogReader, topic: Optional[str] = None) -> Iterator[tuple]:
    """(LogMessage, ForecastArray) of the log's forecast topic, in log-time order."""
    topic = only_topic_of_type(reader, FORECAST_TYPE, topic)
    yield from reader.decoded([topic])


def forecast_arrays(reader: LogReader, topic: Optional[str] = None) -> Iterator:
    """
    Yield the log's ForecastArrays as the node reads them: arrays are views of the bytes.

    Plain CDR of either byte order goes through
    :func:`~wta_pruner.ros.forecast_cdr.decode_forecast_array` (nothing is copied before
    the limits are checked, little-endian); another encapsulation is a LogError naming it.
    """
    topic = only_topic_of_type(reader, FORECAST_TYPE, topic)
    for message in reader.messages([topic]):
        try:
            yield decode_forecast_array(message.data)
        except CdrError as error:
            raise LogError(f'{reader.path}: message on {message.topic} at '
                           f'{message.log_time_ns} ns does not decode as {message.type_name} '
                           f'({error})') from None
